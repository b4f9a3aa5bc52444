"""The Cramér-Rao bound of the final pose (`firmware_py.core.crb`): analytic Jacobians
against finite differences of the bearings, the O(N) marginal against the inverse of the
full Fisher information, and a case worked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.crb import (
    bearing_jacobians,
    fisher_information,
    floor_covariance,
    pose_covariance,
    position_bound,
)
from firmware_py.core.tensor import bearings_of_points

C1 = (3.0, -9.0, 0.4)


def _points(rng, n=12):
    a = rng.uniform(-math.pi, math.pi, n)
    r = rng.uniform(6.0, 20.0, n)
    return np.stack([r * np.sin(a), r * np.cos(a)], axis=1)


def _all_bearings(params, c1):
    """Every bearing of the model as a function of (x2, z2, phi2, X1, Z1, ...)."""
    pose2, pts = params[:3], params[3:].reshape(-1, 2)
    return np.concatenate([bearings_of_points(c, pts) for c in (c1, pose2, (0.0, 0.0, 0.0))])


def test_jacobians_match_finite_differences_of_the_bearings():
    rng = np.random.default_rng(1)
    pts, pose = _points(rng), (0.7, -1.3, -2.5)
    d_pose, d_point = bearing_jacobians(pose, pts)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        num = (bearings_of_points(np.add(pose, e), pts)
               - bearings_of_points(np.subtract(pose, e), pts)) / (2 * h)
        np.testing.assert_allclose(d_pose[:, k], num, atol=1e-8)
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        num = (bearings_of_points(pose, pts + e) - bearings_of_points(pose, pts - e)) / (2 * h)
        np.testing.assert_allclose(d_point[:, k], num, atol=1e-8)


def test_fisher_information_is_the_numerical_one_and_the_marginal_its_inverse():
    rng = np.random.default_rng(2)
    pts, pose2, sigma = _points(rng, 8), (0.05, -0.1, 0.02), math.radians(0.2)
    params = np.concatenate([pose2, pts.reshape(-1)])
    h = 1e-6
    jac = np.stack([(_all_bearings(params + h * e, C1) - _all_bearings(params - h * e, C1))
                    / (2 * h) for e in np.eye(params.size)], axis=1)
    numerical = jac.T @ jac / sigma ** 2
    analytic = fisher_information(C1, pose2, pts, sigma)
    np.testing.assert_allclose(analytic, numerical, rtol=1e-5, atol=1e-3)
    full = np.linalg.inv(analytic)[:3, :3]
    np.testing.assert_allclose(pose_covariance(C1, pose2, pts, sigma), full, rtol=1e-8)
    weights = (1.0, 0.8, 1.0)
    np.testing.assert_allclose(pose_covariance(C1, pose2, pts, sigma, weights),
                               np.linalg.inv(fisher_information(C1, pose2, pts, sigma,
                                                                weights))[:3, :3], rtol=1e-8)


def test_known_landmarks_on_a_circle_give_the_bound_by_hand():
    """N landmarks known exactly (views 1 and 3 with enormous weight) equally spaced on a
    circle of radius r around the camera: the pose information is diag(N / 2r^2,
    N / 2r^2, N) / sigma^2, so the position bound is sqrt(2 x 2 r^2 sigma^2 / N)."""
    n, r, sigma = 12, 5.0, math.radians(0.2)
    a = 2 * math.pi * np.arange(n) / n + 0.1
    pts = np.stack([r * np.sin(a), r * np.cos(a)], axis=1)
    cov = pose_covariance(C1, (0.0, 0.0, 0.0), pts, sigma, weights=(1e12, 1.0, 1e12))
    np.testing.assert_allclose(np.diag(cov), [2 * r * r * sigma ** 2 / n] * 2
                               + [sigma ** 2 / n], rtol=1e-6)
    assert position_bound(C1, pts, sigma, weights=(1e12, 1.0, 1e12), frames=1) == pytest.approx(
        2 * r * sigma / math.sqrt(n), rel=1e-6)
    # landmarks only as well known as views 1 and 3 make them: a larger bound
    assert position_bound(C1, pts, sigma, frames=1) > 2 * r * sigma / math.sqrt(n)


def test_the_bound_scales_with_the_noise_and_refuses_bad_input():
    rng = np.random.default_rng(3)
    pts = _points(rng)
    b = position_bound(C1, pts, math.radians(0.2))
    assert position_bound(C1, pts, math.radians(0.5)) == pytest.approx(2.5 * b)
    with pytest.raises(ValueError):
        position_bound(C1, pts, 0.0)
    with pytest.raises(ValueError):
        position_bound(C1, np.array([[0.0, 0.0]]), 0.01)


def test_the_floor_is_the_limit_of_many_frames_of_the_current_view():
    """floor_covariance (current bearings exact) is the limit of pose_covariance as the
    current view's weight (frames averaged) grows; one frame is a larger bound."""
    rng = np.random.default_rng(4)
    pts, sigma = _points(rng, 40), math.radians(0.2)
    floor = floor_covariance(C1, (0.0, 0.0, 0.0), pts, sigma)
    np.testing.assert_allclose(pose_covariance(C1, (0.0, 0.0, 0.0), pts, sigma,
                                               (1.0, 1e4, 1.0)), floor, rtol=2e-3, atol=1e-12)
    one = position_bound(C1, pts, sigma, frames=1)
    many = position_bound(C1, pts, sigma)
    assert many == pytest.approx(math.sqrt(floor[0, 0] + floor[1, 1]))
    assert position_bound(C1, pts, sigma, frames=10) < one and many < one
