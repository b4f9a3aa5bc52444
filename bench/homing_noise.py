"""Closed-loop homing on tensors ESTIMATED from noisy bearings, at the paper's and at room scale.

    python bench/homing_noise.py --scale paper [--noise 0.2 0.5] [--seeds 10] [--jobs 2] [--json]
    python bench/homing_noise.py --scale room  [--noise 0.2] [--seeds 10] [--json]

paper: the issue-3 acceptance: aligned strategy, phi1 estimated, 100 landmarks 10-30 m,
20 % wrong matches, 20 Hz, the paper's 4 poses x N seeds (goal: every run within 10 cm and
1 deg, median <= 5 cm).
room: the embedded default's scene (config/default.yaml: tau 12 s, metric_normaliser 1.5 m,
bootstrap 0.05 m/s, landmarks 1.5-6 m), 60 landmarks, 20 % wrong matches, 10 Hz, 4 room
poses 1.3-2.2 m from the target x N seeds (issue 5 needs 3 cm and 1 deg).
Prints a table of the final position / heading error distribution (minutes of CPU).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np

from firmware_py.core.control import ControllerConfig
from hil_sim.config import PAPER_SCENE, ROOM_SCENE, SensorConfig
from hil_sim.offline import PAPER_POSES, SimulationConfig, run

#: Room-scale initial poses (x m, z m, phi deg): the embedded default's and three others.
ROOM_POSES = ((-0.55, -1.35, -35.0), (0.8, -1.1, 25.0), (-1.2, -0.6, 80.0), (0.4, -2.1, -15.0))

#: The controller settings the room-scale scene needs (config/default.yaml `controller`).
ROOM_CONTROLLER = {"tau": 12.0, "metric_normaliser": 1.5, "bootstrap_speed": 0.05,
                   "bootstrap_max_duration": 25.0, "k_w": 1.0}


def scene(scale: str, noise: float, outliers: float, landmarks: int | None, rate: float | None):
    if scale == "paper":
        ctl = ControllerConfig()
        world = PAPER_SCENE.model_copy(update={"landmarks": landmarks or 100})
        sim = SimulationConfig(tensor="bearings", rate_hz=rate or 20.0, duration_s=250.0,
                               world=world, sensor=SensorConfig(noise_deg=noise,
                                                                outlier_ratio=outliers))
        return ctl, sim, PAPER_POSES
    ctl = ControllerConfig(**ROOM_CONTROLLER)
    world = ROOM_SCENE.model_copy(update={"landmarks": landmarks or 60})
    sim = SimulationConfig(tensor="bearings", rate_hz=rate or 10.0, duration_s=80.0,
                           world=world, sensor=SensorConfig(noise_deg=noise,
                                                            outlier_ratio=outliers))
    return ctl, sim, ROOM_POSES


def one(job):
    scale, noise, outliers, landmarks, rate, pose, seed = job
    ctl, sim, _ = scene(scale, noise, outliers, landmarks, rate)
    t0 = time.perf_counter()
    r = run((pose[0], pose[1], math.radians(pose[2])), ctl, sim, seed=seed, record=False)
    return {"pose": list(pose), "seed": seed, "noise_deg": noise, "done": r.done,
            "position_cm": 100.0 * r.position_error_m, "heading_deg": r.heading_error_deg,
            "duration_s": r.duration_s, "invalid_cycles": r.invalid_cycles,
            "wall_s": time.perf_counter() - t0}


def summarise(rows: list[dict], pos_goal_cm: float, med_goal_cm: float, head_goal: float) -> dict:
    p = np.array([r["position_cm"] for r in rows])
    h = np.array([r["heading_deg"] for r in rows])
    ok = [r["done"] and r["position_cm"] <= pos_goal_cm and r["heading_deg"] <= head_goal
          for r in rows]
    return {"runs": len(rows), "within": int(sum(ok)),
            "position_cm": {"median": float(np.median(p)), "p90": float(np.percentile(p, 90)),
                            "max": float(p.max())},
            "heading_deg": {"median": float(np.median(h)), "p90": float(np.percentile(h, 90)),
                            "max": float(h.max())},
            "pass": bool(all(ok) and np.median(p) <= med_goal_cm),
            "mean_duration_s": float(np.mean([r["duration_s"] for r in rows]))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", choices=("paper", "room"), default="paper")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.2])
    ap.add_argument("--outliers", type=float, default=0.2)
    ap.add_argument("--landmarks", type=int, default=None)
    ap.add_argument("--rate", type=float, default=None)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    _, _, poses = scene(a.scale, 0.2, a.outliers, a.landmarks, a.rate)
    goals = (10.0, 5.0, 1.0) if a.scale == "paper" else (3.0, 3.0, 1.0)
    out = {"scale": a.scale, "outliers": a.outliers, "goals_cm_cm_deg": goals, "levels": {}}
    for noise in a.noise:
        jobs = [(a.scale, noise, a.outliers, a.landmarks, a.rate, p, s)
                for p in poses for s in range(a.seeds)]
        if a.jobs > 1:
            with ProcessPoolExecutor(a.jobs) as ex:
                rows = list(ex.map(one, jobs))
        else:
            rows = [one(j) for j in jobs]
        out["levels"][str(noise)] = {"summary": summarise(rows, *goals), "runs": rows}
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"scale {a.scale}, outliers {a.outliers:.0%}, goal: every run <= {goals[0]:g} cm "
          f"and {goals[2]:g} deg, median <= {goals[1]:g} cm")
    print("| noise deg | runs | within | pos median cm | p90 | max | head median deg | p90 | "
          "max | pass |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for noise, lv in out["levels"].items():
        s = lv["summary"]
        print(f"| {noise} | {s['runs']} | {s['within']} | {s['position_cm']['median']:.2f} | "
              f"{s['position_cm']['p90']:.2f} | {s['position_cm']['max']:.2f} | "
              f"{s['heading_deg']['median']:.3f} | {s['heading_deg']['p90']:.3f} | "
              f"{s['heading_deg']['max']:.3f} | {s['pass']} |")
        worst = sorted(lv["runs"], key=lambda r: -r["position_cm"])[:3]
        for r in worst:
            print(f"    worst: pose {r['pose']} seed {r['seed']}: {r['position_cm']:.2f} cm, "
                  f"{r['heading_deg']:.3f} deg, done={r['done']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
