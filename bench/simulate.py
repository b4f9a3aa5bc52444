"""Benchmark of the simulated closed loop (the firmware loop on the sim transport, virtual
time: `firmware_py.app.closed_loop`), and the acceptance sweeps of issue 3.

    python bench/simulate.py [--json]               # speed
    python bench/simulate.py --acceptance [--json]  # + the metric acceptance sweeps

Speed, in this process after the compiled estimation kernels are loaded
(`estimator.warm_up`):
* a `paper` run in metric mode at 100 Hz (a 160 s run in under 1 s wall) and an `aligned`
  run in bearings mode (the paper preset: 100 landmarks, 0.2 deg, 20 % outliers, 20 Hz);
* campaign throughput: the first ``--campaign-runs`` runs of the bundled paper-catchment
  campaign, one after the other through `execute.run_task` (one worker, no Dask; goal:
  >= 4000 runs/h per worker);
and in fresh processes (the interpreter start, imports, the kernels' cache load and the exit
included; the numba cache warm after one untimed run, the project's bytecode compiled as a
wheel install leaves it: `compile_bytecode`):
* `tt1d simulate --tensor bearings` (goal: >= 100x real time);
* `tt1d check-config` (goal: <= 0.3 s; it must not import numba: checked).
Acceptance (issue 3): paper/metric 4 poses x phi1 {known, zero} (<= 2 cm, 0.5 deg);
aligned/metric the 4 poses + 20 spread poses (<= 0.5 cm, 0.1 deg). The bearings sweeps
(4 poses x N seeds per noise level, both scales) are bench/homing_noise.py.
"""

from __future__ import annotations

import argparse
import compileall
import json
import math
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np

from firmware_py.app.campaign.execute import run_task
from firmware_py.app.campaign.spec import expand, load_spec
from firmware_py.app.closed_loop import SimulationConfig, simulate
from firmware_py.app.config import validate_config
from firmware_py.core.estimator import warm_up
from hil_sim.offline import PAPER_POSES, spread_poses

PROCESS_GOAL = 100.0      # simulated s per wall s of `tt1d simulate --tensor bearings`
CAMPAIGN_GOAL = 4000.0    # paper-catchment runs per hour and worker
CHECK_CONFIG_GOAL = 0.3   # s, `tt1d check-config` in a fresh process
CLI_RUN = ["simulate", "--initial=-4,-14,-24", "--tensor", "bearings", "--noise-deg", "0.2",
           "--outlier-ratio", "0.2", "--landmarks", "100", "--rate", "20", "--seed", "0",
           "--json"]


def paper_config(pose_deg, **changes):
    """The paper preset's configuration from ``pose_deg`` (x m, z m, phi deg)."""
    controller = changes.pop("controller", {})
    rate = changes.pop("rate_hz", None)
    transport = {"kind": "sim", "initial_pose": list(pose_deg), **changes}
    data = {"preset": "paper", "controller": controller, "transport": transport,
            "logging": {"record": False}}
    if rate is not None:
        data["loop"] = {"rate_hz": rate}
        transport["frame_rate_hz"] = rate
    return validate_config(data)


def speed(mode: str, repeats: int = 3) -> dict:
    if mode == "metric":
        cfg = paper_config(PAPER_POSES[1], tensor="metric", rate_hz=100.0,
                           controller={"strategy": "paper", "phi1_mode": "known"})
    else:
        cfg = paper_config(PAPER_POSES[1], tensor="bearings")
    sim = SimulationConfig(duration_s=160.0)
    best = math.inf
    r = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = simulate(cfg, sim)
        best = min(best, time.perf_counter() - t0)
    ratio = r.duration_s / best
    return {"mode": mode, "rate_hz": cfg.loop.rate_hz, "simulated_s": r.duration_s,
            "wall_s": best, "sim_s_per_wall_s": ratio,
            "wall_s_for_160s": 160.0 / ratio,
            "cycles_per_s": r.duration_s * cfg.loop.rate_hz / best}


def campaign_speed(n: int) -> dict:
    """The first n runs of paper-catchment through `run_task`, one after the other."""
    spec = load_spec("paper-catchment")
    settings = spec.settings()
    runs = expand(spec)[:n]
    t0 = time.perf_counter()
    rows = [run_task(settings, r.as_dict(), r.key(settings)) for r in runs]
    wall = time.perf_counter() - t0
    rate = 3600.0 * len(rows) / wall
    return {"runs": len(rows), "wall_s": wall, "runs_per_hour": rate,
            "succeeded": sum(bool(r["success"]) for r in rows), "goal": CAMPAIGN_GOAL,
            "goal_met": bool(rate >= CAMPAIGN_GOAL)}


def compile_bytecode() -> None:
    """Byte-compile the project's packages, as installing its wheel does (pip compiles
    every module). Without it an editable checkout under ``PYTHONDONTWRITEBYTECODE`` (set
    on this machine) compiles each module from source in every process: 0.1 s more."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for package in ("firmware_py", "drivers", "hil_sim"):
        compileall.compile_dir(os.path.join(root, package), quiet=1)


def process_speed(repeats: int = 5) -> dict:
    """`tt1d simulate` (the bearings run of `speed`) in fresh processes: simulated s per
    wall s with the interpreter start, the imports, the kernels' cache load and the exit
    included (best and median of `repeats`, the bytecode compiled as a wheel install
    leaves it, after one untimed run that fills numba's cache)."""
    compile_bytecode()
    cmd = [sys.executable, "-m", "firmware_py.app.cli", *CLI_RUN]
    subprocess.run(cmd, check=False, capture_output=True, timeout=900)
    walls, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        p = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=900)
        walls.append(time.perf_counter() - t0)
        out = json.loads(p.stdout)
    best, median = min(walls), float(np.median(walls))
    ratio = out["duration_s"] / best
    return {"mode": "bearings (tt1d simulate, process)", "rate_hz": out["rate_hz"],
            "simulated_s": out["duration_s"], "wall_s": best, "wall_s_median": median,
            "sim_s_per_wall_s": ratio, "sim_s_per_wall_s_median": out["duration_s"] / median,
            "wall_s_for_160s": 160.0 / ratio, "goal": PROCESS_GOAL,
            "goal_met": bool(ratio >= PROCESS_GOAL)}


def check_config_speed(repeats: int = 5) -> dict:
    """`tt1d check-config` (the embedded default) in fresh processes: best wall time, and
    whether numba was imported (it must not be)."""
    cmd = [sys.executable, "-m", "firmware_py.app.cli", "check-config"]
    probe = [sys.executable, "-c", "import sys; from firmware_py.app.cli import main; "
             "code = main(['check-config']); print('numba' in sys.modules, file=sys.stderr)"]
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, timeout=60)
        best = min(best, time.perf_counter() - t0)
    p = subprocess.run(probe, check=True, capture_output=True, text=True, timeout=60)
    numba = p.stderr.strip().splitlines()[-1] == "True"
    return {"wall_s": best, "imports_numba": numba, "goal_s": CHECK_CONFIG_GOAL,
            "goal_met": bool(best <= CHECK_CONFIG_GOAL and not numba)}


def _row(r) -> dict:
    return {"initial": [r.initial[0], r.initial[1], math.degrees(r.initial[2])],
            "x_cm": 100 * r.final[0], "z_cm": 100 * r.final[1],
            "phi_deg": math.degrees(math.atan2(math.sin(r.final[2]), math.cos(r.final[2]))),
            "err_cm": 100 * r.position_error_m, "done": r.done, "seed": r.seed,
            "duration_s": r.duration_s, "switch_time": r.switch_time}


def _summary(rows, cm, deg, median_cm=None) -> dict:
    e = np.array([r["err_cm"] for r in rows])
    a = np.array([abs(r["phi_deg"]) for r in rows])
    worst_xz = max(max(abs(r["x_cm"]), abs(r["z_cm"])) for r in rows)
    ok = bool(all(r["done"] for r in rows) and worst_xz <= cm and a.max() <= deg
              and (median_cm is None or np.median(e) <= median_cm))
    return {"runs": len(rows), "worst_xz_cm": worst_xz, "worst_phi_deg": float(a.max()),
            "err_cm_min": float(e.min()), "err_cm_median": float(np.median(e)),
            "err_cm_p90": float(np.percentile(e, 90)), "err_cm_max": float(e.max()),
            "phi_deg_median": float(np.median(a)), "all_done": all(r["done"] for r in rows),
            "pass": ok, "rows": rows}


def acceptance() -> dict:
    out = {}
    rows = []
    sim = SimulationConfig()
    for mode in ("known", "zero"):
        for p in PAPER_POSES:
            cfg = paper_config(p, tensor="metric", rate_hz=100.0,
                               controller={"strategy": "paper", "phi1_mode": mode})
            rows.append(_row(simulate(cfg, sim)) | {"phi1": mode})
    out["paper_metric"] = _summary(rows, 2.0, 0.5)
    rows = [_row(simulate(paper_config(p, tensor="metric", rate_hz=100.0), sim))
            for p in list(PAPER_POSES) + spread_poses(20)]
    out["aligned_metric"] = _summary(rows, 0.5, 0.1)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--acceptance", action="store_true", help="also run the acceptance sweeps")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-process", action="store_true",
                    help="skip the fresh-process timings")
    ap.add_argument("--campaign-runs", type=int, default=40,
                    help="paper-catchment runs of the throughput figure (0: skip)")
    a = ap.parse_args(argv)
    warm_up()
    result = {"speed": [speed("metric", a.repeats), speed("bearings", 1)]}
    if a.campaign_runs > 0:
        result["campaign"] = campaign_speed(a.campaign_runs)
    if not a.no_process:
        result["speed"].append(process_speed())
        result["check_config"] = check_config_speed()
    if a.acceptance:
        result["acceptance"] = acceptance()
    if a.json:
        print(json.dumps(result))
        return 0
    print(f"{'mode':<10}{'rate Hz':>8}{'sim s':>8}{'wall s':>8}{'sim s/wall s':>14}"
          f"{'wall s per 160 s':>18}")
    for s in result["speed"]:
        print(f"{s['mode']:<10}{s['rate_hz']:8.0f}{s['simulated_s']:8.1f}{s['wall_s']:8.3f}"
              f"{s['sim_s_per_wall_s']:14.1f}{s['wall_s_for_160s']:18.3f}")
        if "goal" in s:
            print(f"  goal >= {s['goal']:g}x real time, start included: "
                  f"{'met' if s['goal_met'] else 'NOT met'} (best of the runs; median "
                  f"{s['sim_s_per_wall_s_median']:.1f}x)")
    if "campaign" in result:
        c = result["campaign"]
        print(f"\npaper-catchment, first {c['runs']} runs on one worker: {c['wall_s']:.1f} s, "
              f"{c['runs_per_hour']:.0f} runs/h ({c['succeeded']} succeeded); goal >= "
              f"{c['goal']:g} runs/h: {'met' if c['goal_met'] else 'NOT met'}")
    if "check_config" in result:
        c = result["check_config"]
        print(f"tt1d check-config: {c['wall_s']:.3f} s, numba imported: {c['imports_numba']}; "
              f"goal <= {c['goal_s']:g} s without numba: {'met' if c['goal_met'] else 'NOT met'}")
    for name, s in result.get("acceptance", {}).items():
        print(f"\n{name}: {s['runs']} runs, pass={s['pass']}, all done={s['all_done']}")
        print(f"  worst |x|,|z| {s['worst_xz_cm']:.4f} cm, "
              f"worst |phi| {s['worst_phi_deg']:.4f} deg;"
              f" |p| cm min {s['err_cm_min']:.3f} median {s['err_cm_median']:.3f}"
              f" p90 {s['err_cm_p90']:.3f} max {s['err_cm_max']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
