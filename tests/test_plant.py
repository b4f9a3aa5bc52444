"""The unicycle plant of eq. (2): exact arc integration, limits, history, bad input."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.core.angles import wrap
from hil_sim.config import PlantConfig
from hil_sim.plant import Unicycle, arc_step


def rk4(pose, v, w, dt, n=2000):
    """Reference: classical RK4 of x' = -v sin phi, z' = v cos phi, phi' = w."""
    def f(s):
        return np.array([-v * math.sin(s[2]), v * math.cos(s[2]), w])
    s = np.array(pose, dtype=float)
    h = dt / n
    for _ in range(n):
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


@pytest.mark.parametrize("v,w,dt", [(0.3, 0.5, 2.0), (-0.2, -1.3, 1.5), (0.1, 3.0, 4.0),
                                    (0.25, 1e-7, 3.0), (0.0, 0.7, 1.0)])
def test_arc_matches_fine_integration(v, w, dt):
    pose = (1.0, -2.0, 0.4)
    np.testing.assert_allclose(arc_step(pose, v, w, dt), rk4(pose, v, w, dt), atol=1e-10)


def test_conventions_forward_axis():
    # phi = 0 faces +z; phi = +90 deg faces -x (forward axis (-sin phi, cos phi))
    assert arc_step((0.0, 0.0, 0.0), 1.0, 0.0, 1.0) == pytest.approx((0.0, 1.0, 0.0))
    assert arc_step((0.0, 0.0, math.pi / 2), 1.0, 0.0, 1.0) == pytest.approx(
        (-1.0, 0.0, math.pi / 2))


def test_straight_line_limit_is_continuous():
    pose = (0.0, 0.0, 0.3)
    straight = arc_step(pose, 0.5, 0.0, 2.0)
    for w in (1e-3, 1e-5, 1e-9, -1e-9):
        np.testing.assert_allclose(arc_step(pose, 0.5, w, 2.0), straight,
                                   atol=2e-3 * abs(w) / 1e-3 + 1e-15)


@settings(max_examples=60, deadline=None)
@given(v=st.floats(-1, 1), w=st.floats(-3, 3), dt=st.floats(1e-3, 2.0))
def test_two_half_steps_equal_one_step(v, w, dt):
    """Exactness: for constant inputs the flow composes (no discretisation error)."""
    pose = (0.5, -3.0, -0.2)
    half = arc_step(arc_step(pose, v, w, dt / 2), v, w, dt / 2)
    np.testing.assert_allclose(half, arc_step(pose, v, w, dt), atol=1e-12)


def test_pure_rotation_and_circle():
    p = Unicycle((0.0, 0.0, 0.0))
    p.step(0.0, 1.0, math.pi)
    assert p.pose[:2] == pytest.approx((0.0, 0.0))
    assert p.pose[2] == pytest.approx(math.pi)
    # a full circle returns to the start
    q = Unicycle((2.0, 3.0, 0.1))
    for _ in range(10):
        q.step(0.5, 2 * math.pi / 10.0, 1.0)
    assert q.pose[:2] == pytest.approx((2.0, 3.0), abs=1e-12)
    assert q.t == pytest.approx(10.0)


def test_wrap():
    assert wrap(3 * math.pi) == pytest.approx(math.pi)
    assert wrap(-math.pi) == pytest.approx(math.pi)
    assert wrap(-3.0) == pytest.approx(-3.0)
    p = Unicycle((0.0, 0.0, 0.0))
    p.step(0.0, 1.0, 4.0)
    assert p.pose[2] == pytest.approx(4.0)          # continuous
    assert p.pose_wrapped[2] == pytest.approx(4.0 - 2 * math.pi)


def test_speed_limits_saturate():
    p = Unicycle(config=PlantConfig(max_velocity=0.5, max_angular_velocity=0.2))
    p.step(2.0, -1.0, 1.0)
    assert (p.v, p.w) == (0.5, -0.2)
    assert p.pose == pytest.approx(arc_step((0.0, 0.0, 0.0), 0.5, -0.2, 1.0), rel=1e-12)


def test_acceleration_limits_ramp():
    p = Unicycle(config=PlantConfig(max_acceleration=1.0, max_angular_acceleration=2.0))
    vs = []
    for _ in range(5):
        p.step(0.35, 1.0, 0.1)
        vs.append((p.v, p.w))
    np.testing.assert_allclose([v for v, _ in vs], [0.1, 0.2, 0.3, 0.35, 0.35])
    np.testing.assert_allclose([w for _, w in vs], [0.2, 0.4, 0.6, 0.8, 1.0])


def test_history_optional():
    p = Unicycle((1.0, 2.0, 0.0), record=True)
    p.step(0.1, 0.0, 0.5)
    p.step(0.1, 0.2, 0.5)
    h = p.history_array()
    assert h.shape == (3, 6)
    np.testing.assert_allclose(h[:, 0], [0.0, 0.5, 1.0])
    np.testing.assert_allclose(h[-1, 1:4], p.pose)
    assert tuple(h[-1, 4:]) == (0.1, 0.2)
    q = Unicycle()
    q.step(1.0, 0.0, 1.0)
    assert q.history == [] and q.history_array().shape == (0, 6)
    p.reset((0.0, 0.0, 0.0))
    assert len(p.history) == 1 and p.t == 0.0 and p.v == 0.0


@pytest.mark.parametrize("v,w,dt", [(math.nan, 0.0, 0.1), (0.0, math.inf, 0.1), (0.1, 0.0, 0.0),
                                    (0.1, 0.0, -0.01), (0.1, 0.0, math.nan), ("a", 0.0, 0.1),
                                    (None, 0.0, 0.1)])
def test_bad_step_input_raises_and_keeps_state(v, w, dt):
    p = Unicycle((1.0, 2.0, 0.3))
    with pytest.raises(ValueError):
        p.step(v, w, dt)
    assert p.pose == (1.0, 2.0, 0.3) and p.t == 0.0


@pytest.mark.parametrize("pose", [(0.0, 1.0), (0.0, math.nan, 0.0), ("x", 0, 0), 5.0])
def test_bad_pose_raises(pose):
    with pytest.raises(ValueError):
        Unicycle(pose)


def test_bad_limits_rejected():
    with pytest.raises(ValueError):
        PlantConfig(max_velocity=-1.0)
    with pytest.raises(ValueError):
        PlantConfig(max_speed=1.0)
