"""What the run record takes from a cycle beside its telemetry row: the bearing frames,
the estimate, the supervisor's state, the true pose and a camera image.

`LoopProbe` is called on the loop thread by `RunRecord.cycle` and only collects
references (frames, estimates and captured images are immutable), so it costs a few
microseconds; everything else (triplets, messages, JPEG) happens on the record's writer
thread. `ImageTap` keeps the newest image of a camera for the record.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import CapturedFrame, FrameGrabber
from firmware_py.core.tensor import TensorEstimate

if TYPE_CHECKING:  # the loop imports the record; the probe only reads its attributes
    from firmware_py.runtime.loop import FirmwareLoop

Pose = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class CycleSnapshot:
    """One cycle's context (poses m, m, rad).

    frame, initial, target: current view, view 1 and view 3 (None until known).
    estimate:   the estimate in use (None: none).
    truth:      the true pose (simulation and HIL only), image: the newest camera image.
    counters:   bad frames, overruns and missed deadlines so far."""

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


class CycleProbe(Protocol):
    """What `RunRecord.attach` takes: a snapshot per call, and ``origin``, the loop-clock
    time (s) the run started at (None before), to place events on the record's time."""

    @property
    def origin(self) -> float | None: ...

    def __call__(self) -> CycleSnapshot: ...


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


class LoopProbe:
    """Snapshots of a `FirmwareLoop` (read-only). ``truth``: () -> true pose or None;
    ``images``: an `ImageTap` (vision mode)."""

    def __init__(self, loop: FirmwareLoop, truth: Callable[[], Pose | None] | None = None,
                 images: ImageTap | None = None):
        self.loop = loop
        self.truth = truth
        self.images = images

    @property
    def origin(self) -> float | None:
        """Loop-clock time (s) the run started at (None before)."""
        return self.loop.t_start

    def __call__(self) -> CycleSnapshot:
        loop = self.loop
        fb = loop.feedback
        return CycleSnapshot(
            frame=loop.frame, initial=loop.initial, target=loop.target,
            estimate=loop.estimate, fault=loop.supervisor.fault, stop_cause=loop.stop_cause,
            source_status=loop.source.status, source_reason=loop.source.reason,
            base_ready=None if fb is None else bool(fb.ready),
            base_error=None if fb is None else fb.error, bad_frames=loop.bad_frames,
            overruns=loop.overruns, missed_deadlines=loop.missed_deadlines,
            truth=None if self.truth is None else self.truth(),
            image=None if self.images is None else self.images.latest)
