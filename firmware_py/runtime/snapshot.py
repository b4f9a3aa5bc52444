"""What the run record takes from a cycle beside its telemetry row: the bearing frames,
the estimate, the supervisor's state, the true pose and a camera image.

The loop pushes one `CycleSnapshot` per cycle with the row (`RunRecord.cycle`); it holds
only references (frames, estimates and captured images are immutable), so it costs a few
microseconds on the loop thread; everything else (triplets, messages, JPEG) happens on
the record's writer thread. The true pose and the camera image come from callables the
app gives the record (`RunRecord.attach`), never from the loop. `ImageTap` keeps the
newest image of a camera for the record.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import CapturedFrame, FrameGrabber
from firmware_py.core.tensor import TensorEstimate

Pose = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class CycleSnapshot:
    """One cycle's context (poses m, m, rad).

    frame, initial, target: current view, view 1 and view 3 (None until known).
    estimate:   the estimate in use (None: none).
    fault, stop_cause: the supervisor's latched fault, the stop request (None: none).
    source_status, source_reason, base_ready, base_error: the inputs' state.
    truth:      the true pose (simulation and HIL only), image: the newest camera image.
    bad_frames, overruns, missed_deadlines: counts so far."""

    frame: BearingFrame | None = None
    initial: BearingFrame | None = None
    target: BearingFrame | None = None
    estimate: TensorEstimate | None = None
    fault: str | None = None
    stop_cause: str | None = None
    source_status: str | None = None
    source_reason: str | None = None
    base_ready: bool | None = None
    base_error: str | None = None
    bad_frames: int = 0
    overruns: int = 0
    missed_deadlines: int = 0
    truth: Pose | None = None
    image: CapturedFrame | None = None


class ImageTap(FrameGrabber):
    """A camera that hands its frames on unchanged and keeps the newest in `latest`."""

    def __init__(self, grabber: FrameGrabber):
        self.grabber = grabber
        self.latest: CapturedFrame | None = None

    def grab(self) -> CapturedFrame | None:
        frame = self.grabber.grab()
        if frame is not None:
            self.latest = frame
        return frame

    def close(self) -> None:
        self.grabber.close()
