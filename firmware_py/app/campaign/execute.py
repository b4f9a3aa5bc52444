"""One campaign run, as a Dask task (`run_task`): the closed loop of `tt1d simulate`
(`hil_sim.offline.run` with the same sections and seed, hence the same result bit for
bit) or, with ``transport: hil``, one `tt1d hil` run (`hil_run.run_hil_once`).

A run never raises: an exception or the wall-time limit is a failed run whose
``failure`` names the controller's last phase and the reason (`outcome`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from firmware_py.app.campaign.floor import final_position_bound
from firmware_py.app.campaign.outcome import RunError, RunTimeout, failed_row, outcome_failure
from firmware_py.core.control import ControllerConfig
from firmware_py.core.tensor import EstimationConfig
from hil_sim.config import PlantConfig
from hil_sim.offline import SimulationConfig, make_controller, run


class WatchedController:
    """Forwards `step` to the run's controller; keeps its last phase and why its last
    output was invalid (``invalid``: the controller's ``invalid_<reason>`` diagnostic, None
    when valid), and raises `RunTimeout` once ``clock()`` (s) passes ``limit_s`` after
    construction."""

    def __init__(self, inner, limit_s: float, clock: Callable[[], float]):
        self.inner = inner
        self.limit_s = limit_s
        self.clock = clock
        self.deadline = clock() + limit_s
        self.phase = "start"
        self.invalid: str | None = None
        self.t = 0.0

    def step(self, t, estimate):
        if self.clock() > self.deadline:
            raise RunTimeout(self.limit_s, self.phase, self.t)
        out = self.inner.step(t, estimate)
        self.phase, self.t = str(out.phase), t
        self.invalid = None if out.valid else next(
            (k[len("invalid_"):] for k in (out.diagnostics or {}) if k.startswith("invalid_")),
            "unknown")
        return out


def simulation_config(settings: dict, p: dict) -> SimulationConfig:
    """The run's `SimulationConfig`: the campaign's with this run's sensor and landmarks."""
    sim = dict(settings["simulation"])
    sim["sensor"] = {**sim["sensor"], "noise_deg": p["noise_deg"],
                     "outlier_ratio": p["outlier_ratio"], "dropout_ratio": p["dropout_ratio"]}
    sim["world"] = {**sim["world"], "landmarks": p["landmarks"]}
    return SimulationConfig.model_validate(sim)


def start_pose(p: dict) -> tuple[float, float, float]:
    """(x m, z m, phi rad) of the run, converted as `tt1d simulate --initial` does."""
    return p["x0"], p["z0"], math.radians(p["phi0_deg"])


def _detail(invalid: str | None, invalid_cycles: int, estimate_failures: int) -> str:
    parts = [f"last output invalid: {invalid}"] if invalid else []
    parts.append(f"invalid cycles {invalid_cycles}, estimate failures {estimate_failures}")
    return f" ({'; '.join(parts)})"


def run_offline(settings: dict, p: dict, clock: Callable[[], float]) -> dict:
    """The offline run's result columns (no ``wall_s``); raises `RunError` (with the
    controller's last phase) for whatever the run raises."""
    ctl = ControllerConfig.model_validate(settings["controller"])
    sim = simulation_config(settings, p)
    estimation = EstimationConfig.model_validate(settings["estimation"])
    plant = PlantConfig.model_validate(settings["plant"])
    pose = start_pose(p)
    watched = WatchedController(make_controller(ctl, pose), settings["timeout_s"], clock)
    try:
        r = run(pose, ctl, sim, estimation=estimation, plant=plant, seed=p["seed"],
                record=False, controller=watched)
    except RunError:
        raise
    except Exception as exc:
        raise RunError(watched.phase, f"{type(exc).__name__}: {exc}") from exc
    d = r.to_dict()
    x, z, phi_deg = d["final"]["x"], d["final"]["z"], d["final"]["phi_deg"]
    tol_m, tol_deg = sim.success_position_m, sim.success_heading_deg
    failure = None if r.success else r.fault or outcome_failure(
        r.done, watched.phase, r.duration_s, (x, z, phi_deg),
        position_ok=max(abs(x), abs(z)) <= tol_m, heading_ok=abs(phi_deg) <= tol_deg,
        tol_m=tol_m, tol_deg=tol_deg,
        detail=_detail(watched.invalid, r.invalid_cycles, r.estimate_failures))
    return {"done": r.done, "success": r.success, "position_error_m": r.position_error_m,
            "heading_error_deg": r.heading_error_deg, "duration_s": r.duration_s,
            "failure": failure, "final_phase": watched.phase, "final_x": x, "final_z": z,
            "final_phi_deg": phi_deg, "switch_time_s": r.switch_time,
            "invalid_cycles": r.invalid_cycles, "estimate_failures": r.estimate_failures,
            "crb_position_m": final_position_bound(sim, pose, p["seed"])}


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
