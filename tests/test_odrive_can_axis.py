"""The simulated ODrive axis (hil_sim.odrive_axis) and the base node core (hil_sim.can_node)."""

from __future__ import annotations

import math
import struct

import can
import numpy as np
import pytest
from pydantic import ValidationError

from drivers import cansimple as cs
from drivers.config import CanTransportConfig
from firmware_py.core.kinematics import wheel_speeds
from firmware_py.core.robot import RobotConfig
from hil_sim.can_node import BaseNode, CanNodeConfig
from hil_sim.odrive_axis import AxisConfig, OdriveAxis

QUIET = AxisConfig(pos_noise=0.0, vel_noise=0.0)


def closed_loop_axis(config=QUIET, input_mode=cs.InputMode.PASSTHROUGH) -> OdriveAxis:
    a = OdriveAxis(config)
    a.set_controller_mode(cs.ControlMode.VELOCITY_CONTROL, input_mode)
    assert a.request_state(cs.AxisState.CLOSED_LOOP_CONTROL)
    return a


def test_starts_idle_in_position_mode_and_holds_zero():
    a = OdriveAxis(QUIET)
    assert a.state == cs.AxisState.IDLE and a.control_mode == cs.ControlMode.POSITION_CONTROL
    a.set_input_vel(5.0)
    a.step(0.1)
    assert a.vel == 0.0 and a.pos == 0.0


def test_position_mode_in_closed_loop_does_not_follow_velocity():
    a = OdriveAxis(QUIET)
    a.request_state(cs.AxisState.CLOSED_LOOP_CONTROL)
    a.set_input_vel(5.0)
    a.step(0.1)
    assert a.vel == 0.0


def test_first_order_response_is_exact():
    a = closed_loop_axis()
    a.set_input_vel(2.0)
    a.step(0.05)
    tc = QUIET.time_constant
    assert a.vel == pytest.approx(2.0 * (1 - math.exp(-0.05 / tc)), rel=1e-12)
    # position: integral of the response, compared with many tiny steps
    b = closed_loop_axis()
    b.set_input_vel(2.0)
    for _ in range(5000):
        b.step(0.05 / 5000)
    assert a.pos == pytest.approx(b.pos, rel=1e-9)
    assert a.pos == pytest.approx(2.0 * (0.05 - tc * (1 - math.exp(-0.05 / tc))), rel=1e-12)


def test_velocity_ramp_limits_the_setpoint_slope():
    cfg = AxisConfig(pos_noise=0.0, vel_noise=0.0, vel_ramp_rate=10.0)
    a = closed_loop_axis(cfg, cs.InputMode.VEL_RAMP)
    a.set_input_vel(5.0)
    a.step(0.1)
    assert a.setpoint == pytest.approx(1.0)
    for _ in range(10):
        a.set_input_vel(5.0)  # feeds the watchdog
        a.step(0.1)
    assert a.setpoint == pytest.approx(5.0)


def test_vel_limit_clamps():
    a = closed_loop_axis(AxisConfig(pos_noise=0, vel_noise=0, vel_limit=3.0))
    a.set_input_vel(-10.0)
    a.step(0.01)
    assert a.setpoint == -3.0


def test_watchdog_trips_without_set_input_vel():
    a = closed_loop_axis()
    a.set_input_vel(1.0)
    for _ in range(4):
        a.step(0.1)
        a.set_input_vel(1.0)  # fed every 100 ms: no trip
    assert a.state == cs.AxisState.CLOSED_LOOP_CONTROL and a.error == 0
    for _ in range(6):
        a.step(0.1)
    assert a.state == cs.AxisState.IDLE
    assert a.error & cs.AxisError.WATCHDOG_TIMER_EXPIRED
    for _ in range(20):
        a.step(0.1)
    assert abs(a.vel) < 1e-6  # the wheel comes to rest


def test_closed_loop_refused_with_active_error_until_cleared():
    a = closed_loop_axis()
    a.estop()
    assert a.state == cs.AxisState.IDLE and a.error & cs.AxisError.ESTOP_REQUESTED
    assert not a.request_state(cs.AxisState.CLOSED_LOOP_CONTROL)
    a.clear_errors()
    assert a.request_state(cs.AxisState.CLOSED_LOOP_CONTROL)


def test_unsupported_state_requests_are_refused():
    a = OdriveAxis(QUIET)
    assert not a.request_state(cs.AxisState.FULL_CALIBRATION_SEQUENCE)
    assert not a.request_state(1234)
    assert a.state == cs.AxisState.IDLE


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_axis_refuses_non_finite_input(bad):
    a = closed_loop_axis()
    with pytest.raises(ValueError):
        a.set_input_vel(bad)
    with pytest.raises(ValueError):
        a.step(bad)
    with pytest.raises(ValueError):
        a.step(-0.1)


def test_encoder_noise_is_seeded():
    cfg = AxisConfig(pos_noise=0.01, vel_noise=0.1)
    a = OdriveAxis(cfg)
    one = [a.estimates(np.random.default_rng(3)) for _ in range(2)]
    assert one[0] == one[1] and one[0] != (0.0, 0.0)
    assert OdriveAxis(QUIET).estimates(np.random.default_rng(3)) == (0.0, 0.0)


def test_axis_config_rejects_bad_values():
    with pytest.raises(ValidationError):
        AxisConfig(time_constant=0.0)
    with pytest.raises(ValidationError):
        AxisConfig(watchdog_timeout=-1)
    with pytest.raises(ValidationError):
        AxisConfig(bogus=1)


# ------------------------------------------------------------------------ BaseNode core

ROBOT = RobotConfig(wheel_radius=0.1, wheel_separation=0.4, gear_ratio=2.0,
                    left_wheel_direction=-1, right_wheel_direction=1)
CAN = CanTransportConfig(interface="virtual", left_node_id=3, right_node_id=4)


def make_node(**node_kw) -> BaseNode:
    cfg = CanNodeConfig(initial=(0.0, -1.0, 0.0), axis=QUIET, **node_kw)
    return BaseNode(CAN, ROBOT, cfg, rng=np.random.default_rng(0))


def msg(m: can.Message) -> can.Message:
    return can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False)


def enable(node: BaseNode) -> None:
    for n in node.node_ids:
        node.handle(msg(cs.set_controller_mode(n, cs.ControlMode.VELOCITY_CONTROL,
                                               cs.InputMode.PASSTHROUGH)))
        node.handle(msg(cs.set_axis_state(n, cs.AxisState.CLOSED_LOOP_CONTROL)))


def test_node_publishes_heartbeats_and_estimates_at_their_periods():
    node = make_node()
    frames = []
    for k in range(1, 101):
        frames += node.advance(k * 0.01)
    counts = {}
    for f in frames:
        d = cs.decode(f)
        counts[(d.node_id, d.cmd)] = counts.get((d.node_id, d.cmd), 0) + 1
    for n in (3, 4):
        assert counts[(n, cs.Cmd.HEARTBEAT)] in (10, 11)
        assert counts[(n, cs.Cmd.GET_ENCODER_ESTIMATES)] in (100, 101)
    hb = [cs.decode(f) for f in frames if cs.decode(f).cmd == cs.Cmd.HEARTBEAT][0]
    assert hb.signals["Axis_State"] == cs.AxisState.IDLE


def test_node_drives_the_plant_through_the_wheel_directions():
    node = make_node()
    enable(node)
    v, w = 0.2, 0.0
    left, right = wheel_speeds(v, w, ROBOT.wheel_radius, ROBOT.wheel_separation, ROBOT.gear_ratio)
    t = 0.0
    for _ in range(200):  # 2 s, commands every 10 ms
        node.handle(msg(cs.set_input_vel(3, -left)))  # left wheel mounted reversed
        node.handle(msg(cs.set_input_vel(4, right)))
        t += 0.01
        node.advance(t)
    x, z, phi = node.plant.pose
    # straight ahead along +z (phi = 0), lag of the first-order response
    assert abs(x) < 1e-9 and abs(phi) < 1e-9
    expected = v * (2.0 - QUIET.time_constant * (1 - math.exp(-2.0 / QUIET.time_constant)))
    assert z - (-1.0) == pytest.approx(expected, rel=1e-3)
    assert node.body[0] == pytest.approx(v, rel=1e-6)


def test_node_turns_counter_clockwise_when_the_right_wheel_is_faster():
    node = make_node()
    enable(node)
    left, right = wheel_speeds(0.0, 0.5, ROBOT.wheel_radius, ROBOT.wheel_separation,
                               ROBOT.gear_ratio)
    t = 0.0
    for _ in range(100):
        node.handle(msg(cs.set_input_vel(3, -left)))
        node.handle(msg(cs.set_input_vel(4, right)))
        t += 0.01
        node.advance(t)
    assert node.plant.pose[2] > 0.3
    assert node.body[1] == pytest.approx(0.5, rel=1e-3)


@pytest.mark.parametrize("frame,reason", [
    (can.Message(arbitration_id=3 << 5 | 0x0D, data=bytes(5), is_extended_id=False), "dlc"),
    (can.Message(arbitration_id=3 << 5 | 0x04, data=bytes(8), is_extended_id=False),
     "unknown_cmd"),
    (can.Message(arbitration_id=4 << 5 | 0x0D, data=struct.pack("<ff", math.nan, 0),
                 is_extended_id=False), "non_finite"),
])
def test_node_counts_and_ignores_garbage(frame, reason):
    node = make_node()
    enable(node)
    assert node.handle(frame) is None
    assert node.counters["garbage"] == 1 and node.counters[f"garbage_{reason}"] == 1
    node.advance(0.1)
    assert all(a.vel == 0.0 and a.error == 0 for a in node.axes.values())


def test_node_ignores_other_nodes_and_status_frames_claiming_its_ids():
    node = make_node()
    assert node.handle(msg(cs.set_input_vel(9, 1.0))) is None
    assert node.handle(can.Message(arbitration_id=3 << 5 | 0x0D, data=bytes(8),
                                   is_extended_id=True)) is None
    assert node.counters["foreign"] == 2
    assert node.handle(msg(cs.heartbeat(3, 0, 8))) is None
    assert node.counters["conflicting_status"] == 1


def test_node_mute_heartbeats_keeps_estimates():
    node = make_node()
    node.heartbeats_enabled = False
    frames = node.advance(0.5)
    cmds = {cs.decode(f).cmd for f in frames}
    assert cmds == {cs.Cmd.GET_ENCODER_ESTIMATES}


def test_node_advance_rejects_non_finite_time():
    with pytest.raises(ValueError):
        make_node().advance(math.nan)
