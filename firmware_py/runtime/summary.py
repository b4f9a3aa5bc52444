"""The end of a run: its `LoopResult` and the ``summary.json`` of its record.

Result: ``done`` (the run reached its target), ``fault`` (a latched fault), ``stopped``
(a stop request, or cycles run out) or ``error`` (an exception inside a cycle).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from firmware_py.core.reasons import BadFrameReason, FaultReason
from firmware_py.runtime.phases import Phase, Transition
from firmware_py.runtime.records import RunRecord
from firmware_py.runtime.timing import TimingStats

log = logging.getLogger("tt1d.loop")


@dataclass
class LoopResult:
    """result: "done", "fault", "stopped" or "error"; fault: the latched fault's text,
    fault_reason its `FaultReason` (None without a fault)."""

    result: str
    final_phase: Phase
    fault: str | None
    stop_cause: str | None
    cycles: int
    overruns: int
    missed_deadlines: int
    transitions: list[Transition] = field(default_factory=list)
    timing: dict = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)   # final counter totals
    bad_frames: int = 0   # rejected by the loop and by the bearing source
    fault_reason: FaultReason | None = None

    @property
    def exit_code(self) -> int:
        return 0 if self.result in ("done", "stopped") else 1


def run_result(phase: Phase, fault: str | None) -> str:
    """The result of a run that ended in ``phase`` with the latched ``fault``."""
    if phase is Phase.DONE:
        return "done"
    if fault is not None or phase is Phase.FAULT:
        return "fault"
    return "stopped"


def timing_summary(jitter: TimingStats, compute: TimingStats, *, overruns: int,
                   missed_deadlines: int, rate_hz: float) -> dict:
    """Jitter and compute time (p50 / p99 / max ms), overruns, missed deadlines, rate."""
    return {"jitter": jitter.summary_ms(), "compute": compute.summary_ms(),
            "overruns": overruns, "missed_deadlines": missed_deadlines, "rate_hz": rate_hz}


def summary_json(res: LoopResult, *, origin: float | None, now: float,
                 bad_frames_by_reason: dict[BadFrameReason, int], jitter: TimingStats,
                 compute: TimingStats) -> dict:
    """``summary.json`` of a run that started at loop time ``origin`` (s; None: never)
    and ended at ``now`` (s); times of the transitions are s since ``origin``."""
    t0 = origin if origin is not None else 0.0
    return {
        "result": res.result, "exit_code": res.exit_code, "final_phase": str(res.final_phase),
        "fault": res.fault,
        "fault_reason": None if res.fault_reason is None else res.fault_reason.value,
        "stop_cause": res.stop_cause, "cycles": res.cycles,
        "duration_s": now - (origin if origin is not None else now),
        "bad_frames": res.bad_frames,
        "bad_frames_by_reason": {r.value: n for r, n in bad_frames_by_reason.items()},
        "counters": res.counters, "timing": res.timing,
        "timing_histograms": {"jitter": jitter.histogram(), "compute": compute.histogram()},
        "transitions": [{"t": tr.t - t0, "from": str(tr.source), "to": str(tr.target),
                         "cause": tr.cause} for tr in res.transitions],
        "ended_wall": time.time(),
    }


def close_record(record: RunRecord, res: LoopResult, summary: dict) -> None:
    """Close ``record`` with ``summary``, then add its final ``record.*`` counters to
    ``res``; never raises (logged)."""
    try:
        record.close(summary)
    except Exception:  # the end of a run must not raise
        log.exception("cannot close the run record")
    res.counters.update({f"record.{k}": v for k, v in record.counter_snapshot().items()})
