"""The online estimator (firmware_py.core.estimator): baseline stage on tensor estimates, the
switch to resection, what it hands the controller, bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_py.core.angles import wrap
from firmware_py.core.estimator import OnlineEstimator, start_parallax
from firmware_py.core.resection import keyframe_errors
from firmware_py.core.tensor import (
    EstimationConfig,
    TensorError,
    bearings_of_points,
    estimate_tensor,
    metric_tensor,
    target_in_camera,
)

C1 = (-0.55, -1.35, math.radians(-35.0))
D1 = math.hypot(C1[0], C1[1])


def landmarks(rng, n=100):
    ang = rng.uniform(-math.pi, math.pi, n)
    rad = rng.uniform(1.5, 6.0, n)
    return np.stack([rad * np.sin(ang), rad * np.cos(ang)], axis=1)


class Views:
    def __init__(self, seed=0, noise_deg=0.2, outliers=0.2):
        self.rng = np.random.default_rng(seed)
        self.pts = landmarks(self.rng)
        self.s = math.radians(noise_deg)
        self.outliers = outliers
        self.th1 = self.measure(C1)
        self.th3 = self.measure((0.0, 0.0, 0.0))

    def measure(self, pose):
        th = bearings_of_points(pose, self.pts) + self.s * self.rng.standard_normal(len(self.pts))
        bad = self.rng.random(len(th)) < self.outliers
        return np.where(bad, self.rng.uniform(-math.pi, math.pi, len(th)), th)

    def at(self, pose):
        return self.th1, self.measure(pose), self.th3


def along(c1, heading_dist):
    """Poses driven straight ahead from c1 (m)."""
    x, z, phi = c1
    return [(x - d * math.sin(phi), z + d * math.cos(phi), phi) for d in heading_dist]


def test_start_parallax_falls_with_the_baseline():
    v = Views(noise_deg=0.2, outliers=0.0)
    ratios = []
    for pose in along(C1, [0.02, 0.05, 0.4]):
        est = estimate_tensor(*v.at(pose), rng=np.random.default_rng(0))
        ratios.append(start_parallax(est))
    assert ratios[0] > ratios[1] > ratios[2] and ratios[2] < 0.1, ratios
    exact = estimate_tensor(*Views(noise_deg=0.0, outliers=0.0).at(along(C1, [0.4])[0]),
                            rng=np.random.default_rng(0))
    assert start_parallax(exact) < 1e-9


def test_baseline_stage_holds_back_until_the_parallax_suffices_then_resects():
    v = Views()
    est = OnlineEstimator(EstimationConfig(), np.random.default_rng(1))
    stages, trusted = [], []
    for pose in along(C1, np.arange(0.0, 0.4, 0.005)):
        e = est(*v.at(pose))
        stages.append(e.method)
        trusted.append(e.trustworthy)
        if e.method == "resection":
            break
    first = stages.index("resection")
    assert not any(trusted[:first]) and trusted[first]
    driven = 0.005 * first
    assert 0.03 < driven < 0.3, driven          # a few cm of baseline at 1.45 m, not 1 cm
    assert est.stage == "resection"
    # the geometry of the initial view that the controller receives
    assert math.degrees(abs(wrap(e.phi1 - C1[2]))) < 3.0
    t1 = np.array(target_in_camera(C1)) / D1
    assert np.degrees(math.acos(min(1.0, float(np.dot(e.t1, t1))))) < 3.0
    est.reset()
    assert est.stage == "baseline"


def test_resection_estimates_near_the_target_stay_accurate():
    """Where the tensor degenerates (C2 -> C3) the resected pose stays at mm level."""
    v = Views(seed=3)
    est = OnlineEstimator(EstimationConfig(), np.random.default_rng(3))
    for pose in along(C1, np.arange(0.0, 0.3, 0.01)):
        est(*v.at(pose))
    assert est.stage == "resection"
    for c2 in [(0.01, -0.01, 0.02), (0.0, 0.0, 0.0), (0.002, 0.001, -0.01)]:
        e = est(*v.at(c2))
        x, z, phi = e.info["pose2"]
        assert math.hypot(x * D1 - c2[0], z * D1 - c2[1]) < 0.005
        assert math.degrees(abs(wrap(phi - c2[2]))) < 0.1
        # the tensor handed on is eq. (3) of the two poses, unit norm, right sign
        T = metric_tensor(e.info["pose1"], e.info["pose2"])
        assert np.allclose(e.tensor, T / np.linalg.norm(T)) and e.sign_known
        # and the raw estimate there is reported as near the end degeneracy
    raw = estimate_tensor(*v.at((0.002, 0.001, -0.01)), rng=np.random.default_rng(0))
    assert raw.end_degeneracy > 0.5


def test_resection_can_be_switched_off():
    v = Views()
    est = OnlineEstimator(EstimationConfig(resection=False), np.random.default_rng(1))
    for pose in along(C1, np.arange(0.0, 0.3, 0.01)):
        e = est(*v.at(pose))
        assert e.method == "calibrated"
    assert e.trustworthy and est.stage == "baseline"


def test_bad_input_raises_tensor_error_in_both_stages():
    v = Views()
    est = OnlineEstimator(EstimationConfig(), np.random.default_rng(1))
    th1, th2, th3 = v.at(C1)
    for bad in [(th1, th2[:-1], th3), (th1, np.full_like(th2, np.nan), th3),
                (th1[:3], th2[:3], th3[:3])]:
        with pytest.raises(TensorError):
            est(*bad)
    for pose in along(C1, np.arange(0.0, 0.3, 0.01)):
        est(*v.at(pose))
    assert est.stage == "resection"
    th1, th2, th3 = v.at((0.1, -0.2, 0.0))
    for bad in [(th1, th2[:-1], th3), (th1, np.where(np.arange(th2.size) == 2, np.inf, th2), th3),
                (th1[:4], th2[:4], th3[:4])]:
        with pytest.raises(TensorError):
            est(*bad)
    assert est.stage == "resection"             # bad frames do not reset the geometry


def keyframe_run(keyframes, seed=4):
    v = Views(seed=seed, noise_deg=0.3)
    est = OnlineEstimator(EstimationConfig(keyframes=keyframes), np.random.default_rng(seed))
    path = along(C1, np.arange(0.0, 0.25, 0.01))
    x, z, phi = path[-1]
    path += [(x * (1 - a), z * (1 - a), phi * (1 - a)) for a in np.linspace(0.05, 1.0, 20)]
    latched = None
    for pose in path:
        est(*v.at(pose))
        if latched is None and est.stage == "resection":
            latched = est.pose1
    return est, latched


def test_keyframes_refine_the_initial_view_geometry():
    """phi1 and the direction of C1 fixed on the short baseline are refined on keyframes
    spread along the path: refinements happen, move the geometry, and never leave it
    explaining the kept keyframes worse than the one fixed at the end of the baseline
    stage; without keyframes nothing moves. (The refinement itself, against its
    reference and on perturbed geometries: tests/test_resection_kernels.py.)"""
    for seed in range(6):
        est, latched = keyframe_run(6, seed)
        assert est.refinements >= 3 and len(est.keyframes) >= 3
        assert est.pose1 != latched
        frames = [k[1] for k in est.keyframes]

        def rms(pose1, frames=frames):
            return math.sqrt(float(np.mean(keyframe_errors(pose1, frames) ** 2)))

        assert rms(est.pose1) <= 1.01 * rms(latched), seed
    same, latched0 = keyframe_run(0, 4)
    assert same.refinements == 0 and same.pose1 == latched0 and not same.keyframes


WARM_RUN = """
import json, math
import numpy as np
from firmware_py.core import (cheirality_kernels, resection_kernels, tensor_kernels,
                              triplet_kernels)
from firmware_py.core.estimator import OnlineEstimator
from firmware_py.core.frames import BearingFrame
from firmware_py.core.tensor import EstimationConfig
from firmware_py.core.tensor_pose import recover_geometry
from firmware_py.core.views import form_triplets
from test_estimator import C1, Views, along

est = OnlineEstimator(EstimationConfig(), np.random.default_rng(7))
kernels = [tensor_kernels.estimate, tensor_kernels.bearing_spread,
           resection_kernels.resect_frame, resection_kernels.refine_initial_view,
           triplet_kernels.join, cheirality_kernels.front_fractions]
before = [len(k.signatures) for k in kernels]
v = Views(seed=7)
ids = np.arange(len(v.pts))
target = BearingFrame.create(ids, v.th3, 0.0)
initial = BearingFrame.create(ids, v.th1, 0.0)
path = along(C1, np.arange(0.0, 0.3, 0.01))
path += [(p[0] * 0.5, p[1] * 0.5, p[2] * 0.5) for p in path]
for t, pose in enumerate(path):
    frame = BearingFrame.create(ids[::-1], v.measure(pose)[::-1], float(t))
    tri = form_triplets(initial, frame, target)
    e = est(tri.theta1, tri.theta2, tri.theta3)
    if e.method != "resection":
        recover_geometry(e)
print(json.dumps({"before": before, "after": [len(k.signatures) for k in kernels],
                  "stage": est.stage, "refinements": est.refinements}))
"""


def test_no_kernel_compiles_after_the_warm_up():
    """Constructing the estimator compiles (or loads) every kernel of the per-cycle path
    for the argument types the loop passes: in a fresh process, a run through the
    baseline stage, the resection stage and keyframe refinements on frames as
    `BearingFrame.create` makes them adds no compiled signature (a compile inside a
    cycle would cost seconds)."""
    out = subprocess.run([sys.executable, "-c", WARM_RUN], capture_output=True, text=True,
                         timeout=600, cwd=Path(__file__).parent, check=True)
    r = json.loads(out.stdout.splitlines()[-1])
    assert r["stage"] == "resection" and r["refinements"] >= 1
    assert all(b == 1 for b in r["before"]), r
    assert r["after"] == r["before"]


def test_two_dimensional_bearings_are_rejected_in_the_resection_stage_too():
    v = Views()
    est = OnlineEstimator(EstimationConfig(), np.random.default_rng(1))
    for pose in along(C1, np.arange(0.0, 0.3, 0.01)):
        est(*v.at(pose))
    assert est.stage == "resection"
    th1, th2, th3 = v.at((0.1, -0.2, 0.0))
    with pytest.raises(TensorError, match="1-D"):
        est(th1.reshape(10, 10), th2.reshape(10, 10), th3.reshape(10, 10))
    with pytest.raises(TensorError):
        est(th1, ["a"] * th2.size, th3)


def test_a_latch_that_no_frame_resects_is_dropped_after_rebaseline_after_failures():
    """Resections that keep failing (too few inliers: here frames of random bearings, as a
    wrong latch gives) drop the initial view's geometry after `rebaseline_after`
    consecutive failures: the baseline stage starts again. A frame that resects in
    between restarts the count; bad input is not a failed resection."""
    v = Views()
    est = OnlineEstimator(EstimationConfig(rebaseline_after=5), np.random.default_rng(1))
    for pose in along(C1, np.arange(0.0, 0.3, 0.01)):
        est(*v.at(pose))
    assert est.stage == "resection"
    good = v.at(along(C1, [0.3])[0])
    rng = np.random.default_rng(9)

    def garbage():
        return good[0], rng.uniform(-math.pi, math.pi, good[1].size), good[2]

    for _ in range(4):
        with pytest.raises(TensorError, match="inliers"):
            est(*garbage())
    assert est(*good).method == "resection"            # resects: the count restarts
    for _ in range(4):
        with pytest.raises(TensorError):
            est(*garbage())
        with pytest.raises(TensorError):
            est(good[0], good[1][:-1], good[2])          # bad input: not counted
    assert est.stage == "resection" and est.rebaselines == 0
    with pytest.raises(TensorError):
        est(*garbage())
    assert est.stage == "baseline" and est.rebaselines == 1 and est.pose1 is None
    assert not est(*good).trustworthy                   # a new baseline window from here
    never = OnlineEstimator(EstimationConfig(rebaseline_after=None), np.random.default_rng(1))
    for pose in along(C1, np.arange(0.0, 0.3, 0.01)):
        never(*v.at(pose))
    for _ in range(40):
        with pytest.raises(TensorError):
            never(*garbage())
    assert never.stage == "resection"
