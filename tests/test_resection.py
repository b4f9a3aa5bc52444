"""Resection of the current view against the fixed initial and target views
(firmware_py.core.resection): triangulation, the linear solution, RANSAC, the fixed point at the
target, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.angles import wrap, wrap_array
from firmware_py.core.resection import camera_from_pose, resect, triangulate
from firmware_py.core.tensor import TensorError, bearings_of_points, target_in_camera

C1 = (-0.55, -1.35, math.radians(-35.0))
D1 = math.hypot(C1[0], C1[1])
C1N = (C1[0] / D1, C1[1] / D1, C1[2])          # |t1| = 1


def scene(rng, n=100, r=(1.5, 6.0)):
    ang = rng.uniform(-math.pi, math.pi, n)
    rad = rng.uniform(*r, n)
    return np.stack([rad * np.sin(ang), rad * np.cos(ang)], axis=1)


def views(rng, pts, c2, noise_deg=0.0, c1=C1):
    s = math.radians(noise_deg)
    return [bearings_of_points(c, pts) + s * rng.standard_normal(len(pts))
            for c in (c1, c2, (0.0, 0.0, 0.0))]


def test_camera_from_pose_matches_target_in_camera():
    for pose in [(1.0, -2.0, 0.3), (-3.0, 0.5, -2.9)]:
        s, c, tx, tz = camera_from_pose(pose)
        assert (s, c) == pytest.approx((math.sin(pose[2]), math.cos(pose[2])))
        assert (tx, tz) == pytest.approx(target_in_camera(pose))


def test_triangulation_is_exact_and_rejects_rays_without_parallax():
    rng = np.random.default_rng(0)
    pts = scene(rng)
    th1, _, th3 = views(rng, pts, C1)
    got, valid = triangulate(th1, th3, C1)
    assert valid.mean() > 0.8
    assert np.allclose(got[valid], pts[valid], atol=1e-9)
    # points on the baseline (collinear with both centres) have no parallax
    on_line = np.array([[C1[0] * 2.0, C1[1] * 2.0], [-C1[0], -C1[1]]])
    b1 = bearings_of_points(C1, on_line)
    b3 = bearings_of_points((0.0, 0.0, 0.0), on_line)
    _, v = triangulate(b1, b3, C1)
    assert not v.any()
    with pytest.raises(TensorError):
        triangulate(th1[:3], th3[:4], C1)


@pytest.mark.parametrize("c2", [(-0.3, -0.9, 0.3), (0.002, -0.001, 0.01), (0.0, 0.0, 0.0),
                                C1, (1.0, 0.5, 2.8)])
def test_noise_free_resection_is_exact_anywhere_on_the_path(c2):
    """Including at the target (C2 = C3) and at the start (C2 = C1), where the tensor
    itself is not determined by the bearings."""
    rng = np.random.default_rng(1)
    pts = scene(rng)
    th1, th2, th3 = views(rng, pts, c2)
    P, _ = triangulate(th1, th3, C1N)
    r = resect(th2, P, rng=rng)
    x, z, phi = r.pose
    assert (x * D1, z * D1) == pytest.approx(c2[:2], abs=1e-9)
    assert wrap(phi - c2[2]) == pytest.approx(0.0, abs=1e-9)
    assert r.t2 == pytest.approx(tuple(e / D1 for e in target_in_camera(c2)), abs=1e-9)


def test_outliers_are_rejected_and_the_noisy_pose_is_accurate():
    rng = np.random.default_rng(2)
    pts = scene(rng)
    c2 = (-0.2, -0.5, math.radians(10.0))
    errs = []
    for _ in range(20):
        th1, th2, th3 = views(rng, pts, c2, noise_deg=0.2)
        bad = rng.random(len(pts)) < 0.3
        th2 = np.where(bad, rng.uniform(-math.pi, math.pi, len(pts)), th2)
        P, _ = triangulate(th1, th3, C1N)
        r = resect(th2, P, rng=rng)
        errs.append(math.hypot(r.pose[0] * D1 - c2[0], r.pose[1] * D1 - c2[1]))
        assert np.count_nonzero(r.inliers & bad) <= 2          # the rare lucky wrong match
        assert np.count_nonzero(r.inliers & ~bad) >= 0.6 * np.count_nonzero(~bad)
        assert math.degrees(abs(wrap(r.pose[2] - c2[2]))) < 0.2
        assert math.degrees(r.sigma_rad) == pytest.approx(0.2 * math.sqrt(3), rel=0.6)
    assert np.median(errs) < 0.01 and max(errs) < 0.02          # m, from 1.45 m


def test_the_target_is_a_fixed_point_whatever_the_error_of_the_initial_view():
    """A wrong phi1 / direction of t1 distorts the estimated path but not its end."""
    rng = np.random.default_rng(3)
    pts = scene(rng)
    ang = math.atan2(C1N[1], C1N[0]) + math.radians(5.0)       # the centre turned about C3
    wrong = (math.cos(ang), math.sin(ang), C1[2] + math.radians(5.0))
    th1, th2, th3 = views(rng, pts, (0.0, 0.0, 0.0))
    P, _ = triangulate(th1, th3, wrong)
    r = resect(th2, P, rng=rng)
    assert r.pose == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    th1, th2, th3 = views(rng, pts, (0.3, -0.4, 0.2))
    P, _ = triangulate(th1, th3, wrong)
    r = resect(th2, P, rng=rng)
    assert math.hypot(r.pose[0] * D1 - 0.3, r.pose[1] * D1 + 0.4) > 0.005   # distorted


def test_deterministic_with_a_seeded_rng():
    rng = np.random.default_rng(4)
    pts = scene(rng)
    th1, th2, th3 = views(rng, pts, (0.1, -0.3, 0.1), noise_deg=0.2)
    P, _ = triangulate(th1, th3, C1N)
    a = resect(th2, P, rng=np.random.default_rng(9))
    b = resect(th2, P, rng=np.random.default_rng(9))
    assert a.pose == b.pose and np.array_equal(a.inliers, b.inliers)


def test_bad_input_raises_tensor_error():
    rng = np.random.default_rng(5)
    pts = scene(rng, n=20)
    th1, th2, th3 = views(rng, pts, (0.1, -0.3, 0.1))
    P, _ = triangulate(th1, th3, C1N)
    with pytest.raises(TensorError, match="bearings for"):
        resect(th2[:5], P)
    with pytest.raises(TensorError, match="usable points"):
        resect(th2[:4], P[:4])
    nan_pts = P.copy()
    nan_pts[3:] = np.nan
    with pytest.raises(TensorError, match="usable points"):
        resect(th2, nan_pts)
    with pytest.raises(TensorError, match="inliers"):        # bearings unrelated to the points
        resect(wrap_array(rng.uniform(-math.pi, math.pi, 20)), P, threshold_rad=1e-4)
    r = resect(np.where(np.arange(20) == 0, np.nan, th2), P)   # one NaN bearing: unused
    assert not r.inliers[0] and r.n_inliers >= 15
