"""tensor_pose: closed-form geometry (phi1, target bearing, sign) from a 1D trifocal tensor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core import tensor_pose as tp
from firmware_py.core.tensor import (
    TensorError,
    TensorEstimate,
    bearings_of_points,
    estimate_tensor,
    metric_tensor,
    target_in_camera,
)


def wrap(a):
    return math.pi - (math.pi - a) % (2.0 * math.pi)


def random_pose(rng, lo=3.0, hi=25.0):
    d, a = rng.uniform(lo, hi), rng.uniform(-math.pi, math.pi)
    return (d * math.sin(a), d * math.cos(a), rng.uniform(-math.pi, math.pi))


def with_bearings(T, c1, c2, pts, sign_known=False, noise=0.0, rng=None):
    th = [bearings_of_points(c, pts) for c in (c1, c2, (0.0, 0.0, 0.0))]
    if noise:
        th = [a + noise * rng.standard_normal(a.size) for a in th]
    n = len(pts)
    return TensorEstimate(tensor=T / np.linalg.norm(T), inliers=np.ones(n, bool),
                          residuals_rad=np.zeros(n), trustworthy=True, degeneracy=0.0,
                          theta1=th[0], theta2=th[1], theta3=th[2], sign_known=sign_known)


def test_complex_parts_match_the_closed_form():
    rng = np.random.default_rng(0)
    for _ in range(50):
        c1, c2 = random_pose(rng), random_pose(rng, 0.1, 25.0)
        mu, p, q = tp.complex_parts(metric_tensor(c1, c2))
        tx1, tz1 = target_in_camera(c1)
        tx2, tz2 = target_in_camera(c2)
        assert abs(mu - np.exp(-1j * c1[2]) * complex(tz2, tx2)) < 1e-12
        z = np.exp(2j * c1[2]) * mu
        assert abs((p + z) / 2 - tz1 * np.exp(1j * c2[2])) < 1e-12
        assert abs((q - 1j * z) / 2 - tx1 * np.exp(1j * c2[2])) < 1e-12
        assert tp.target_bearing(metric_tensor(c1, c2), c1[2]) == pytest.approx(
            math.atan2(tx2, tz2), abs=1e-12)


def test_sign_facts_of_the_tensor():
    """-T(C1, C2) = T(C1, C2 rotated by pi) = T with all positions negated... (docstring)."""
    rng = np.random.default_rng(1)
    c1, c2 = random_pose(rng), random_pose(rng)
    T = metric_tensor(c1, c2)
    np.testing.assert_allclose(-T, metric_tensor(c1, (c2[0], c2[1], c2[2] + math.pi)),
                               atol=1e-12)
    # both views turned around in place: same tensor (phi1 ambiguous by pi without bearings)
    np.testing.assert_allclose(T, metric_tensor((c1[0], c1[1], c1[2] + math.pi),
                                                (c2[0], c2[1], c2[2] + math.pi)), atol=1e-12)


def test_decompose_contains_the_truth_with_zero_residual():
    rng = np.random.default_rng(2)
    for _ in range(100):
        c1, c2 = random_pose(rng), random_pose(rng, 0.5, 25.0)
        cands = tp.decompose(metric_tensor(c1, c2), signs=(1,))
        d1 = math.hypot(c1[0], c1[1])
        best = min(cands, key=lambda c: abs(wrap(c.phi1 - c1[2])) + abs(wrap(c.phi2 - c2[2])))
        assert abs(wrap(best.phi1 - c1[2])) < 1e-8 and abs(wrap(best.phi2 - c2[2])) < 1e-8
        assert best.residual < 1e-9
        np.testing.assert_allclose(np.array(best.t1) / np.hypot(*best.t1),
                                   np.array(target_in_camera(c1)) / d1, atol=1e-8)
        assert len(cands) in (4, 8)


def test_recover_geometry_noise_free_sign_and_phi1():
    """100 random configurations 3..25 m, any headings, sign unknown: the sign is always
    right and phi1 exact except in near-double-root cases (both roots pass cheirality)."""
    rng = np.random.default_rng(5)
    errs, sign_ok = [], 0
    for _ in range(100):
        c1, c2 = random_pose(rng), random_pose(rng)
        pts = rng.uniform(-30, 30, (100, 2))
        s = rng.choice([-1.0, 1.0])
        est = with_bearings(s * metric_tensor(c1, c2), c1, c2, pts)
        g = tp.recover_geometry(est)
        errs.append(abs(wrap(g.phi1 - c1[2])))
        sign_ok += g.sign == s
        assert g.score == 1.0
        oriented = tp.orient(est)
        assert np.vdot(oriented, metric_tensor(c1, c2)) > 0
    errs = np.degrees(errs)
    assert sign_ok == 100
    assert np.count_nonzero(errs < 1e-6) >= 97 and errs.max() < 2.0


def test_recover_geometry_with_noisy_estimates():
    """estimate_tensor from 100 bearings with 0.2 deg noise: phi1 accuracy (docs/control.md)."""
    rng = np.random.default_rng(6)
    errs, sign_ok = [], 0
    for _ in range(60):
        c1, c2 = random_pose(rng), random_pose(rng)
        pts = rng.uniform(-30, 30, (100, 2))
        th = [bearings_of_points(c, pts) + math.radians(0.2) * rng.standard_normal(100)
              for c in (c1, c2, (0.0, 0.0, 0.0))]
        est = estimate_tensor(*th, rng=rng)
        g = tp.recover_geometry(est)
        errs.append(abs(wrap(g.phi1 - c1[2])))
        sign_ok += np.vdot(g.sign * est.tensor, metric_tensor(c1, c2)) > 0
        assert abs(wrap(g.target_bearing - math.atan2(*target_in_camera(c2)))) < math.radians(3)
    errs = np.degrees(errs)
    assert sign_ok == 60
    # the tail (1.4-2.7 deg) is cameras 20-30 m apart inside the +-30 m cloud: points close
    # to one camera carry little of phi1 there
    assert np.median(errs) < 0.15 and np.percentile(errs, 90) < 0.5 and errs.max() < 3.0


def test_known_phi1_leaves_only_the_branch_and_the_prior_picks_it_at_the_start():
    rng = np.random.default_rng(7)
    for _ in range(20):
        c1 = random_pose(rng)
        c2 = (c1[0] + 0.2, c1[1] - 0.1, c1[2] + 0.05)    # just after a bootstrap
        est = TensorEstimate.from_metric(metric_tensor(c1, c2))
        g = tp.recover_geometry(est, phi1=c1[2])
        assert g.n_candidates == 2 and math.isnan(g.score)
        assert abs(wrap(g.phi2 - c2[2])) < 1e-9
        d1 = math.hypot(c1[0], c1[1])
        np.testing.assert_allclose(g.t1, np.array(target_in_camera(c1)) / d1, atol=1e-9)


def test_conditioning_vanishes_at_the_start_and_grows_with_the_baseline():
    c1 = (-8.0, -12.0, math.radians(-33.69))
    assert tp.conditioning(metric_tensor(c1, c1)) < 1e-12
    conds = [tp.conditioning(metric_tensor(c1, (c1[0] + b, c1[1] + b, c1[2] + b / 10)))
             for b in (0.1, 0.5, 2.0)]
    assert 0 < conds[0] < conds[1] < conds[2]


@pytest.mark.parametrize("bad", [np.full(8, np.nan), np.zeros(8), np.ones(7),
                                 np.array([1, 2, np.inf, 0, 0, 0, 0, 0.0])])
def test_bad_tensors_raise_tensor_error(bad):
    with pytest.raises(TensorError):
        tp.decompose(bad)
    with pytest.raises(TensorError):
        tp.complex_parts(bad)


def test_cheirality_score_handles_missing_or_mismatched_bearings():
    c1, c2 = (-8.0, -12.0, -0.5), (-3.0, -6.0, 0.2)
    cand = tp.decompose(metric_tensor(c1, c2), phi1=c1[2], signs=(1,))[0]
    assert math.isnan(tp.cheirality_score(cand, [], [], []))
    assert math.isnan(tp.cheirality_score(cand, [0.1, 0.2], [0.1], [0.3, 0.4]))
