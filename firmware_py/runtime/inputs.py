"""A cycle's inputs: the newest bearing frame (checked), the base's feedback, the e-stop
inputs, and the estimate of a new frame (triplets (initial, current, target) -> the
estimator).

`Inputs` keeps what carries over between cycles (the newest frame, feedback, estimate)
and no reference to the loop's parts: each call is handed the source, driver, record or
estimator to read. Nothing here raises for outside failures: a rejected frame comes back
as its `BadFrameError` (typed `BadFrameReason`), a broken source or driver as a
`FaultReason` and its text.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from firmware_py.core.estimator import Estimator
from firmware_py.core.frames import BadFrameError, BearingFrame
from firmware_py.core.ports import BaseDriver, BaseFeedback, BearingSource
from firmware_py.core.reasons import BadFrameReason, FaultReason
from firmware_py.core.tensor import TensorEstimate
from firmware_py.core.views import form_triplets
from firmware_py.runtime.records import RunRecord

Estop = Callable[[], str | None]
Fault = tuple[FaultReason, str]


class Inputs:
    """The inputs of a run; ``max_frame_age`` (s): a frame stamped later than that into
    the future is rejected; ``estops``: callables returning None or an e-stop cause."""

    def __init__(self, max_frame_age: float, estops: Sequence[Estop] = ()):
        self.max_frame_age = float(max_frame_age)
        self.estops = list(estops)
        self.manual_estop: str | None = None       # `FirmwareLoop.trigger_estop`
        self.frame: BearingFrame | None = None     # the newest bearing frame
        self.new_frame = False                     # this cycle's poll gave it
        self.feedback: BaseFeedback | None = None
        self.estimate: TensorEstimate | None = None
        self.n_triplets = 0                        # of this cycle's estimate (0: none)

    def frame_age(self, now: float) -> float | None:
        """Age (s) of the newest frame at loop time ``now`` (None: no frame yet)."""
        return None if self.frame is None else max(0.0, now - self.frame.stamp)

    def poll(self, now: float, source: BearingSource, driver: BaseDriver,
             record: RunRecord | None) -> tuple[BadFrameError | None, Fault | None, str | None]:
        """Poll the source (a newer frame replaces the newest), the driver and the
        e-stops: (the rejected frame's error, the fault of a source or driver that raised
        or of a lost record (`RunRecord.stop_on_loss`), the e-stop cause)."""
        bad = fault = None
        self.new_frame, self.n_triplets = False, 0
        try:
            frame = source.poll()
            if frame is not None:
                frame = self._checked(frame, now)
                if self.frame is None or frame.stamp >= self.frame.stamp:
                    self.frame, self.new_frame = frame, True
        except BadFrameError as exc:
            bad = exc
        except Exception as exc:  # noqa: BLE001
            fault = FaultReason.SOURCE_FAILED, f"bearing source failed: {error_text(exc)}"
        try:
            fb = driver.poll(now)
            self.feedback = fb if isinstance(fb, BaseFeedback) else None
        except Exception as exc:  # noqa: BLE001
            fault = fault or (FaultReason.DRIVER_FAILED,
                              f"driver poll failed: {error_text(exc)}")
        if record is not None and record.lost is not None and record.stop_on_loss:
            fault = fault or (FaultReason.RECORD_LOST, record.lost)
        return bad, fault, self.estop()

    def _checked(self, frame, now: float) -> BearingFrame:
        if not isinstance(frame, BearingFrame):
            raise BadFrameError.because(
                BadFrameReason.TYPE, f"bearing source returned {type(frame).__name__}")
        if frame.stamp > now + self.max_frame_age:
            raise BadFrameError.because(
                BadFrameReason.FUTURE,
                f"frame stamp {frame.stamp:.3f} s is in the future (now {now:.3f} s)")
        return frame

    def estop(self) -> str | None:
        """The active e-stop cause (a failing input is one), None when clear."""
        if self.manual_estop:
            return self.manual_estop
        for fn in self.estops:
            try:
                cause = fn()
            except Exception as exc:  # noqa: BLE001 - a broken e-stop input is an e-stop
                return f"e-stop input failed: {error_text(exc)}"
            if cause:
                return str(cause)
        return None

    def update_estimate(self, initial: BearingFrame | None, target: BearingFrame,
                        estimator: Estimator) -> str | None:
        """Estimate from a new frame (none from fewer than 5 triplets); the estimator's
        failure, for the record, when it raised (no estimate then)."""
        if not (self.new_frame and initial is not None and self.frame is not None):
            return None
        tri = form_triplets(initial, self.frame, target)
        self.n_triplets = len(tri)
        self.estimate = None
        if len(tri) < 5:
            return None
        try:
            self.estimate = estimator(tri.theta1, tri.theta2, tri.theta3)
        except Exception as exc:  # noqa: BLE001 - TensorError or worse: no estimate this frame
            return error_text(exc)
        return None


def error_text(exc: BaseException) -> str:
    """``"<type>: <message>"``."""
    return f"{type(exc).__name__}: {exc}"
