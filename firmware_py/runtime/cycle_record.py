"""What one cycle did (`CycleResult`) and what the loop pushes to the run record of it:
the telemetry row (`records.TELEMETRY_COLUMNS`) and the `CycleSnapshot`."""

from __future__ import annotations

from dataclasses import dataclass

from firmware_py.core.control import ControlResult
from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import BearingSource
from firmware_py.core.reasons import FaultReason, HoldReason
from firmware_py.core.tensor import TensorEstimate
from firmware_py.runtime.inputs import Inputs
from firmware_py.runtime.phases import Phase
from firmware_py.runtime.records import control_columns, estimate_columns, finite_or_nan
from firmware_py.runtime.snapshot import CycleSnapshot
from firmware_py.runtime.supervisor import Command


@dataclass
class CycleResult:
    """What one cycle did (times in s). verdict: "run", "hold", "fault" or "stop"; cause:
    why, for a person; reason: why, typed (None when running)."""

    t: float
    cycle: int
    phase: Phase
    command: Command | None
    sent: bool
    jitter: float
    compute: float
    overrun: bool
    estimate: TensorEstimate | None = None
    output: ControlResult | None = None
    verdict: str = "run"
    cause: str = ""
    reason: HoldReason | FaultReason | None = None


class CycleRecorder:
    """Telemetry rows and snapshots of a run's cycles; keeps the sign of the recorded
    tensor continuous from row to row (`records.estimate_columns`)."""

    def __init__(self) -> None:
        self._tensor = None   # the previous recorded normalised tensor

    def row(self, res: CycleResult, inputs: Inputs, origin: float | None) -> dict:
        """The telemetry row of ``res``: t in s since ``origin`` (the run's start)."""
        est, out, cmd = res.estimate, res.output, res.command
        fb, frame = inputs.feedback, inputs.frame
        row = {"t": res.t - (origin or 0.0), "cycle": res.cycle, "phase": str(res.phase),
               "frame_seq": None if frame is None else frame.seq,
               "frame_age": inputs.frame_age(res.t), "n_triplets": inputs.n_triplets or None,
               "jitter_ms": 1e3 * res.jitter, "compute_ms": 1e3 * res.compute,
               "overrun": res.overrun}
        if est is not None:
            columns, self._tensor = estimate_columns(est, self._tensor)
            row.update(columns)
        if out is not None:
            row.update(control_columns(out.diagnostics))
        if cmd is not None:
            row.update(v_cmd=cmd.v_cmd, w_cmd=cmd.w_cmd, v=cmd.v, w=cmd.w)
        if fb is not None:
            row.update(fb_v=finite_or_nan(fb.v), fb_w=finite_or_nan(fb.w))
        return row

    @staticmethod
    def snapshot(res: CycleResult, inputs: Inputs, source: BearingSource, *,
                 initial: BearingFrame | None, target: BearingFrame, fault: str | None,
                 stop_cause: str | None, bad_frames: int, overruns: int,
                 missed_deadlines: int) -> CycleSnapshot:
        """The `CycleSnapshot` of ``res``: the inputs' frame and feedback, the source's
        state, the views, the latched fault, the stop request and the counts so far."""
        fb = inputs.feedback
        return CycleSnapshot(
            frame=inputs.frame, initial=initial, target=target, estimate=res.estimate,
            fault=fault, stop_cause=stop_cause, source_status=source.status,
            source_reason=source.reason, base_ready=None if fb is None else bool(fb.ready),
            base_error=None if fb is None else fb.error, bad_frames=bad_frames,
            overruns=overruns, missed_deadlines=missed_deadlines)
