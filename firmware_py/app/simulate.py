"""`tt1d simulate`: one offline closed-loop homing run (deterministic, not real time).

    tt1d simulate --initial=-4,-14,-24 --strategy paper --phi1 known --tensor metric
    tt1d simulate --initial=3,-6,-10 --tensor bearings --noise-deg 0.2 --outlier-ratio 0.2 \
        --landmarks 100 --rate 20 --seed 3 --json
    tt1d simulate --initial=-8,-12,-33.69 --strategy paper --plot out/

Prints the final pose (x, z m, phi deg), switch time, phase durations, success and the
chattering rate (sign changes of v and w per simulated second); `--json` prints one JSON
object instead. Exit code 0: success, 1: the run failed (not done, or outside the success
tolerances), 2: bad usage or configuration.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from pydantic import BaseModel, ValidationError

from firmware_py.core.tensor import EstimationConfig
from hil_sim.offline import SimulationConfig, SimulationResult, parse_pose, run
from hil_sim.plant import PlantConfig


class UsageError(ValueError):
    """Bad command-line or configuration input (exit code 2)."""


def pose_arg(text: str) -> tuple[float, float, float]:
    try:
        pose = parse_pose(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if math.hypot(pose[0], pose[1]) < 1e-6:
        raise argparse.ArgumentTypeError(f"initial position {text!r} coincides with the target "
                                         "(the origin)")
    return pose


def _number(text: str, lo: float | None, lo_open: bool, hi: float | None = None,
            hi_open: bool = False) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise argparse.ArgumentTypeError(f"must be {'>' if lo_open else '>='} {lo:g}, got {text}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise argparse.ArgumentTypeError(f"must be {'<' if hi_open else '<='} {hi:g}, got {text}")
    return v


def positive(text: str) -> float:
    return _number(text, 0.0, True)


def non_negative(text: str) -> float:
    return _number(text, 0.0, False)


def ratio(text: str) -> float:
    return _number(text, 0.0, False, 1.0, True)


def count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return v


def seed_arg(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


# ------------------------------------------------------------------ configuration
def _controller_config_cls():
    from firmware_py.core.control import ControllerConfig
    return ControllerConfig


def load_sections(path: str | None) -> dict[str, BaseModel]:
    """The controller, estimation, simulation and plant settings for a run.

    The file is the application configuration (`firmware_py.app.config`, validated by its
    `validate_config`: controller, estimation, and transport.plant when the transport is the
    simulator), plus an optional top-level `simulation` section (`SimulationConfig`) that
    only this command reads; it is taken out before the application config is validated
    unless `Tt1dConfig` has a `simulation` field itself. Without `firmware_py.app.config` the
    sections controller, estimation, simulation and plant are read directly. Missing
    sections take their defaults. Raises UsageError listing the problems."""
    if path is None:
        return {"controller": _controller_config_cls()(), "estimation": EstimationConfig(),
                "simulation": SimulationConfig(), "plant": PlantConfig()}
    try:
        from firmware_py.app import config as app_config
    except ImportError:
        app_config = None
    data = _read_yaml(path, app_config)
    if app_config is not None and "simulation" in app_config.Tt1dConfig.model_fields:
        sim_section = None
    else:
        sim_section = data.pop("simulation", None)
    if app_config is not None:
        try:
            cfg = app_config.validate_config(data, str(path))
        except app_config.ConfigError as exc:
            raise UsageError(str(exc)) from None
        sections = {"controller": cfg.controller, "estimation": cfg.estimation,
                    "plant": getattr(cfg.transport, "plant", PlantConfig())}
        if sim_section is None:
            sim_section = getattr(cfg, "simulation", None)
    else:
        sections = {name: _section(path, name, data.get(name), model) for name, model in
                    (("controller", _controller_config_cls()), ("estimation", EstimationConfig),
                     ("plant", PlantConfig))}
    sections["simulation"] = _section(path, "simulation", sim_section, SimulationConfig)
    return sections


def _section(path, name: str, section, model):
    if isinstance(section, model):
        return section
    if section is None:
        section = {}
    if not isinstance(section, dict):
        raise UsageError(f"{path}: section '{name}' must be a mapping")
    try:
        return model.model_validate(section)
    except ValidationError as exc:
        raise UsageError(f"{path}: invalid '{name}' section:\n{exc}") from None


def _read_yaml(path: str, app_config) -> dict:
    import yaml
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"cannot read config {path}: {exc}") from None
    if app_config is not None:
        try:
            return app_config.parse_yaml(text, str(path))
        except app_config.ConfigError as exc:
            raise UsageError(str(exc)) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise UsageError(f"config {path} is not valid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UsageError(f"config {path} must be a mapping of sections")
    return data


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
    p.add_argument("--seed", type=seed_arg, default=0, help="random seed (default 0)")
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
    except UsageError as exc:
        print(f"tt1d simulate: {exc}", file=sys.stderr)
        return 2
    r = run(args.initial, s["controller"], s["simulation"], estimation=s["estimation"],
            plant=s["plant"], seed=args.seed, record=args.plot is not None)
    if args.plot:
        from firmware_py.app.plots import write_figures
        write_figures([r], args.plot)
    if args.json:
        print(json.dumps(r.to_dict()))
    else:
        print(report_text(r))
    return 0 if r.success else 1
