"""`tt1d simulate`: one homing run of the firmware loop on the in-process simulator, on
virtual time (deterministic, as fast as the CPU allows; `firmware_py.app.closed_loop`).

    tt1d simulate                                   # the paper preset: pose 2 of Table I
    tt1d simulate --initial=-4,-14,-24 --strategy paper --phi1 known --tensor metric
    tt1d simulate --scale room --initial=1,-2,30 --seed 3 --json
    tt1d simulate --config robot.yaml --record runs/   # your robot, with a run record

The configuration is a whole tt1d file (``--config``; transport kind sim), or the scale
preset ``--scale`` (default paper) when none is given: robot limits, supervisor, loop and
the simulated scene act as they would on the robot. An optional top-level ``simulation``
section (`closed_loop.SimulationConfig`: duration, success tolerances) is read by this
command only. Flags override the file: ``--rate`` sets the loop rate and the frame rate,
the sensor and world flags the sim transport's.

Prints the final pose (x, z m, phi deg), switch time, phase durations, success and the
chattering rate (sign changes of the sent v and w per simulated second); ``--json``
prints one JSON object instead. ``--record DIR`` writes the loop's run record under DIR
(``<date-time>-simulate/``: telemetry.csv, events.jsonl, run.mcap, summary.json) for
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

from firmware_py.app.closed_loop import SimulationConfig, SimulationResult, simulate
from firmware_py.app.config import Tt1dConfig, merged, validate_config
from firmware_py.app.output_paths import check_output_dir
from firmware_py.app.usage import UsageError
from firmware_py.core.schema import ConfigError, read_yaml, validate
from firmware_py.data import PRESET_NAMES
from hil_sim.cli_args import BadArgument, count, non_negative, parse_pose, positive, ratio, seed
from hil_sim.config import check_start_pose


def pose_arg(text: str) -> tuple[float, float, float]:
    """`parse_pose` (x m, z m, phi rad) away from the target (the origin)."""
    pose = parse_pose(text)
    try:
        return check_start_pose(pose)
    except ValueError as exc:
        raise BadArgument(f"initial pose {text!r}: {exc}") from None


# ------------------------------------------------------------------ configuration
def flag_overrides(*, strategy=None, phi1=None, rate=None, initial=None, tensor=None,
                   seed=None, noise_deg=None, outlier_ratio=None, dropout_ratio=None,
                   landmarks=None) -> dict:
    """The configuration keys the command-line flags set (None: the flag is absent).
    ``initial`` is (x m, z m, phi rad) as `pose_arg` parses it, ``rate`` in Hz."""
    def given(**kv):
        return {k: v for k, v in kv.items() if v is not None}

    pose = None if initial is None else [initial[0], initial[1], math.degrees(initial[2])]
    sensor = given(noise_deg=noise_deg, outlier_ratio=outlier_ratio,
                   dropout_ratio=dropout_ratio)
    transport = given(tensor=tensor, seed=seed, frame_rate_hz=rate, initial_pose=pose,
                      sensor=sensor or None,
                      world=None if landmarks is None else {"landmarks": landmarks})
    return given(controller=given(strategy=strategy, phi1_mode=phi1) or None,
                 loop=None if rate is None else {"rate_hz": rate},
                 transport=transport or None)


#: The `tt1d simulate` flags that `flag_overrides` takes (argparse destinations).
FLAGS = ("strategy", "phi1", "rate", "initial", "tensor", "seed", "noise_deg",
         "outlier_ratio", "dropout_ratio", "landmarks")


def configure(path: str | None, scale: str | None, overrides: dict,
              duration_s: float | None = None) -> tuple[Tt1dConfig, SimulationConfig]:
    """(the run's configuration, its `SimulationConfig`) from the
    file at ``path`` (None: the preset ``scale``, default paper) with ``overrides`` laid on
    it; records are off unless the caller turns them on. Raises UsageError listing the
    problems (each with its key path)."""
    source = "<preset>" if path is None else str(path)
    try:
        data = {} if path is None else read_yaml(path)
        section = data.pop("simulation", None)
        if scale is not None or path is None:
            data["preset"] = scale or "paper"
        transport = data.get("transport")
        if isinstance(transport, dict) and transport.get("kind", "sim") != "sim":
            raise ConfigError(source, [f"transport.kind: tt1d simulate runs the in-process "
                                       f"simulator (kind 'sim'), got {transport['kind']!r}"])
        data = merged(data, overrides)
        data = merged(data, {"transport": {"kind": "sim"}, "logging": {"record": False}})
        cfg = validate_config(data, source)
        sim = validate(SimulationConfig, section or {}, f"{source}: simulation")
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    if duration_s is not None:
        sim = sim.model_copy(update={"duration_s": duration_s})
    return cfg, sim


# ------------------------------------------------------------------ command
def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="YAML", help="a tt1d configuration (transport kind "
                   "sim) plus an optional 'simulation' section; flags override it")
    p.add_argument("--scale", choices=PRESET_NAMES, help="the scale preset to start from "
                   "(default without --config: paper; with it: the file's)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="DIR", help="write the paper's figures (PNG) into DIR")
    p.add_argument("--record", metavar="DIR", help="write the loop's run record (with "
                   "run.mcap) under DIR")


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="one homing run of the firmware loop on the "
                              "in-process simulator", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--initial", type=pose_arg, metavar="X,Z,PHI_DEG",
                   help="initial pose, m, m, degrees (default: the configuration's; "
                   "use --initial=-4,...)")
    p.add_argument("--strategy", choices=("paper", "aligned"), help="control strategy")
    p.add_argument("--phi1", choices=("known", "zero", "estimated"),
                   help="initial heading given to the controller")
    p.add_argument("--tensor", choices=("metric", "bearings"), help="tensor source")
    p.add_argument("--noise-deg", type=non_negative, help="bearing noise std, deg")
    p.add_argument("--outlier-ratio", type=ratio, help="wrong-match probability, [0, 1)")
    p.add_argument("--dropout-ratio", type=ratio, help="dropout probability, [0, 1)")
    p.add_argument("--landmarks", type=count, help="number of landmarks")
    p.add_argument("--seed", type=seed, help="random seed (default: the configuration's)")
    p.add_argument("--rate", type=positive, help="loop and frame rate, Hz")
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
        f"duration     {r.duration_s:.2f} s  result={r.result}  done={r.done}  "
        f"invalid cycles={r.invalid_cycles}",
        f"speed        max |v| {r.max_speed:.3f} m/s, max |w| {r.max_turn_rate:.3f} rad/s",
        f"chattering   {r.chattering:.2f} sign changes/s (v {r.chattering_v:.2f}, "
        f"w {r.chattering_w:.2f})",
        f"success      {r.success}",
    ]
    if r.fault:
        lines.append(f"fault        {r.fault}")
    return "\n".join(lines)


def main(args) -> int:
    try:
        overrides = flag_overrides(**{name: getattr(args, name) for name in FLAGS})
        cfg, sim = configure(args.config, args.scale, overrides,
                                   args.duration)
        for option, path in (("--plot", args.plot), ("--record", args.record)):
            if path:
                check_output_dir(path, option)
    except UsageError as exc:
        print(f"tt1d simulate: {exc}", file=sys.stderr)
        return 2
    if args.record:
        cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(
            update={"record": True, "root_dir": str(args.record)})})
    r = simulate(cfg, sim, trace=args.plot is not None, record=bool(args.record))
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
        if r.record_dir is not None:
            print(f"run record   {r.record_dir}")
    return 0 if r.success else 1
