"""The ODrive CAN base driver against the simulated node core, in one process, on a
python-can virtual bus with explicit time (exact, no sleeps)."""

from __future__ import annotations

import itertools
import math
import socket
import struct
import threading

import can
import numpy as np
import pytest
from pydantic import ValidationError

from drivers import cansimple as cs
from drivers.config import CanTransportConfig
from drivers.odrive_can import OdriveCanDriver
from firmware_py.core.kinematics import wheel_speeds
from firmware_py.core.ports import DriverError
from firmware_py.core.robot import RobotConfig
from hil_sim.can_node import BaseNode, CanNodeConfig
from hil_sim.odrive_axis import AxisConfig

ROBOT = RobotConfig(wheel_radius=0.1, wheel_separation=0.4, gear_ratio=2.0,
                    left_wheel_direction=-1, right_wheel_direction=1)
_channels = itertools.count()


class Rig:
    """Node core + driver on a private virtual channel; `step` advances both by dt."""

    def __init__(self, **cfg):
        self.channel = f"test-odrive-{next(_channels)}"
        self.cfg = CanTransportConfig(interface="virtual", channel=self.channel,
                                      left_node_id=3, right_node_id=4, **cfg)
        self.node_bus = can.Bus(interface="virtual", channel=self.channel)
        self.node = BaseNode(self.cfg, ROBOT, CanNodeConfig(initial=(0.0, -1.0, 0.0),
                                                            axis=AxisConfig(pos_noise=0.0,
                                                                            vel_noise=0.0)),
                             rng=np.random.default_rng(0))
        self.drv = OdriveCanDriver(self.cfg, ROBOT)
        self.drv.open()
        self.t = 0.0
        self.handled: list[cs.CanSimpleMessage] = []

    def node_io(self) -> None:
        for frame in self.node.advance(self.t):
            self.node_bus.send(frame)
        while (m := self.node_bus.recv(0)) is not None:
            d = self.node.handle(m)
            if d is not None:
                self.handled.append(d)

    def step(self, dt=0.02, v=0.0, w=0.0, arm=True, send=True):
        self.t += dt
        self.node_io()
        fb = self.drv.poll(self.t)
        if arm and not fb.ready and self.drv.mode != "faulted":  # like the loop's arming
            self.drv.arm(self.t)
        if send:
            self.drv.send_velocity(v, w, self.t)
        self.node_io()
        return fb

    def until_ready(self, limit=100):
        if self.drv.mode == "faulted":
            self.drv.arm(self.t)  # a new start-up after a fault (the supervisor's choice)
        for _ in range(limit):
            if self.step().ready:
                return
        raise AssertionError(f"not ready: {self.drv.poll(self.t)}")

    def close(self):
        self.drv.stop()
        self.drv.close()
        self.node_bus.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_startup_sequence_is_confirmed_by_heartbeats(rig):
    fb = rig.step(arm=False)
    assert not fb.ready and rig.drv.mode == "idle"
    rig.until_ready()
    for axis in rig.node.axes.values():
        assert axis.state == cs.AxisState.CLOSED_LOOP_CONTROL
        assert axis.control_mode == cs.ControlMode.VELOCITY_CONTROL
        assert axis.input_mode == cs.InputMode.VEL_RAMP
    order = [d.cmd for d in rig.handled if d.node_id == 3 and d.cmd != cs.Cmd.SET_INPUT_VEL]
    # clear first, then (after a heartbeat showing no error) mode and closed loop
    assert order[0] == cs.Cmd.CLEAR_ERRORS
    first_mode = order.index(cs.Cmd.SET_CONTROLLER_MODE)
    assert order[first_mode + 1] == cs.Cmd.SET_AXIS_STATE
    assert rig.drv.poll(rig.t).error is None


@pytest.mark.parametrize("firmware", ["0.6", "0.5"])
def test_startup_and_stop_on_each_firmware_with_the_dbc_lengths(firmware):
    r = Rig(firmware=firmware)
    try:
        r.until_ready()
        r.drv.stop()
        r.node_io()
        assert all(a.state == cs.AxisState.IDLE for a in r.node.axes.values())
    finally:
        r.close()
    lengths = {}
    for d in r.handled:
        msg_def = r.node.proto.message(d.cmd)
        lengths[msg_def.name] = msg_def.length
    assert lengths["Set_Axis_State"] == 8
    assert lengths["Clear_Errors"] == (1 if firmware == "0.6" else 0)
    assert r.node.counters["garbage"] == 0


def test_requests_from_another_host_are_counted_not_taken_as_feedback(rig):
    rig.until_ready()
    intruder = can.Bus(interface="virtual", channel=rig.channel)
    try:
        intruder.send(can.Message(arbitration_id=3 << 5 | 0x09, is_extended_id=False,
                                  is_remote_frame=True))
        fb = rig.step(v=0.1)
    finally:
        intruder.shutdown()
    assert fb.extra["counters"]["requests_seen"] == 1
    assert fb.ready and fb.error is None
    assert rig.node.counters["answered_Get_Encoder_Estimates"] == 1


def test_not_ready_until_the_axes_report_closed_loop(rig):
    rig.node.heartbeats_enabled = False
    for _ in range(20):
        assert not rig.step().ready
    assert rig.drv.mode == "clearing"
    rig.node.heartbeats_enabled = True
    rig.until_ready()


def test_startup_timeout_is_a_fault_naming_the_axes():
    r = Rig(startup_timeout=1.0)
    try:
        r.node.heartbeats_enabled = False
        for _ in range(60):
            fb = r.step()
        assert not fb.ready
        assert "start-up not confirmed" in fb.error and "no heartbeat" in fb.error
    finally:
        r.close()


def test_refused_closed_loop_times_out_with_the_axis_state():
    r = Rig(startup_timeout=1.0)
    try:
        # an axis that refuses closed loop (e.g. a calibration problem): state stays IDLE
        r.node.axis("right").request_state = lambda state: False
        for _ in range(60):
            fb = r.step()
        assert "start-up not confirmed" in fb.error and "right node 4: state IDLE" in fb.error
    finally:
        r.close()


def test_velocity_commands_use_kinematics_and_wheel_directions(rig):
    rig.until_ready()
    for _ in range(100):
        fb = rig.step(v=0.3, w=-0.4)
    left, right = wheel_speeds(0.3, -0.4, ROBOT.wheel_radius, ROBOT.wheel_separation,
                               ROBOT.gear_ratio)
    assert rig.node.axis("left").input_vel == pytest.approx(-left, rel=1e-6)
    assert rig.node.axis("right").input_vel == pytest.approx(right, rel=1e-6)
    assert fb.extra["wheel_command"] == pytest.approx((-left, right))
    assert fb.v == pytest.approx(0.3, rel=1e-4) and fb.w == pytest.approx(-0.4, rel=1e-4)
    # wheel positions in wheel rev, forward positive, through the gear
    lp = rig.node.axis("left").pos
    assert fb.wheel_pos[0] == pytest.approx(-lp / ROBOT.gear_ratio, rel=1e-3)
    assert fb.wheel_pos[0] > 0 and fb.wheel_pos[1] > 0
    assert fb.last_rx == pytest.approx(rig.t)


def test_zero_commands_until_ready_and_for_non_finite_input(rig):
    rig.step(v=1.0, w=1.0, arm=False)
    assert rig.drv.poll(rig.t).extra["wheel_command"] == (0.0, 0.0)
    rig.until_ready()
    rig.step(v=math.nan, w=0.2)
    assert rig.drv.poll(rig.t).extra["wheel_command"] == (0.0, 0.0)
    assert rig.drv.counters["non_finite_commands"] == 1
    rig.step(v=0.1, w=math.inf)
    assert rig.node.axis("right").input_vel == 0.0


def test_every_cycle_sends_set_input_vel_to_both_axes(rig):
    rig.until_ready()
    rig.handled.clear()
    for _ in range(10):
        rig.step(v=0.1)
    vel = [d.node_id for d in rig.handled if d.cmd == cs.Cmd.SET_INPUT_VEL]
    assert vel.count(3) == 10 and vel.count(4) == 10


def test_watchdog_error_is_reported_and_commands_stop(rig):
    rig.until_ready()
    for _ in range(10):
        rig.step(v=0.2)
    for _ in range(40):  # the loop stops sending: the base watchdog trips after 0.5 s
        fb = rig.step(send=False, arm=False)
    assert not fb.ready
    assert "0x1000000 (WATCHDOG_TIMER_EXPIRED)" in fb.error  # the 0.6 flag
    assert rig.drv.mode == "faulted"
    rig.step(v=0.2, arm=False)
    assert rig.drv.poll(rig.t).extra["wheel_command"] == (0.0, 0.0)
    # arming again clears the axis errors and recovers
    rig.until_ready()
    assert rig.drv.poll(rig.t).error is None
    assert all(a.error == 0 for a in rig.node.axes.values())


def test_heartbeat_timeout_is_reported(rig):
    rig.until_ready()
    rig.node.heartbeats_enabled = False
    for _ in range(30):
        fb = rig.step(v=0.1, arm=False)
    assert not fb.ready and "heartbeat timeout" in fb.error


def test_axis_leaving_closed_loop_is_reported(rig):
    rig.until_ready()
    rig.node.axis("left").request_state(cs.AxisState.IDLE)  # e.g. someone else idled it
    for _ in range(10):
        fb = rig.step(v=0.1, arm=False)
    assert "left axis (node 3) left closed loop" in fb.error


def test_stop_sends_zero_then_idle(rig):
    rig.until_ready()
    for _ in range(20):
        rig.step(v=0.3)
    rig.handled.clear()
    rig.drv.stop()
    rig.node_io()
    cmds = [(d.node_id, d.cmd, dict(d.signals)) for d in rig.handled]
    assert cmds[:2] == [(3, cs.Cmd.SET_INPUT_VEL, {"Input_Vel": 0.0, "Input_Torque_FF": 0.0}),
                        (4, cs.Cmd.SET_INPUT_VEL, {"Input_Vel": 0.0, "Input_Torque_FF": 0.0})]
    assert [c[1] for c in cmds[2:]] == [cs.Cmd.SET_AXIS_STATE] * 2
    assert all(a.state == cs.AxisState.IDLE for a in rig.node.axes.values())
    assert not rig.drv.poll(rig.t).ready and rig.drv.mode == "idle"


def test_garbage_and_foreign_frames_are_counted_and_ignored(rig):
    rig.until_ready()
    intruder = can.Bus(interface="virtual", channel=rig.channel)
    try:
        garbage = [
            can.Message(arbitration_id=3 << 5 | 0x01, data=bytes(3), is_extended_id=False),
            can.Message(arbitration_id=4 << 5 | 0x09, data=struct.pack("<ff", math.nan, 0.0),
                        is_extended_id=False),
            can.Message(arbitration_id=4 << 5 | 0x05, data=bytes(8), is_extended_id=False),
        ]
        foreign = [
            can.Message(arbitration_id=9 << 5 | 0x01, data=bytes(8), is_extended_id=False),
            can.Message(arbitration_id=0x18FF0000, data=bytes(8), is_extended_id=True),
        ]
        for _ in range(50):
            for m in garbage + foreign:
                intruder.send(m)
            fb = rig.step(v=0.2)
        c = fb.extra["counters"]
        assert c["garbage"] == 150
        assert c["garbage_dlc"] == 50 and c["garbage_non_finite"] == 50
        assert c["garbage_unknown_cmd"] == 50
        assert c["foreign"] == 100
        assert fb.ready and fb.error is None
        assert fb.v == pytest.approx(0.2, rel=0.05)
    finally:
        intruder.shutdown()


# ----------------------------------------------------------------- failure modes


class DeadPeerBus(can.BusABC):
    """What python-can's socketcand bus does once the peer died: recv -> None forever,
    send -> BrokenPipeError (after the first send)."""

    def __init__(self):
        super().__init__(channel="dead")
        self.sends = 0
        self.closed = False

    def _recv_internal(self, timeout):
        return None, False

    def send(self, msg, timeout=None):
        self.sends += 1
        if self.sends > 1:
            raise BrokenPipeError(32, "Broken pipe")

    def shutdown(self):
        self.closed = True
        super().shutdown()


class RecvErrorBus(DeadPeerBus):
    def _recv_internal(self, timeout):
        raise can.CanError("Failed to receive: [Errno 104] Connection reset by peer")

    def send(self, msg, timeout=None):
        pass


def test_broken_pipe_means_bus_lost_and_reconnects_without_blocking():
    buses = [DeadPeerBus()]
    entered, release = threading.Event(), threading.Event()

    def factory():
        if buses:
            return buses.pop()
        entered.set()
        assert release.wait(5.0), "test did not release the factory"
        return RecvErrorBus()

    drv = OdriveCanDriver(CanTransportConfig(interface="virtual"), ROBOT, bus_factory=factory)
    drv.open()
    dead = drv._bus
    drv.arm(0.0)  # first send succeeds, the next raises BrokenPipeError
    fb = drv.poll(0.01)
    assert not fb.ready and "CAN bus lost: BrokenPipeError" in fb.error
    assert dead.closed and not drv.connected
    # the reconnect runs in a thread: poll returns while the factory is still blocked
    fb = drv.poll(0.02)
    assert entered.wait(5.0)
    assert not release.is_set() and not fb.extra["connected"]
    drv.send_velocity(0.1, 0.0, 0.03)  # no bus: dropped, no exception
    assert drv.counters["tx_dropped"] >= 1
    release.set()
    drv._connecting.join(5.0)
    # the new bus is installed, then fails on recv with a CanError: lost again
    fb = drv.poll(0.04)
    assert drv.counters["reconnects"] == 1 and drv.counters["bus_lost"] == 2
    assert not fb.extra["connected"]
    assert "BrokenPipeError" in fb.error  # the first cause stays latched until arm
    # the next attempt waits for reconnect_interval (1 s)
    drv.poll(0.5)
    assert drv._connecting is None
    drv.poll(1.1)
    assert drv._connecting is not None
    drv.stop()
    drv.close()


def test_reconnect_failures_are_counted_and_retried_at_the_interval():
    calls = []

    def factory():
        calls.append(1)
        raise OSError(111, "Connection refused")

    drv = OdriveCanDriver(CanTransportConfig(interface="virtual", reconnect_interval=1.0),
                          ROBOT, bus_factory=factory)
    with pytest.raises(DriverError, match="Connection refused"):
        drv.open()
    drv._next_reconnect = 0.0
    for k in range(30):  # 3 s of polls at 10 Hz
        drv.poll(k * 0.1)
        if drv._connecting is not None:
            drv._connecting.join(5.0)
    assert 3 <= len(calls) - 1 <= 4
    assert drv.counters["reconnect_failures"] >= 2
    drv.stop()  # never raises, even without a bus
    drv.close()


def test_open_socketcand_on_a_closed_port_fails_fast_with_driver_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    drv = OdriveCanDriver(CanTransportConfig(port=port, connect_timeout=0.5), ROBOT)
    with pytest.raises(DriverError, match="cannot open CAN bus"):
        drv.open()


def test_config_validation():
    with pytest.raises(ValidationError):
        CanTransportConfig(left_node_id=2, right_node_id=2)
    with pytest.raises(ValidationError):
        CanTransportConfig(left_node_id=64)
    with pytest.raises(ValidationError):
        CanTransportConfig(heartbeat_timeout=0)
    with pytest.raises(ValidationError):
        CanTransportConfig(bogus=True)
    with pytest.raises(ValidationError):
        CanTransportConfig(input_mode="torque")


def test_bad_geometry_is_a_driver_error():
    class Geo:
        wheel_radius, wheel_separation, gear_ratio = 0.1, 0.0, 1.0
        left_wheel_direction = right_wheel_direction = 1

    with pytest.raises(DriverError):
        OdriveCanDriver(CanTransportConfig(), Geo())
    Geo.wheel_separation, Geo.left_wheel_direction = 0.4, 0
    with pytest.raises(DriverError):
        OdriveCanDriver(CanTransportConfig(), Geo())
