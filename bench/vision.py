"""Bench of the vision front end: per-frame time of feature extraction, matching and
triplet formation on rendered omnidirectional images, and the triplets produced.

    python bench/vision.py [--frames 40] [--json]

Rows: ORB at 640x480 and 1280x960 (full detection every frame), and ORB 640x480 with
Lucas-Kanade tracking (full detection every 10th frame). Each frame: `Frontend.process`
(extract = detection + description, match = target + initial matching, triplets =
sub-pixel refine + bearing frame) followed by `views.form_triplets`. Single OpenCV
thread (cv2.setNumThreads(1)) for stable numbers. Rendering is not timed.
Goal (issue 7): 640x480 in <= 15 ms p50.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2
import numpy as np

from firmware_py.core.views import form_triplets
from firmware_py.vision.camera_model import CameraConfig, CameraModel
from firmware_py.vision.config import FrontendConfig
from firmware_py.vision.frontend import Frontend
from hil_sim.config import RenderConfig, SceneConfig
from hil_sim.render import Renderer


def _pct(values, q) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if values else math.nan


def bench_case(name: str, width: int, height: int, frames: int, lk: bool = False) -> dict:
    scale = width / 640.0
    cam = CameraModel(CameraConfig(width=width, height=height, r_min=50.0 * scale))
    renderer = Renderer(SceneConfig(seed=1).build(resolution=120.0 * scale), cam,
                        RenderConfig())
    cfg = FrontendConfig(max_features=int(1000 * scale), lk=lk)
    front = Frontend(cam, None, cfg)
    rng = np.random.default_rng(0)
    front.set_target(front.teach([renderer.render((0.0, 0.0, 0.0), rng).image
                                  for _ in range(3)]))
    # a path from 1.5 m away toward the target, turning
    poses = [(0.5 * (1 - s), -1.4 * (1 - s), 0.4 * (1 - s))
             for s in np.linspace(0.0, 0.8, frames)]
    images = [renderer.render(p, rng).image for p in poses]
    ext, mat, tri, total, ntri, tracked = [], [], [], [], [], 0
    target = front.target_frame
    for k, img in enumerate(images):
        t0 = time.perf_counter()
        res = front.process(img, stamp=0.05 * k, seq=k)
        n = len(form_triplets(front.initial_frame, res.frame, target)) if (
            res.ok and front.initial_frame is not None) else 0
        t1 = time.perf_counter()
        if k == 0:
            continue          # the initial view
        total.append((t1 - t0) * 1e3)
        ntri.append(n)
        if res.tracked:
            tracked += 1
            mat.append(0.0)
            ext.append(res.timings_ms.get("track", 0.0))
        else:
            ext.append(res.timings_ms.get("extract", math.nan))
            mat.append(res.timings_ms.get("match", math.nan))
        tri.append((t1 - t0) * 1e3 - ext[-1] - mat[-1])
    return {
        "case": name, "width": width, "height": height, "detector": cfg.detector,
        "max_features": cfg.max_features, "lk": lk, "frames": len(total), "tracked": tracked,
        "extract_ms_p50": _pct(ext, 50), "extract_ms_p99": _pct(ext, 99),
        "match_ms_p50": _pct(mat, 50), "match_ms_p99": _pct(mat, 99),
        "triplets_ms_p50": _pct(tri, 50), "triplets_ms_p99": _pct(tri, 99),
        "total_ms_p50": _pct(total, 50), "total_ms_p99": _pct(total, 99),
        "triplets_p50": _pct(ntri, 50), "triplets_min": int(min(ntri)) if ntri else 0,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=40, help="frames per case (40)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = p.parse_args(argv)
    if args.frames < 3:
        p.error("--frames must be >= 3")
    cv2.setNumThreads(1)
    rows = [bench_case("orb-640x480", 640, 480, args.frames),
            bench_case("orb-1280x960", 1280, 960, args.frames),
            bench_case("orb-640x480-lk", 640, 480, args.frames, lk=True)]
    goal = rows[0]["total_ms_p50"] <= 15.0
    if args.json:
        print(json.dumps({"rows": rows, "goal_640x480_p50_ms": 15.0, "goal_met": goal}))
        return 0
    cols = ["case", "frames", "tracked", "extract_ms_p50", "extract_ms_p99", "match_ms_p50",
            "match_ms_p99", "triplets_ms_p50", "triplets_ms_p99", "total_ms_p50",
            "total_ms_p99", "triplets_p50", "triplets_min"]
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(f"{r[c]:.2f}" if isinstance(r[c], float) else str(r[c]) for c in cols))
    print(f"goal 640x480 total p50 <= 15 ms: {'met' if goal else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
