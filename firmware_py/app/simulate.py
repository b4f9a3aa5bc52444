"""`tt1d simulate`: one offline closed-loop homing run (deterministic, not real time).

    tt1d simulate --initial=-4,-14,-24 --strategy paper --phi1 known --tensor metric
    tt1d simulate --initial=3,-6,-10 --tensor bearings --noise-deg 0.2 --outlier-ratio 0.2 \
        --landmarks 100 --rate 20 --seed 3 --json
    tt1d simulate --initial=-8,-12,-33.69 --strategy paper --plot out/
    tt1d simulate --tensor bearings --record runs/     # a run record with run.mcap

Prints the final pose (x, z m, phi deg), switch time, phase durations, success and the
chattering rate (sign changes of v and w per simulated second); `--json` prints one JSON
object instead. ``--record DIR`` writes a run record under DIR (``<date-time>-simulate/``:
telemetry.csv, events.jsonl, run.mcap, summary.json; `firmware_py.app.sim_record`) for
``tt1d report`` and Foxglove. Exit code 0: success, 1: the run failed (not done, or
outside the success tolerances; also: the figures could not be written), 2: bad usage or
configuration, or an unwritable ``--plot`` / ``--record`` directory (checked before the
run).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from pydantic import BaseModel, ValidationError

from firmware_py.app.config import validate_config
from firmware_py.app.output_paths import check_output_dir
from firmware_py.app.sim_record import SimRecorder
from firmware_py.app.usage import UsageError
from firmware_py.core.control import ControllerConfig
from firmware_py.core.schema import ConfigError, read_yaml, validate
from firmware_py.core.tensor import EstimationConfig
from hil_sim.cli_args import BadArgument, count, non_negative, parse_pose, positive, ratio, seed
from hil_sim.config import PlantConfig, check_start_pose
from hil_sim.offline import SimulationConfig, SimulationResult, run


def pose_arg(text: str) -> tuple[float, float, float]:
    """`parse_pose` (x m, z m, phi rad) away from the target (the origin)."""
    pose = parse_pose(text)
    try:
        return check_start_pose(pose)
    except ValueError as exc:
        raise BadArgument(f"initial pose {text!r}: {exc}") from None


# ------------------------------------------------------------------ configuration
def load_sections(path: str | None) -> dict[str, BaseModel]:
    """The controller, estimation, simulation and plant settings for a run.

    The file is the application configuration (`firmware_py.app.config`, validated whole:
    controller, estimation, and transport.plant when the transport is the simulator), plus
    an optional top-level `simulation` section (`SimulationConfig`) that only this command
    reads; it is taken out before the application config is validated. Missing sections
    take their defaults. Raises UsageError listing the problems."""
    if path is None:
        return {"controller": ControllerConfig(), "estimation": EstimationConfig(),
                "simulation": SimulationConfig(), "plant": PlantConfig()}
    try:
        data = read_yaml(path)
        sim_section = data.pop("simulation", None)
        cfg = validate_config(data, str(path))
        simulation = validate(SimulationConfig, sim_section or {}, f"{path}: simulation")
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    plant = cfg.transport.plant if cfg.transport.kind == "sim" else PlantConfig()
    return {"controller": cfg.controller, "estimation": cfg.estimation, "plant": plant,
            "simulation": simulation}


def _update(model: BaseModel, **changes) -> BaseModel:
    """model with the non-None changes applied, re-validated (UsageError on bad values)."""
    data = model.model_dump()
    data.update({k: v for k, v in changes.items() if v is not None})
    try:
        return type(model).model_validate(data)
    except ValidationError as exc:
        raise UsageError(str(exc)) from None


def configure(args) -> dict:
    """Config sections from --config, with the command-line flags applied on top."""
    s = load_sections(args.config)
    s["controller"] = _update(s["controller"], strategy=args.strategy, phi1_mode=args.phi1)
    sim = s["simulation"]
    sensor = _update(sim.sensor, noise_deg=args.noise_deg, outlier_ratio=args.outlier_ratio,
                     dropout_ratio=args.dropout_ratio)
    world = _update(sim.world, landmarks=args.landmarks)
    s["simulation"] = _update(sim, tensor=args.tensor, rate_hz=args.rate,
                              duration_s=args.duration, sensor=sensor.model_dump(),
                              world=world.model_dump())
    return s


# ------------------------------------------------------------------ command
def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="YAML", help="application config file (its controller, "
                   "estimation and transport.plant sections) plus an optional 'simulation' "
                   "section; flags override it")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="DIR", help="write the paper's figures (PNG) into DIR")
    p.add_argument("--record", metavar="DIR", help="write a run record (with run.mcap) "
                   "under DIR")


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="offline closed-loop homing simulation",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--initial", type=pose_arg, default=parse_pose("-4,-14,-24"),
                   metavar="X,Z,PHI_DEG",
                   help="initial pose, m, m, degrees (default -4,-14,-24; use --initial=-4,...)")
    p.add_argument("--strategy", choices=("paper", "aligned"), help="control strategy")
    p.add_argument("--phi1", choices=("known", "zero", "estimated"),
                   help="initial heading given to the controller")
    p.add_argument("--tensor", choices=("metric", "bearings"), help="tensor source")
    p.add_argument("--noise-deg", type=non_negative, help="bearing noise std, deg")
    p.add_argument("--outlier-ratio", type=ratio, help="wrong-match probability, [0, 1)")
    p.add_argument("--dropout-ratio", type=ratio, help="dropout probability, [0, 1)")
    p.add_argument("--landmarks", type=count, help="number of landmarks")
    p.add_argument("--seed", type=seed, default=0, help="random seed (default 0)")
    p.add_argument("--rate", type=positive, help="control and sensing rate, Hz")
    p.add_argument("--duration", type=positive, help="longest simulated time, s")
    add_common(p)
    p.set_defaults(func=main)


def report_text(r: SimulationResult) -> str:
    d = r.to_dict()
    f = d["final"]
    lines = [
        f"initial      x={d['initial']['x']:.3f} m  z={d['initial']['z']:.3f} m  "
        f"phi={d['initial']['phi_deg']:.2f} deg",
        f"final        x={f['x'] * 100:.3f} cm  z={f['z'] * 100:.3f} cm  "
        f"phi={f['phi_deg']:.4f} deg  (|p|={r.position_error_m * 100:.3f} cm)",
        f"strategy     {r.strategy}, phi1 {r.phi1_mode}, tensor {r.tensor}, "
        f"{r.rate_hz:g} Hz, seed {r.seed}",
        "switch time  " + ("-" if r.switch_time is None else f"{r.switch_time:.2f} s"),
        "phases       " + ", ".join(f"{k} {v:.2f} s" for k, v in r.phase_durations.items()),
        f"duration     {r.duration_s:.2f} s  done={r.done}  invalid cycles={r.invalid_cycles}",
        f"chattering   {r.chattering:.2f} sign changes/s (v {r.chattering_v:.2f}, "
        f"w {r.chattering_w:.2f})",
        f"success      {r.success}",
    ]
    return "\n".join(lines)


def main(args) -> int:
    try:
        s = configure(args)
        for option, path in (("--plot", args.plot), ("--record", args.record)):
            if path:
                check_output_dir(path, option)
    except UsageError as exc:
        print(f"tt1d simulate: {exc}", file=sys.stderr)
        return 2
    recorder = None
    if args.record:
        recorder = SimRecorder(args.record, {
            "command": "simulate", "seed": args.seed,
            "initial": {"x": args.initial[0], "z": args.initial[1],
                        "phi_deg": math.degrees(args.initial[2])},
            **{name: section.model_dump(mode="json") for name, section in s.items()}})
    r = run(args.initial, s["controller"], s["simulation"], estimation=s["estimation"],
            plant=s["plant"], seed=args.seed, record=args.plot is not None, observer=recorder)
    if recorder is not None:
        recorder.close(r)
    if args.plot:
        from firmware_py.app.plots import write_figures
        try:
            write_figures([r], args.plot)
        except OSError as exc:
            print(f"tt1d simulate: --plot {args.plot}: cannot write the figures: "
                  f"{exc.strerror or exc}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(r.to_dict()))
    else:
        print(report_text(r))
        if recorder is not None:
            print(f"run record   {recorder.path}")
    return 0 if r.success else 1
