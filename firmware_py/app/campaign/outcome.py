"""What a campaign run produced: the result columns, the failed-run row and the
``failure`` text (the controller's last phase, then the reason). Units: m, deg, s."""

from __future__ import annotations

import math

#: Result columns and their types (besides ``key`` and the axes of `spec.RunParams`).
RESULT_COLUMNS: dict[str, str] = {
    "done": "bool", "success": "bool", "position_error_m": "float",
    "heading_error_deg": "float", "duration_s": "float", "wall_s": "float",
    "failure": "str", "final_phase": "str", "final_x": "float", "final_z": "float",
    "final_phi_deg": "float", "switch_time_s": "float", "invalid_cycles": "int",
    "estimate_failures": "int", "transport": "str", "crb_position_m": "float",
}


class RunError(Exception):
    """A run that ended without a result; ``phase``: the controller's last phase."""

    def __init__(self, phase: str, message: str):
        self.phase = phase
        super().__init__(message)


class RunTimeout(RunError):
    """The run's wall-time limit passed (t: simulated s)."""

    def __init__(self, limit_s: float, phase: str, t: float):
        super().__init__(phase, f"wall-time limit {limit_s:g} s reached at t={t:.1f} s "
                                "(simulated)")


def outcome_failure(done: bool, phase: str, duration_s: float, final, *, position_ok: bool,
                    heading_ok: bool, tol_m: float, tol_deg: float,
                    detail: str = "") -> str | None:
    """The failure of a finished run (None: success): not done, or done with the final
    pose (x m, z m, phi deg) outside the tolerances (tol_m m, tol_deg deg)."""
    if not done:
        return f"{phase}: not done after {duration_s:.1f} s{detail}"
    x, z, phi_deg = final
    problems = []
    if not position_ok:
        problems.append(f"position error {math.hypot(x, z):.3f} m (|x| {abs(x):.3f}, "
                        f"|z| {abs(z):.3f}) over {tol_m:g} m")
    if not heading_ok:
        problems.append(f"heading error {abs(phi_deg):.3f} deg over {tol_deg:g} deg")
    return f"{phase}: " + ", ".join(problems) if problems else None


def failed_row(p: dict, key: str, transport: str, failure: str, wall_s: float = math.nan,
               phase: str | None = None) -> dict:
    """The row of a run that ended without a result (exception, timeout, dead worker)."""
    return {"key": key, **p, "done": False, "success": False,
            "position_error_m": math.nan, "heading_error_deg": math.nan,
            "duration_s": math.nan, "wall_s": wall_s, "failure": failure,
            "final_phase": phase, "final_x": math.nan, "final_z": math.nan,
            "final_phi_deg": math.nan, "switch_time_s": None, "invalid_cycles": None,
            "estimate_failures": None, "transport": transport, "crb_position_m": math.nan}
