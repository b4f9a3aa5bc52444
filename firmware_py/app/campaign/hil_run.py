"""``transport: hil``: a campaign run as one `tt1d hil` run (the firmware loop in this
process, the simulated base in another, over CAN or MAVLink on loopback, at the
campaign's time scale). Real time, so not bit-for-bit repeatable.

The run's scenario (start pose, seed, world, sensor, tolerances, time scale, wall-time
limit) and controller configuration (the bundled ``hil-<link>.yaml`` with the campaign's
controller and estimation sections, its rate, its longest run; no run record) are
written into a temporary directory and handed to `firmware_py.app.hil.run.run_hil`.
"""

from __future__ import annotations

import argparse
import io
import logging
import math
import tempfile
from collections.abc import Callable
from pathlib import Path

import yaml

from firmware_py.app import hil
from firmware_py.app.campaign.outcome import RunError, outcome_failure
from firmware_py.app.hil.run import run_hil
from firmware_py.app.usage import UsageError
from firmware_py.core.schema import parse_yaml
from firmware_py.data import data_file

#: Longest wall time `hil_sim.scenario.Scenario` accepts, s.
MAX_WALL_TIME_S = 3600.0


def scenario_data(settings: dict, p: dict) -> dict:
    """The `hil_sim.scenario.Scenario` mapping of the run."""
    sim, config = settings["simulation"], settings["config"]
    return {
        "name": "campaign", "transport": settings["hil"]["link"],
        "camera": settings["hil"]["camera"],
        "initial": [p["x0"], p["z0"], p["phi0_deg"]], "seed": p["seed"],
        "world": {**config["transport"]["world"], "landmarks": p["landmarks"]},
        "sensor": {**config["transport"]["sensor"], "noise_deg": p["noise_deg"],
                   "outlier_ratio": p["outlier_ratio"], "dropout_ratio": p["dropout_ratio"]},
        "time_scale": settings["hil"]["time_scale"],
        "bearing_rate": config["loop"]["rate_hz"],
        "position_tolerance": sim["success_position_m"],
        "heading_tolerance": sim["success_heading_deg"],
        "max_wall_time": min(settings["timeout_s"], MAX_WALL_TIME_S),
    }


def controller_data(settings: dict) -> dict:
    """The controller side's tt1d configuration mapping of the run."""
    source = data_file(f"hil-{settings['hil']['link']}.yaml")
    data = parse_yaml(source.read_text(encoding="utf-8"), str(source))
    config = settings["config"]
    data["controller"] = dict(config["controller"])
    data["estimation"] = dict(config["estimation"])
    data["loop"] = {**(data.get("loop") or {}), "rate_hz": config["loop"]["rate_hz"]}
    data["supervisor"] = {**(data.get("supervisor") or {}),
                          "max_run_time": settings["simulation"]["duration_s"]}
    data["logging"] = {**(data.get("logging") or {}), "record": False}
    return data


def _parse_hil_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="tt1d")
    hil.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["hil", *argv])


def run_hil_once(settings: dict, p: dict, clock: Callable[[], float]) -> dict:
    """The HIL run's result columns (no ``wall_s``); raises `RunError` (phase ``start``)
    when it cannot start (bad scenario or configuration, a simulator that never got
    ready). ``clock`` is unused: the scenario's ``max_wall_time`` bounds the run."""
    # python-can's socketcand client warns on every TCP read that splits a frame (normal
    # on loopback), as in `tt1d hil`
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory(prefix="tt1d-campaign-hil-") as tmp:
        scenario, config = Path(tmp) / "scenario.yaml", Path(tmp) / "controller.yaml"
        scenario.write_text(yaml.safe_dump(scenario_data(settings, p)), encoding="utf-8")
        config.write_text(yaml.safe_dump(controller_data(settings)), encoding="utf-8")
        args = _parse_hil_args(["--scenario", str(scenario), "--config", str(config),
                                "--run-root", str(Path(tmp) / "runs")])
        try:
            _, s = run_hil(args, progress_stream=io.StringIO())
        except UsageError as exc:
            raise RunError("start", f"UsageError: {exc}") from None
    if s.get("result") == "error":
        raise RunError("start", str(s.get("error")))
    phase = str(s.get("final_phase"))
    done = s.get("loop_result") == "done"
    pose = s.get("final_pose") or {}
    final = (pose.get("x", math.nan), pose.get("z", math.nan), pose.get("phi_deg", math.nan))
    pos = s.get("position_error_m")
    head = s.get("heading_error_deg")
    sim = settings["simulation"]
    duration = s.get("loop_time_s")
    detail = f" (loop {s.get('loop_result')}; fault {s.get('fault')})"
    if s.get("success"):
        failure = None
    elif pos is None:
        failure = f"{phase}: no ground truth from the simulator{detail}"
    else:
        failure = outcome_failure(
            done, phase, duration if duration is not None else math.nan, final,
            position_ok=pos <= sim["success_position_m"],
            heading_ok=abs(head) <= sim["success_heading_deg"],
            tol_m=sim["success_position_m"], tol_deg=sim["success_heading_deg"],
            detail=detail) or f"{phase}: {s.get('loop_result')}{detail}"
    return {"done": done, "success": bool(s.get("success")),
            "position_error_m": math.nan if pos is None else float(pos),
            "heading_error_deg": math.nan if head is None else abs(float(head)),
            "duration_s": math.nan if duration is None else float(duration),
            "failure": failure, "final_phase": phase, "final_x": float(final[0]),
            "final_z": float(final[1]), "final_phi_deg": float(final[2]),
            "switch_time_s": None, "invalid_cycles": None,
            "estimate_failures": None}
