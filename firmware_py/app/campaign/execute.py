"""One campaign run, as a Dask task (`run_task`): the firmware loop on the in-process
simulator (`closed_loop.simulate`, configured as `tt1d simulate --config DIR/simulate.yaml`
with the run's flags configures it, hence the same result bit for bit) or, with
``transport: hil``, one `tt1d hil` run (`hil_run.run_hil_once`).

A run never raises: an exception or the wall-time limit is a failed run whose
``failure`` names the controller's last phase and the reason (`outcome`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from firmware_py.app.campaign.floor import final_position_bound
from firmware_py.app.campaign.outcome import RunError, RunTimeout, failed_row, outcome_failure
from firmware_py.app.closed_loop import SimulationConfig, simulate
from firmware_py.app.config import Tt1dConfig, merged, validate_config
from firmware_py.app.simulate import flag_overrides
from firmware_py.core.reasons import FaultReason, InvalidReason


def start_pose(p: dict) -> tuple[float, float, float]:
    """(x m, z m, phi rad) of the run, converted as `tt1d simulate --initial` does."""
    return p["x0"], p["z0"], math.radians(p["phi0_deg"])


def run_flags(p: dict) -> dict:
    """The run's axes as the `tt1d simulate` flags of `reproduce.simulate_argv`."""
    return {"initial": start_pose(p), "noise_deg": p["noise_deg"],
            "outlier_ratio": p["outlier_ratio"], "dropout_ratio": p["dropout_ratio"],
            "landmarks": p["landmarks"], "seed": p["seed"]}


def run_config(settings: dict, p: dict) -> Tt1dConfig:
    """The run's configuration: the campaign's with the run's axes laid on it."""
    return validate_config(merged(settings["config"], flag_overrides(**run_flags(p))),
                           "<campaign run>")


def _detail(invalid: InvalidReason | None, invalid_cycles: int, estimate_failures: int) -> str:
    parts = [f"last output invalid: {invalid.value}"] if invalid is not None else []
    parts.append(f"invalid cycles {invalid_cycles}, estimate failures {estimate_failures}")
    return f" ({'; '.join(parts)})"


def run_offline(settings: dict, p: dict, clock: Callable[[], float]) -> dict:
    """The offline run's result columns (no ``wall_s``); raises `RunError` (with the
    controller's last phase) for whatever the run raises, `RunTimeout` past the wall-time
    limit."""
    cfg = run_config(settings, p)
    sim = SimulationConfig.model_validate(settings["simulation"])
    limit = settings["timeout_s"]
    try:
        r = simulate(cfg, sim, wall_limit_s=limit, wall_clock=clock)
    except Exception as exc:
        raise RunError("start", f"{type(exc).__name__}: {exc}") from exc
    if r.result == "error":
        raise RunError(r.last_phase, r.fault or "internal error")
    fault = None
    if r.fault_reason is FaultReason.CONTROLLER_FAULT:
        fault = r.controller_fault       # "<phase>: <why>", the controller's own words
    elif r.fault:
        fault = f"{r.last_phase}: {r.fault}"
    if r.result == "stopped" and r.stop_cause:
        raise RunTimeout(limit, r.last_phase, r.duration_s)
    d = r.to_dict()
    x, z, phi_deg = d["final"]["x"], d["final"]["z"], d["final"]["phi_deg"]
    tol_m, tol_deg = sim.success_position_m, sim.success_heading_deg
    phase = "done" if r.done else r.last_phase
    failure = None if r.success else fault or outcome_failure(
        r.done, phase, r.duration_s, (x, z, phi_deg),
        position_ok=max(abs(x), abs(z)) <= tol_m, heading_ok=abs(phi_deg) <= tol_deg,
        tol_m=tol_m, tol_deg=tol_deg,
        detail=_detail(r.last_invalid, r.invalid_cycles, r.estimate_failures))
    return {"done": r.done, "success": r.success, "position_error_m": r.position_error_m,
            "heading_error_deg": r.heading_error_deg, "duration_s": r.duration_s,
            "failure": failure, "final_phase": phase,
            "final_x": x, "final_z": z, "final_phi_deg": phi_deg,
            "switch_time_s": r.switch_time, "invalid_cycles": r.invalid_cycles,
            "estimate_failures": r.estimate_failures,
            "crb_position_m": final_position_bound(cfg, start_pose(p))}


def run_hil(settings: dict, p: dict, clock: Callable[[], float]) -> dict:
    """`hil_run.run_hil_once`, imported only by HIL campaigns (like `tt1d hil`, it loads
    the protocol libraries and the renderer)."""
    from firmware_py.app.campaign.hil_run import run_hil_once

    return run_hil_once(settings, p, clock)


RUNNERS: dict[str, Callable[[dict, dict, Callable[[], float]], dict]] = {
    "offline": run_offline, "hil": run_hil}


def run_task(settings: dict, p: dict, key: str,
             clock: Callable[[], float] = time.monotonic) -> dict:
    """One run -> its row (`outcome.RESULT_COLUMNS`, the axes, ``key``). Never raises."""
    transport = settings["transport"]
    t0 = clock()
    try:
        values = RUNNERS[transport](settings, p, clock)
    except RunError as exc:
        return failed_row(p, key, transport, f"{exc.phase}: {exc}", clock() - t0, exc.phase)
    except Exception as exc:  # noqa: BLE001 - every failure of a run is a result
        return failed_row(p, key, transport, f"start: {type(exc).__name__}: {exc}",
                          clock() - t0)
    return {"key": key, **p, **values, "wall_s": clock() - t0, "transport": transport}
