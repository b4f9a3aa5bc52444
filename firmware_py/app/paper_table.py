"""`tt1d paper-table`: the paper's Table I reproduced beside ours.

The four initial poses of section V, the paper's gains, the `paper` strategy, the metric
tensor, with phi1 known and with phi1 fixed to 0 in the controller, each run through the
firmware loop (`closed_loop.simulate`) at `TABLE_RATE_HZ` on the paper preset: the
paper's robot, limited only by the controller's own saturation (docs/control.md).
``--config`` replaces the preset by a file (its strategy, phi1 mode and tensor are set
as above). Prints our final x, z (cm) and phi (deg) next to Table I's. Exit code 0 when
every run is done and within the acceptance tolerances (|x|, |z| <= 2 cm, |phi| <= 0.5
deg), 1 otherwise, 2 bad usage.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from firmware_py.app.closed_loop import simulate
from firmware_py.app.simulate import add_common, configure
from firmware_py.app.usage import UsageError
from firmware_py.core.angles import wrap
from hil_sim.offline import PAPER_POSES

#: Table I of the paper: final (x cm, z cm, phi deg) per initial pose, for phi1 known and
#: phi1 fixed to 0 in the controller (reference data, printed beside our figures).
TABLE_I: dict[str, tuple[tuple[float, float, float], ...]] = {
    "known": ((0.0299, 0.0314, -0.7235), (0.7873, 0.5758, -1.1477), (0.0, -0.1454, 0.0),
              (0.7525, 1.6134, -0.3081)),
    "zero": ((0.0877, 0.1032, -0.8248), (0.7041, 0.7197, -0.9436), (0.0, -0.1454, 0.0),
             (0.5639, 1.6887, 0.0254)),
}

ACCEPT_CM = 2.0
ACCEPT_DEG = 0.5
TABLE_RATE_HZ = 100.0   # loop and frame rate of the table's runs, Hz


def register(subparsers) -> None:
    p = subparsers.add_parser("paper-table", help="reproduce the paper's Table I",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common(p)
    p.set_defaults(func=main)


def table(path: str | None = None, scale: str | None = None, record: bool = False
          ) -> tuple[list[dict], list]:
    """Rows (dicts, cm and deg) for the 4 poses x 2 phi1 modes, and the results
    (`closed_loop.SimulationResult`, with traces when ``record``); the configuration as
    `simulate.configure` reads it. Raises UsageError for a bad file."""
    rows, results = [], []
    for mode in ("known", "zero"):
        for pose, paper in zip(PAPER_POSES, TABLE_I[mode], strict=True):
            overrides = {"controller": {"strategy": "paper", "phi1_mode": mode},
                         "loop": {"rate_hz": TABLE_RATE_HZ},
                         "transport": {"tensor": "metric", "initial_pose": list(pose),
                                       "frame_rate_hz": TABLE_RATE_HZ}}
            cfg, sim = configure(path, scale, overrides)
            r = simulate(cfg, sim, trace=record)
            x, z, phi = r.final
            ours = (100.0 * x, 100.0 * z, math.degrees(wrap(phi)))
            rows.append({
                "initial": {"x": pose[0], "z": pose[1], "phi_deg": pose[2]},
                "phi1": mode,
                "ours": {"x_cm": ours[0], "z_cm": ours[1], "phi_deg": ours[2]},
                "paper": {"x_cm": paper[0], "z_cm": paper[1], "phi_deg": paper[2]},
                "switch_time": r.switch_time, "done": r.done,
                "within_acceptance": bool(r.done and abs(ours[0]) <= ACCEPT_CM
                                          and abs(ours[1]) <= ACCEPT_CM
                                          and abs(ours[2]) <= ACCEPT_DEG),
            })
            results.append(r)
    return rows, results


def format_table(rows: list[dict]) -> str:
    head = (f"{'initial (m, m, deg)':<22}{'phi1':<6}{'x cm':>9}{'z cm':>9}{'phi deg':>9}"
            f"  | {'Table I x':>9}{'z':>8}{'phi':>8}  {'switch s':>8}  ok")
    out = [head, "-" * len(head)]
    for r in rows:
        i, o, p = r["initial"], r["ours"], r["paper"]
        sw = "-" if r["switch_time"] is None else f"{r['switch_time']:.2f}"
        out.append(f"({i['x']:g}, {i['z']:g}, {i['phi_deg']:g})".ljust(22) + f"{r['phi1']:<6}"
                   f"{o['x_cm']:9.4f}{o['z_cm']:9.4f}{o['phi_deg']:9.4f}  | "
                   f"{p['x_cm']:9.4f}{p['z_cm']:8.4f}{p['phi_deg']:8.4f}  {sw:>8}  "
                   f"{'yes' if r['within_acceptance'] else 'NO'}")
    return "\n".join(out)


def main(args) -> int:
    try:
        rows, results = table(args.config, args.scale, record=args.plot is not None)
    except UsageError as exc:
        print(f"tt1d paper-table: {exc}", file=sys.stderr)
        return 2
    if args.plot:
        from pathlib import Path

        from firmware_py.app.plots import write_figures
        write_figures(results[:4], Path(args.plot) / "phi1_known")
        write_figures(results[4:], Path(args.plot) / "phi1_zero")
    if args.json:
        print(json.dumps({"rows": rows,
                          "all_within_acceptance": all(r["within_acceptance"] for r in rows)}))
    else:
        print(format_table(rows))
    return 0 if all(r["within_acceptance"] for r in rows) else 1
