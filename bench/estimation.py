"""Benchmark of `firmware_py.core.tensor.estimate_tensor`: time, success and accuracy.

For n triplets x outlier ratio x bearing noise it prints the median and p99 wall time of
one estimate, the success rate and the median angle between estimated and true tensor.
Success (issue 2): angle <= max(0.75 deg, 2 x the angle of a least-squares fit on the
true inliers alone), returned inliers >= 90 % true inliers and >= 80 % of them returned.
It also times a straightforward per-hypothesis Python-loop RANSAC (the baseline) on the
same trials and prints the speed ratio. One core: BLAS threads are pinned to 1.

    python bench/estimation.py [--trials 200] [--goal-trials 1000] [--json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import contextlib
import json
import math
import sys
import time

import numpy as np

from firmware_py.core.tensor import (
    CALIBRATED_CONSTRAINTS,
    EstimationConfig,
    bearing_vectors,
    bearings_of_points,
    estimate_tensor,
    metric_tensor,
    transfer_residuals,
)
from hil_sim.config import WorldConfig
from hil_sim.world import LandmarkWorld

GRID_N = (20, 50, 100, 300)
GRID_OUT = (0.0, 0.3, 0.5)
GRID_NOISE = (0.1, 0.2, 0.5)
GOALS = [  # (n, outliers, noise, median ms, p99 ms, success)
    (100, 0.3, 0.2, 1.0, 3.0, 0.99),
    (300, 0.5, 0.2, 5.0, None, None),
]
ORACLE = EstimationConfig(ransac=False, refine_iterations=0)


def make_trial(rng, n, outlier_ratio, noise_deg):
    """A random homing geometry: initial pose 5-20 m from the target, current pose part of
    the way home, n landmarks 10-30 m around the target; a fraction of the current-view
    bearings replaced by random ones (wrong matches). Returns (thetas, true mask, T)."""
    d = rng.uniform(5.0, 20.0)
    a = rng.uniform(-math.pi, math.pi)
    c1 = (d * math.sin(a), d * math.cos(a), rng.uniform(-math.pi, math.pi))
    f = rng.uniform(0.2, 0.8)
    c2 = (c1[0] * f + rng.normal(0, 1), c1[1] * f + rng.normal(0, 1),
          rng.uniform(-math.pi, math.pi))
    world = LandmarkWorld.random(rng, WorldConfig(landmarks=n, min_radius=10.0, max_radius=30.0,
                                                  clearance=1.0),
                                 path=np.array([c1[:2], c2[:2], (0.0, 0.0)]))
    sigma = math.radians(noise_deg)
    thetas = [bearings_of_points(c, world.points) + sigma * rng.standard_normal(n)
              for c in (c1, c2, (0.0, 0.0, 0.0))]
    k = int(round(outlier_ratio * n))
    bad = rng.choice(n, k, replace=False)
    thetas[1][bad] = rng.uniform(-math.pi, math.pi, k)
    mask = np.ones(n, bool)
    mask[bad] = False
    T = metric_tensor(c1, c2)
    return thetas, mask, T / np.linalg.norm(T)


def angle_deg(a, b) -> float:
    c = abs(float(np.dot(np.ravel(a), np.ravel(b))))
    return math.degrees(math.acos(min(1.0, c)))


THRESHOLD_RAD = math.radians(2.0)


def loop_ransac(theta1, theta2, theta3, rng, thr=THRESHOLD_RAD, confidence=0.999,
                max_iterations=2000):
    """The baseline: one hypothesis at a time in a Python loop (5-triplet samples in the
    calibrated subspace, transfer-error inliers), then a least-squares refit."""
    _, _, vt = np.linalg.svd(CALIBRATED_CONSTRAINTS)
    B = vt[2:].T
    u, v, w = (bearing_vectors(t) for t in (theta1, theta2, theta3))
    A = (u[:, :, None, None] * v[:, None, :, None] * w[:, None, None, :]).reshape(-1, 8) @ B
    n = A.shape[0]
    best, best_count, needed, i = None, -1, max_iterations, 0
    while i < min(needed, max_iterations):
        i += 1
        sample = rng.choice(n, 5, replace=False)
        x = np.linalg.svd(A[sample])[2][-1]
        r = transfer_residuals(B @ x, theta1, theta2, theta3)
        inl = np.abs(r) < thr
        count = int(inl.sum())
        if count > best_count:
            best, best_count = inl, count
            p = (count / n) ** 5
            needed = 0 if p >= 1 else (math.ceil(math.log(1 - confidence) / math.log1p(-p))
                                       if p > 0 else max_iterations)
    x = np.linalg.svd(A[best], full_matrices=False)[2][-1]
    return B @ x, best


def run_cell(n, out, noise, trials, seed, baseline=False):
    rng = np.random.default_rng(seed)
    times, base_times, angles, ok = [], [], [], 0
    for _ in range(trials):
        thetas, mask, T = make_trial(rng, n, out, noise)
        t0 = time.perf_counter()
        est = estimate_tensor(*thetas, rng=rng)
        times.append(time.perf_counter() - t0)
        oracle = estimate_tensor(*(t[mask] for t in thetas), config=ORACLE)
        a, ao = angle_deg(est.tensor, T), angle_deg(oracle.tensor, T)
        angles.append(a)
        inl = est.inliers
        precision = (inl & mask).sum() / max(1, inl.sum())
        recall = (inl & mask).sum() / mask.sum()
        ok += a <= max(0.75, 2.0 * ao) and precision >= 0.9 and recall >= 0.8
        if baseline:
            t0 = time.perf_counter()
            loop_ransac(*thetas, rng)
            base_times.append(time.perf_counter() - t0)
    row = {
        "n": n, "outliers": out, "noise_deg": noise, "trials": trials,
        "median_ms": 1e3 * float(np.median(times)),
        "p99_ms": 1e3 * float(np.percentile(times, 99)),
        "success": ok / trials,
        "median_angle_deg": float(np.median(angles)),
        "p99_angle_deg": float(np.percentile(angles, 99)),
    }
    if baseline:
        row["baseline_median_ms"] = 1e3 * float(np.median(base_times))
        row["speedup"] = row["baseline_median_ms"] / row["median_ms"]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200, help="trials per grid cell")
    ap.add_argument("--goal-trials", type=int, default=1000, help="trials for the goal cells")
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.goal_trials < 1:
        ap.error("trials must be >= 1")
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    goal_cells = {(g[0], g[1], g[2]) for g in GOALS}
    rows = []
    for n in GRID_N:
        for out in GRID_OUT:
            for noise in GRID_NOISE:
                key = (n, out, noise)
                trials = args.goal_trials if key in goal_cells else args.trials
                rows.append(run_cell(n, out, noise, trials, args.seed + len(rows),
                                     baseline=key == (100, 0.3, 0.2)))
    goals = []
    for n, out, noise, med, p99, succ in GOALS:
        r = next(r for r in rows if (r["n"], r["outliers"], r["noise_deg"]) == (n, out, noise))
        met = r["median_ms"] <= med and (p99 is None or r["p99_ms"] <= p99) and (
            succ is None or r["success"] >= succ)
        goals.append({"cell": [n, out, noise], "median_ms_goal": med, "p99_ms_goal": p99,
                      "success_goal": succ, "met": bool(met)})
    if args.json:
        json.dump({"rows": rows, "goals": goals}, sys.stdout, indent=1)
        print()
        return 0
    print(f"{'n':>4} {'out':>4} {'noise':>5} {'trials':>6} {'med ms':>7} {'p99 ms':>7} "
          f"{'success':>8} {'med ang':>8} {'p99 ang':>8}")
    for r in rows:
        print(f"{r['n']:>4} {r['outliers']:>4.1f} {r['noise_deg']:>5.1f} {r['trials']:>6} "
              f"{r['median_ms']:>7.3f} {r['p99_ms']:>7.3f} {100 * r['success']:>7.1f}% "
              f"{r['median_angle_deg']:>8.3f} {r['p99_angle_deg']:>8.3f}")
        if "speedup" in r:
            print("      baseline per-hypothesis loop RANSAC: "
                  f"median {r['baseline_median_ms']:.3f} ms"
                  f" -> vectorised is {r['speedup']:.1f}x faster")
    for g in goals:
        print(f"goal {g['cell']}: median <= {g['median_ms_goal']} ms, p99 <= {g['p99_ms_goal']} ms,"
              f" success >= {g['success_goal']}: {'met' if g['met'] else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
