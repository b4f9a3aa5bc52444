"""Unit tests of firmware_py.core.control: M from eq. (7), configuration, bad input, phases."""

from __future__ import annotations

import math

import numpy as np
import pydantic
import pytest

from firmware_py.core.control import ControllerConfig, HomingController, decoupling_matrix
from firmware_py.core.tensor import (
    TensorEstimate,
    bearings_of_points,
    estimate_tensor,
    metric_tensor,
)


def _fd_output_rates(c1, c2, v, w, h=1e-6):
    """Central finite differences of y = (T112 + T121, T212 + T221) of eq. (3) along the
    kinematics x' = -v sin phi, z' = v cos phi, phi' = w."""
    def y(t):
        p = (c2[0] - v * math.sin(c2[2]) * t, c2[1] + v * math.cos(c2[2]) * t, c2[2] + w * t)
        T = metric_tensor(c1, p).ravel()
        return np.array([T[1] + T[2], T[5] + T[6]])
    return (y(h) - y(-h)) / (2 * h)


@pytest.mark.parametrize("seed", range(5))
def test_decoupling_matrix_from_eq7_matches_finite_differences_of_eq3(seed):
    rng = np.random.default_rng(seed)
    c1 = (rng.uniform(-10, 10), rng.uniform(-20, -3), rng.uniform(-1.5, 1.5))
    c2 = (rng.uniform(-10, 10), rng.uniform(-20, -3), rng.uniform(-3, 3))
    v, w = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)
    T = metric_tensor(c1, c2)       # metric tensor: normaliser 1 m
    M = decoupling_matrix(T, c1[2], 1.0)
    np.testing.assert_allclose(M @ [v, w], _fd_output_rates(c1, c2, v, w), atol=1e-7)
    # the printed eq. (9) (lower-left -sin(phi1)/T_N) does not
    Mp = decoupling_matrix(T, c1[2], 1.0, m21_sign="printed")
    np.testing.assert_allclose((Mp @ [v, w])[1] - _fd_output_rates(c1, c2, v, w)[1],
                               -2.0 * math.sin(c1[2]) * v, atol=1e-7)


def test_scale_free_det_is_the_target_depth():
    """det(M) * T_N = -(tz2) / T_N^m for the metric tensor: 0 at the target, scale-free."""
    c1, c2 = (-8.0, -12.0, -0.59), (-2.0, -4.0, 0.3)
    T = metric_tensor(c1, c2)
    d = np.linalg.det(decoupling_matrix(T, c1[2], 1.0))
    tz2 = _target(c2)[1]
    assert d == pytest.approx(-tz2, rel=1e-9)


def test_config_defaults_are_the_papers_and_garbage_is_refused():
    c = ControllerConfig()
    assert (c.tau, c.th, c.k1, c.k2, c.ksm1, c.ksm2, c.k_w, c.bounded_v, c.bounded_w) == (
        100.0, 0.04, 0.5, 2.0, 0.02, 0.01, 0.4, 0.1, 0.05)
    assert c.strategy == "aligned" and 5.0 <= c.metric_normaliser <= 40.0
    for bad in ({"tau": 0}, {"metric_normaliser": -1}, {"strategy": "other"}, {"gain": 1},
                {"ksm1": 0.0}, {"boundary_layer": -0.1}, {"phi1_mode": "guess"}):
        with pytest.raises(pydantic.ValidationError):
            ControllerConfig(**bad)


def test_constructor_checks_phi1():
    with pytest.raises(ValueError):
        HomingController(ControllerConfig(phi1_mode="known"))
    with pytest.raises(ValueError):
        HomingController(ControllerConfig(), phi1=float("nan"))
    ctl = HomingController(ControllerConfig(phi1_mode="zero"))
    assert ctl.phi1 == 0.0
    assert HomingController(ControllerConfig(), phi1=0.3).phi1 == 0.3


def _est(c1, c2, **kw):
    e = TensorEstimate.from_metric(metric_tensor(c1, c2))
    return type(e)(**{**e.__dict__, **kw}) if kw else e


C1 = (-4.0, -14.0, math.radians(-24.0))


@pytest.mark.parametrize("strategy", ["paper", "aligned"])
@pytest.mark.parametrize("bad", ["none", "nan", "inf", "zero", "shape", "untrusted", "object"])
def test_bad_estimates_command_zero_and_never_raise(strategy, bad):
    ctl = HomingController(ControllerConfig(strategy=strategy), phi1=C1[2])
    good = ctl.step(0.0, _est(C1, C1))
    assert good.valid
    p = (C1[0] + 0.05, C1[1] + 0.1, C1[2])
    est = {"none": None,
           "nan": _est(C1, p, tensor=np.full((2, 2, 2), np.nan)),
           "inf": _est(C1, p, tensor=np.array([np.inf] + [0.0] * 7)),
           "zero": _est(C1, p, tensor=np.zeros((2, 2, 2))),
           "shape": _est(C1, p, tensor=np.ones(5)),
           "untrusted": _est(C1, p, trustworthy=False),
           "object": "not an estimate"}[bad]
    out = ctl.step(0.01, est)
    assert not out.valid and out.v == 0.0 and out.w == 0.0
    assert any(k.startswith("invalid_") for k in out.diagnostics)
    again = ctl.step(0.02, _est(C1, p))         # and it resumes
    assert again.valid and abs(again.v) < 0.5 and abs(again.w) < 0.5


@pytest.mark.parametrize("t", [float("nan"), "soon", None])
def test_bad_time_is_refused(t):
    ctl = HomingController(ControllerConfig(), phi1=C1[2])
    out = ctl.step(t, _est(C1, C1))
    assert not out.valid and out.v == 0.0


def test_time_going_backwards_is_refused():
    ctl = HomingController(ControllerConfig(), phi1=C1[2])
    assert ctl.step(1.0, _est(C1, C1)).valid
    out = ctl.step(0.5, _est(C1, C1))
    assert not out.valid and out.v == 0.0 and out.w == 0.0


def test_phases_of_the_aligned_strategy_and_reset():
    ctl = HomingController(ControllerConfig(), phi1=C1[2])
    out = ctl.step(0.0, _est(C1, C1))
    assert out.phase == "align" and out.v == 0.0 and out.w != 0.0   # target off-axis: turn
    assert out.diagnostics["target_bearing"] == pytest.approx(math.atan2(*_target(C1)),
                                                               abs=1e-9)
    ctl.reset()
    assert ctl.phase == "bootstrap" and ctl.switch_time is None


def _target(c):
    from firmware_py.core.tensor import target_in_camera
    return target_in_camera(c)


def test_paper_strategy_starts_in_position_with_zero_error():
    ctl = HomingController(ControllerConfig(strategy="paper"), phi1=C1[2])
    out = ctl.step(0.0, _est(C1, C1))
    assert out.phase == "position" and out.law == "decoupling"
    assert out.diagnostics["s1"] == 0.0 and out.diagnostics["s2"] == 0.0
    # NOTES §3: y(0) = (-z1, -x1) / d with the paper normaliser (d = distance to the target)
    d = math.hypot(C1[0], C1[1])
    assert out.diagnostics["y1"] == pytest.approx(-C1[1] / d, rel=1e-9)
    assert out.diagnostics["y2"] == pytest.approx(-C1[0] / d, rel=1e-9)


def test_bootstrap_on_estimated_tensors_moves_until_trustworthy_then_aligns():
    """From real estimates (noise-free bearings): at C2 = C1 the estimate is untrustworthy
    (start degeneracy), so the controller drives the bootstrap arc, estimates phi1 and aligns."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-30, 30, (60, 2))
    c1 = (-8.0, -12.0, math.radians(-33.69))
    th1, th3 = bearings_of_points(c1, pts), bearings_of_points((0, 0, 0), pts)
    ctl = HomingController(ControllerConfig(phi1_mode="estimated"))
    pose, dt, phases = c1, 0.05, []
    for k in range(200):
        est = estimate_tensor(th1, bearings_of_points(pose, pts), th3, rng=rng)
        out = ctl.step(k * dt, est)
        phases.append(out.phase)
        if k == 0:
            assert not est.trustworthy and out.phase == "bootstrap" and out.valid
            assert out.v > 0.0
        x, z, phi = pose
        pose = (x - out.v * dt * math.sin(phi), z + out.v * dt * math.cos(phi), phi + out.w * dt)
        if out.phase == "align":
            break
    assert phases[-1] == "align" and phases.count("bootstrap") > 1
    assert abs(ctl.phi1 - c1[2]) < math.radians(0.5)


def test_bootstrap_gives_up_with_a_zero_command():
    cfg = ControllerConfig(bootstrap_max_duration=1.0)
    ctl = HomingController(cfg)
    for k in range(30):
        out = ctl.step(k * 0.1, _est(C1, C1, trustworthy=False))
    assert out.phase == "bootstrap" and not out.valid and out.v == 0.0 and out.w == 0.0


def test_align_ends_when_a_jittering_target_bearing_changes_sign():
    """Estimates from bearings jitter by tenths of a degree: align must not wait for
    |beta| < 0.02 deg (it once sat out the whole align_timeout in a HIL run)."""
    c1 = (-0.55, -1.35, math.radians(-35.0))
    ctl = HomingController(ControllerConfig(), phi1=c1[2])
    toward = math.atan2(c1[0], -c1[1])          # heading that faces the target
    phases = []
    for k in range(200):
        jitter = math.radians(0.3) * (1 if k % 2 else -1)
        pose = (c1[0], c1[1], toward + jitter)  # already aligned, up to the jitter
        out = ctl.step(0.1 * k, TensorEstimate.from_metric(metric_tensor(c1, pose)))
        phases.append(out.phase)
        if out.phase == "position":
            break
    assert phases[-1] == "position" and len(phases) <= 3


def test_align_sign_test_ignores_the_wrap_at_180_degrees():
    """Facing away from the target, the bearing jitters across +-180 deg: that is not
    'aligned'; align keeps turning."""
    c1 = (-0.55, -1.35, math.radians(-35.0))
    ctl = HomingController(ControllerConfig(), phi1=c1[2])
    away = math.atan2(c1[0], -c1[1]) + math.pi
    outs = []
    for k in range(6):
        jitter = math.radians(0.3) * (1 if k % 2 else -1)
        pose = (c1[0], c1[1], away + jitter)
        outs.append(ctl.step(0.1 * k, TensorEstimate.from_metric(metric_tensor(c1, pose))))
    assert all(o.phase == "align" and abs(o.w) > 0.1 and o.v == 0.0 for o in outs)
