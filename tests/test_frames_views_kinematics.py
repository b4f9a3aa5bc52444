"""Bearing frames (outside data), triplet forming, and the wheel-speed conversions."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.core.frames import BadFrameError, BearingFrame
from firmware_py.core.kinematics import body_velocity, wheel_speeds
from firmware_py.core.views import form_triplets


def test_frame_wraps_bearings_and_drops_non_finite_ones():
    f = BearingFrame.create([1, 2, 3, 4], [3 * math.pi, -math.pi, np.nan, 0.5], stamp=1.0, seq=7)
    assert list(f.ids) == [1, 2, 4]
    assert np.allclose(f.bearings, [math.pi, math.pi, 0.5])
    assert f.stamp == 1.0 and f.seq == 7 and len(f) == 3
    with pytest.raises(ValueError):
        f.bearings[0] = 0.0  # frames are immutable once validated


@pytest.mark.parametrize("ids,bearings,stamp,match", [
    ([1, 2], [0.1], 0.0, "2 ids but 1 bearings"),
    ([1, 1], [0.1, 0.2], 0.0, "duplicate"),
    (["a"], [0.1], 0.0, "not numeric"),
    ([1], ["x"], 0.0, "not numeric"),
    ([1], [0.1], float("nan"), "stamp"),
    ([1], [0.1], "now", "stamp"),
])
def test_frame_rejects_garbage_with_a_clear_error(ids, bearings, stamp, match):
    with pytest.raises(BadFrameError, match=match):
        BearingFrame.create(ids, bearings, stamp=stamp)


def test_triplets_join_views_on_feature_id():
    initial = BearingFrame.create([5, 1, 9, 3], [0.5, 0.1, 0.9, 0.3], 0.0)
    current = BearingFrame.create([3, 9, 7, 1], [1.3, 1.9, 1.7, 1.1], 1.0)
    target = BearingFrame.create([1, 3, 4, 9], [2.1, 2.3, 2.4, 2.9], -1.0)
    t = form_triplets(initial, current, target)
    assert list(t.ids) == [1, 3, 9] and len(t) == 3
    assert np.allclose(t.theta1, [0.1, 0.3, 0.9])
    assert np.allclose(t.theta2, [1.1, 1.3, 1.9])
    assert np.allclose(t.theta3, [2.1, 2.3, 2.9])


def test_triplets_of_disjoint_views_are_empty():
    a = BearingFrame.create([1], [0.1], 0.0)
    b = BearingFrame.create([2], [0.2], 0.0)
    assert len(form_triplets(a, b, a)) == 0


def test_wheel_speeds_of_pure_motions():
    r, track = 0.1, 0.4
    left, right = wheel_speeds(2 * math.pi * r, 0.0, r, track)  # 1 wheel rev per second
    assert left == pytest.approx(1.0) and right == pytest.approx(1.0)
    left, right = wheel_speeds(0.0, 1.0, r, track)  # w > 0 turns left: right wheel forward
    assert right > 0 > left and right == pytest.approx(-left)
    left, right = wheel_speeds(1.0, 0.0, r, track, gear_ratio=10.0)
    assert left == pytest.approx(10.0 / (2 * math.pi * r))


@settings(max_examples=50, deadline=None)
@given(st.floats(-3, 3), st.floats(-5, 5), st.floats(0.02, 0.5), st.floats(0.1, 1.5),
       st.floats(1.0, 50.0))
def test_body_velocity_inverts_wheel_speeds(v, w, r, track, gear):
    back = body_velocity(*wheel_speeds(v, w, r, track, gear), r, track, gear)
    assert back == pytest.approx((v, w), abs=1e-9)


def test_velocity_and_acceleration_limits():
    from firmware_py.core.kinematics import clamp, slew

    assert clamp(2.0, 1.5) == 1.5 and clamp(-2.0, 1.5) == -1.5 and clamp(0.3, 1.5) == 0.3
    assert clamp(7.0, None) == 7.0
    assert slew(1.0, 0.0, 2.0, 0.1) == pytest.approx(0.2)
    assert slew(-1.0, 0.0, 2.0, 0.1) == pytest.approx(-0.2)
    assert slew(0.05, 0.0, 2.0, 0.1) == 0.05 and slew(1.0, 0.0, None, 0.1) == 1.0
