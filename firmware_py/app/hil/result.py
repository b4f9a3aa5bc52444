"""The outcome of a HIL run: the true final pose (the simulator's ground truth), the
verdict against the scenario's tolerances, the summary (``hil.json``) and its one line
of text."""

from __future__ import annotations

import math

from firmware_py.app.hil.processes import SimTruth
from hil_sim.events import event_pose
from hil_sim.scenario import pose_error


def final_truth(truth: SimTruth) -> tuple[tuple[float, float, float] | None, str | None]:
    """(true final pose (x m, z m, phi rad) or None, the report it came from): the exit
    event, else the last status event."""
    pose = source = None
    if truth.final is not None:
        pose, source = event_pose(truth.final), "simulator final report"
    if pose is None and truth.pose is not None:
        pose, source = truth.pose, "simulator's last status event (no usable final report)"
    return pose, source


def verdict(sc, loop_result: str, pose) -> dict:
    """Position error (m), heading error (deg), the final pose (m, deg) and success: the
    loop ended ``done`` and ``pose`` is within the scenario's tolerances."""
    pos_err = head_err = None
    if pose is not None:
        pos_err, head_err = pose_error(pose)
    success = (loop_result == "done" and pos_err is not None
               and pos_err <= sc.position_tolerance
               and abs(head_err) <= sc.heading_tolerance)
    return {
        "result": "success" if success else "failure",
        "success": bool(success),
        "position_error_m": pos_err,
        "heading_error_deg": head_err,
        "final_pose": (None if pose is None else
                       {"x": pose[0], "z": pose[1], "phi_deg": math.degrees(pose[2])}),
    }


def loop_summary(result, loop, loop_time: float | None) -> dict:
    """The loop's side of the summary: result, phase, fault, cycles, timing, counters and the
    phase transitions (t: simulated s since the loop started)."""
    return {
        "loop_result": result.result,
        "final_phase": str(result.final_phase),
        "fault": result.fault,
        "stop_cause": result.stop_cause,
        "loop_time_s": loop_time,
        "cycles": result.cycles,
        "timing": dict(result.timing),
        "counters": dict(result.counters),
        "transitions": [{"t": tr.t - (loop.t_start or 0.0), "from": str(tr.source),
                         "to": str(tr.target), "cause": tr.cause}
                        for tr in result.transitions],
    }


def format_result(summary: dict) -> str:
    """One line: ``hil can: done after 35.7 s; final error 0.82 cm, -0.030 deg
    (tolerance 3 cm, 1 deg): SUCCESS``."""
    sc = summary.get("scenario", {})
    tol = (f"tolerance {100 * sc.get('position_tolerance', 0.03):g} cm, "
           f"{sc.get('heading_tolerance', 1.0):g} deg")
    if summary.get("position_error_m") is None:
        err = "final error unknown (no ground truth from the simulator)"
    else:
        err = (f"final error {100 * summary['position_error_m']:.2f} cm, "
               f"{summary['heading_error_deg']:+.3f} deg")
    how = summary.get("loop_result", summary.get("result"))
    fault = f"; fault: {summary['fault']}" if summary.get("fault") else ""
    t = summary.get("loop_time_s")
    when = f" after {t:.1f} s" if t is not None else ""
    verdict_text = "SUCCESS" if summary.get("success") else "FAILURE"
    return f"hil {summary.get('transport')}: {how}{when}; {err} ({tol}): {verdict_text}{fault}"
