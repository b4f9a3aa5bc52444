"""The online estimator (firmware_py.core.estimator): baseline stage on tensor estimates, the
switch to resection, what it hands the controller, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.angles import wrap
from firmware_py.core.estimator import OnlineEstimator, start_parallax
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


def test_keyframes_refine_the_initial_view_geometry():
    """phi1 and the direction of C1 fixed on the short baseline are refined on keyframes
    spread along the path (the estimated path's distortion shrinks)."""
    def run(keyframes):
        v = Views(seed=4, noise_deg=0.3)
        est = OnlineEstimator(EstimationConfig(keyframes=keyframes), np.random.default_rng(4))
        path = along(C1, np.arange(0.0, 0.25, 0.01))
        x, z, phi = path[-1]
        path += [(x * (1 - a), z * (1 - a), phi * (1 - a)) for a in np.linspace(0.05, 1.0, 20)]
        latched = None
        for pose in path:
            est(*v.at(pose))
            if latched is None and est.stage == "resection":
                latched = est.pose1
        def err(p):
            return (math.degrees(abs(wrap(p[2] - C1[2]))),
                    math.degrees(abs(wrap(math.atan2(p[1], p[0]) - math.atan2(C1[1], C1[0])))))
        return err(latched), err(est.pose1), est.refinements
    before, after, n = run(6)
    assert n >= 3
    assert after[0] < 0.6 * before[0] and after[1] < before[1], (before, after)
    _, same, n0 = run(0)
    assert n0 == 0 and same == before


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
