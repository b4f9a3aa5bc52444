"""The ArduPilot Rover MAVLink driver in one process: the handshake state machine, the
telemetry it asks for (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM fallback, arrival
checks), the frame mapping, faults, garbage, signing and the .tlog, against the simulated vehicle
(`hil_sim.mavlink_vehicle`) or a scripted raw peer on loopback UDP. Both sides run on
an injected clock, so every timeout below is exact."""

from __future__ import annotations

import math
import shutil
import socket
import subprocess
import sys

import pytest
from mavlink_peer import Peer
from pydantic import ValidationError

from drivers.config import MavlinkTransportConfig
from drivers.mavlink_protocol import (
    ROVER_MODES,
    TYPE_MASK_VELOCITY_YAW_RATE,
    body_ned_command,
    ensure_mavlink2,
    ned_to_pose,
    paper_velocity,
    pose_to_ned,
)
from drivers.mavlink_rover import MavlinkRoverDriver
from firmware_py.core.ports import DriverError
from hil_sim.config import PlantConfig
from hil_sim.mavlink_vehicle import MavlinkVehicle, MavlinkVehicleConfig

mavlink = ensure_mavlink2()
GUIDED, HOLD = ROVER_MODES["GUIDED"], ROVER_MODES["HOLD"]
KEY_A = "a1" * 32
KEY_B = "b2" * 32


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------ frame mapping (pure)
def test_yaw_rate_is_minus_w_and_forward_speed_is_v():
    assert body_ned_command(0.3, 0.5) == (0.3, -0.5)
    assert body_ned_command(-0.2, -1.0) == (-0.2, 1.0)
    assert paper_velocity(*body_ned_command(0.7, -0.25)) == (0.7, -0.25)


def test_non_finite_commands_map_to_zero():
    assert body_ned_command(math.nan, math.inf) == (0.0, 0.0)
    assert body_ned_command(0.4, -math.inf) == (0.4, 0.0)


def test_pose_mapping_matches_both_kinematics():
    """The paper's x' = -v sin(phi), z' = v cos(phi), phi' = w and NED's
    north' = v cos(yaw), east' = v sin(yaw), yaw' = yaw_rate describe the same motion
    with north = z, east = x, yaw = -phi, yaw_rate = -w."""
    v, w = 0.8, 0.3
    for phi in (-2.0, -0.4, 0.0, 0.7, 3.0):
        x_dot, z_dot = -v * math.sin(phi), v * math.cos(phi)
        _, _, yaw = pose_to_ned(0.0, 0.0, phi)
        _, yaw_rate = body_ned_command(v, w)
        assert (v * math.cos(yaw), v * math.sin(yaw)) == pytest.approx((z_dot, x_dot))
        assert yaw_rate == -w  # d(yaw)/dt = -d(phi)/dt
    assert ned_to_pose(*pose_to_ned(1.5, -2.0, 0.4)) == pytest.approx((1.5, -2.0, 0.4))
    # w > 0 from heading north (phi = 0): counter-clockwise, the nose swings west (x < 0)
    assert pose_to_ned(-1.0, 0.0, 0.0)[1] < 0


# ------------------------------------------------------------------ configuration
@pytest.mark.parametrize("bad", [
    {"connection": "udpin:127.0.0.1"}, {"connection": "http://x:1"}, {"connection": ""},
    {"connection": "udpout:127.0.0.1:70000"}, {"signing_key": "zz" * 32},
    {"signing_key": "ab" * 31}, {"source_system": 0}, {"target_system": 256},
    {"link_timeout": 0.0}, {"heartbeat_rate": -1.0}, {"command_retries": -1},
    {"baud": 10}, {"no_such_option": True}, {"stream_rate": 0.5}, {"stream_rate": 51},
    {"stream_timeout": 0.0},
])
def test_bad_transport_config_is_refused(bad):
    with pytest.raises(ValidationError):
        MavlinkTransportConfig(**bad)


def test_good_transport_configs():
    for conn in ("udpin:127.0.0.1:14550", "udpout:localhost:14551", "tcp:127.0.0.1:5760",
                 "tcpin:0.0.0.0:5760", "/dev/ttyACM0", "COM3"):
        assert MavlinkTransportConfig(connection=conn).connection == conn
    cfg = MavlinkTransportConfig(signing_key=KEY_A.upper())
    assert cfg.signing_secret == bytes.fromhex(KEY_A)


def test_open_failures_are_driver_errors():
    with pytest.raises(DriverError, match="cannot open"):
        MavlinkRoverDriver(MavlinkTransportConfig(connection="udpin:192.0.2.1:14550")).open()
    with socket.socket() as s:  # a TCP port with nobody listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(DriverError, match="cannot open"):
        MavlinkRoverDriver(MavlinkTransportConfig(connection=f"tcp:127.0.0.1:{port}")).open()


def test_arm_before_open_is_an_error_and_other_calls_are_harmless():
    d = MavlinkRoverDriver()
    with pytest.raises(DriverError, match="open"):
        d.arm(0.0)
    d.send_velocity(1.0, 1.0, 0.0)
    fb = d.poll(0.0)
    assert not fb.ready and fb.error is None
    d.stop()
    d.close()


# ------------------------------------------------------------------ rig: driver + vehicle
class Rig:
    """Driver (udpin) and simulated vehicle (udpout) in one process on one fake clock."""

    def __init__(self, vehicle: dict | None = None, driver: dict | None = None, tlog=None):
        port = free_udp_port()
        self.t = 100.0
        vcfg = {"heartbeat_rate": 2.0, "initial_pose": (0.0, -3.0, 0.0),
                "plant": PlantConfig(), **(vehicle or {})}
        self.events: list[dict] = []
        self.vehicle = MavlinkVehicle(
            MavlinkVehicleConfig(connection=f"udpout:127.0.0.1:{port}", **vcfg),
            clock=lambda: self.t, events=self.events.append)
        dcfg = {"link_timeout": 2.0, "heartbeat_timeout": 3.0, "ack_timeout": 0.5,
                **(driver or {})}
        self.driver = MavlinkRoverDriver(MavlinkTransportConfig(
            connection=f"udpin:127.0.0.1:{port}", record_tlog=tlog, **dcfg))
        self.driver.open()
        self.vehicle.open()
        self.vehicle_alive = True

    def step(self, dt: float = 0.02, v: float | None = None, w: float = 0.0):
        if self.vehicle_alive:
            self.vehicle.spin_once(self.t)
        fb = self.driver.poll(self.t)
        if v is not None:
            self.driver.send_velocity(v, w, self.t)
        self.t += dt
        return fb

    def until(self, cond, max_s: float = 10.0, **kw):
        t_end = self.t + max_s
        while self.t < t_end:
            fb = self.step(**kw)
            if cond(fb):
                return fb
        raise AssertionError(f"condition not met within {max_s} s (fake time); "
                             f"state {self.driver.state}, error {self.driver.feedback().error}")

    def arm(self, max_s: float = 10.0):
        self.driver.arm(self.t)
        return self.until(lambda fb: fb.ready or fb.error, max_s)

    def close(self):
        self.driver.stop()
        self.driver.close()
        self.vehicle.close()


@pytest.fixture
def rig_factory():
    rigs = []

    def make(**kw) -> Rig:
        rigs.append(Rig(**kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def test_handshake_sets_guided_then_arms(rig_factory):
    rig = rig_factory()
    fb = rig.arm()
    assert fb.ready and fb.error is None
    assert rig.vehicle.model.mode == GUIDED and rig.vehicle.model.armed
    assert fb.extra["mode"] == "GUIDED" and fb.extra["armed"]
    assert rig.driver.state == "ready"


def test_already_guided_vehicle_is_only_armed(rig_factory):
    rig = rig_factory(vehicle={"initial_mode": GUIDED})
    assert rig.arm().ready
    commands = [e["command"] for e in rig.events if e["event"] == "ack"]
    assert commands == [mavlink.MAV_CMD_SET_MESSAGE_INTERVAL] * 2 + [
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM]   # no DO_SET_MODE


def test_streams_are_asked_for_at_the_stream_rate_and_arrive(rig_factory):
    """The vehicle's defaults are Rover's 1 Hz (SRn_*); the driver asks for ATTITUDE and
    LOCAL_POSITION_NED at stream_rate before GUIDED, and is ready only once both came."""
    rig = rig_factory(driver={"stream_rate": 20.0})
    assert rig.vehicle.schedule.period["ATTITUDE"] == 1.0
    fb = rig.arm()
    assert fb.ready and fb.extra["stream_method"] == "SET_MESSAGE_INTERVAL ACCEPTED"
    assert rig.vehicle.schedule.period["ATTITUDE"] == pytest.approx(0.05)
    assert rig.vehicle.schedule.period["LOCAL_POSITION_NED"] == pytest.approx(0.05)
    assert rig.vehicle.schedule.period["GLOBAL_POSITION_INT"] == 1.0   # not asked for
    for _ in range(200):
        rig.step(dt=0.01)
    rates = rig.driver.feedback().extra["stream_rates_hz"]
    assert rates["ATTITUDE"] == pytest.approx(20.0, rel=0.05)
    assert rates["LOCAL_POSITION_NED"] == pytest.approx(20.0, rel=0.05)


def test_old_firmware_without_set_message_interval_gets_request_data_stream(rig_factory):
    rig = rig_factory(driver={"stream_rate": 10.0})
    telemetry = rig.vehicle._telemetry_command
    rig.vehicle._telemetry_command = lambda command, p, link: (
        mavlink.MAV_RESULT_UNSUPPORTED if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        else telemetry(command, p, link))
    fb = rig.arm()
    assert fb.ready
    assert fb.extra["stream_method"] == ("REQUEST_DATA_STREAM 10 Hz "
                                         "(SET_MESSAGE_INTERVAL UNSUPPORTED)")
    assert rig.vehicle.counters["stream_requests"] == 2   # POSITION and EXTRA1
    for name in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
        assert rig.vehicle.schedule.period[name] == pytest.approx(0.1)
    assert rig.vehicle.schedule.period["SYS_STATUS"] == 1.0   # another group


def test_streams_that_never_come_are_a_fault_at_the_stream_timeout(rig_factory):
    """The vehicle accepts the intervals but sends nothing (SRn_* 0 and the request
    lost): the driver faults stream_timeout after asking, naming the stream."""
    rig = rig_factory(vehicle={"sr_extra1": 0.0, "sr_position": 0.0},
                      driver={"stream_timeout": 1.5})
    rig.vehicle.schedule.set_interval = lambda name, param: True   # ACCEPTED, ignored
    fb = rig.arm()
    assert not fb.ready
    assert "no ATTITUDE from the vehicle within 1.5 s of asking for 10 Hz" in fb.error
    assert "SET_MESSAGE_INTERVAL ACCEPTED" in fb.error and "SRn_EXTRA1" in fb.error
    assert rig.vehicle.model.mode == GUIDED and rig.vehicle.counters["setpoints"] == 0


def test_a_stream_falling_silent_while_running_is_a_fault(rig_factory):
    rig = rig_factory(driver={"stream_timeout": 1.0})
    assert rig.arm().ready
    rig.vehicle.schedule.period["LOCAL_POSITION_NED"] = None   # stops; heartbeats go on
    fb = rig.until(lambda fb: fb.error, max_s=2.0, v=0.1)
    assert "LOCAL_POSITION_NED stopped arriving" in fb.error and not fb.ready


def test_velocity_commands_reach_the_vehicle_with_the_documented_mapping(rig_factory):
    rig = rig_factory()
    assert rig.arm().ready
    got = []
    rig.vehicle.model.set_position_target = (
        lambda frame, mask, vx, vy, yr, now, f=rig.vehicle.model.set_position_target:
        got.append((frame, mask, vx, vy, yr)) or f(frame, mask, vx, vy, yr, now))
    for _ in range(50):
        rig.step(v=0.3, w=0.5)  # 1 s at 50 Hz
    frame, mask, vx, vy, yr = got[-1]
    assert frame == mavlink.MAV_FRAME_BODY_NED and mask == TYPE_MASK_VELOCITY_YAW_RATE == 1511
    assert vx == pytest.approx(0.3) and vy == 0.0 and yr == pytest.approx(-0.5)
    # the rover turned counter-clockwise (phi up) and its nose swung west (x < 0)
    x, z, phi = rig.vehicle.model.plant.pose
    assert phi == pytest.approx(0.5, abs=0.03) and x < 0 and z > -3.0
    fb = rig.until(lambda fb: fb.extra["yaw_ned"] < -0.45, max_s=1.0, v=0.3, w=0.5)
    assert fb.v == pytest.approx(0.3, abs=1e-6) and fb.w == pytest.approx(0.5, abs=1e-6)
    assert fb.extra["pose_local"][2] == pytest.approx(-fb.extra["yaw_ned"])


def test_nothing_is_streamed_before_ready_and_garbage_commands_send_zero(rig_factory):
    rig = rig_factory()
    for _ in range(10):
        rig.step(v=1.0, w=1.0)  # not armed yet: dropped
    assert rig.vehicle.counters["setpoints"] == 0
    assert rig.arm().ready
    rig.step(v=math.nan, w=math.inf)
    rig.step()
    assert rig.vehicle.model.speed == 0.0 and rig.vehicle.model.turn_rate == 0.0
    assert rig.vehicle.model.targets_accepted == 1


def test_stop_sends_zero_then_asks_for_hold(rig_factory):
    rig = rig_factory()
    assert rig.arm().ready
    for _ in range(20):
        rig.step(v=0.5, w=0.0)
    assert rig.vehicle.model.plant.v == pytest.approx(0.5)
    rig.driver.stop()
    rig.vehicle.spin_once(rig.t)
    assert rig.vehicle.model.mode == HOLD
    assert rig.vehicle.model.plant.v == 0.0 or rig.vehicle.model.commanded(rig.t) == (0.0, 0.0)
    fb = rig.step()
    assert not fb.ready and fb.error is None and rig.driver.state == "stopped"


def test_mode_refusal_is_a_clear_fault_and_nothing_moves(rig_factory):
    rig = rig_factory(vehicle={"refuse_modes": [GUIDED]})
    fb = rig.arm()
    assert not fb.ready
    assert "refused GUIDED" in fb.error and "FAILED" in fb.error
    for _ in range(20):
        rig.step(v=1.0, w=0.5)
    assert rig.vehicle.model.plant.pose == (0.0, -3.0, 0.0) and not rig.vehicle.model.armed
    assert rig.vehicle.counters["setpoints"] == 0


@pytest.mark.parametrize("vehicle, result", [
    ({"arm_forbidden_modes": [GUIDED]}, "FAILED"),
    ({"refuse_arm": True}, "FAILED"),
])
def test_arm_refusal_is_a_clear_fault_and_nothing_moves(rig_factory, vehicle, result):
    rig = rig_factory(vehicle=vehicle)
    fb = rig.arm()
    assert not fb.ready and "refused to arm" in fb.error and result in fb.error
    for _ in range(20):
        rig.step(v=1.0, w=0.5)
    assert rig.vehicle.model.plant.pose == (0.0, -3.0, 0.0)
    assert rig.vehicle.counters["setpoints"] == 0


def test_heartbeat_timeout_is_exact():
    port = free_udp_port()
    d = MavlinkRoverDriver(MavlinkTransportConfig(connection=f"udpin:127.0.0.1:{port}",
                                                  heartbeat_timeout=2.5))
    d.open()
    try:
        d.arm(10.0)
        assert d.poll(12.5).error is None and d.state == "wait_heartbeat"
        fb = d.poll(12.5001)
        assert "no heartbeat from vehicle 1/1" in fb.error and "2.5 s" in fb.error
        assert d.state == "fault"
        d.arm(13.0)  # latched until clear()
        assert d.poll(13.0).error == fb.error
        d.clear()
        assert d.poll(13.0).error is None and d.state == "idle"
    finally:
        d.close()


def test_link_loss_is_detected_exactly_at_the_link_timeout(rig_factory):
    rig = rig_factory(driver={"link_timeout": 1.5})
    assert rig.arm().ready
    last_hb = rig.driver._last_hb_rx
    rig.vehicle_alive = False
    assert rig.driver.poll(last_hb + 1.5).error is None
    fb = rig.driver.poll(last_hb + 1.5001)
    assert not fb.ready and "link lost" in fb.error
    rig.driver.send_velocity(1.0, 0.0, last_hb + 1.6)
    assert rig.vehicle.model.targets_accepted == 0


@pytest.mark.parametrize("change, text", [
    (lambda m, t: m.set_mode(HOLD, t), "left GUIDED unexpectedly: now in HOLD"),
    (lambda m, t: m.disarm(t), "disarmed unexpectedly"),
])
def test_unexpected_mode_change_or_disarm_is_a_fault(rig_factory, change, text):
    rig = rig_factory()
    assert rig.arm().ready
    change(rig.vehicle.model, rig.t)
    fb = rig.until(lambda fb: fb.error, max_s=2.0, v=0.2)
    assert text in fb.error and not fb.ready


# ------------------------------------------------------------------ scripted raw peer
@pytest.fixture
def peer_rig():
    port = free_udp_port()
    d = MavlinkRoverDriver(MavlinkTransportConfig(
        connection=f"udpin:127.0.0.1:{port}", ack_timeout=0.5, command_retries=2,
        link_timeout=5.0))
    d.open()
    p = Peer(port)
    yield d, p
    p.close()
    d.close()


@pytest.mark.parametrize("autopilot, vtype, text", [
    (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_GROUND_ROVER, "PX4 differential rovers ignore"),
    (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_QUADROTOR, "type QUADROTOR"),
])
def test_vehicles_other_than_ardupilot_rover_are_refused(peer_rig, autopilot, vtype, text):
    d, p = peer_rig
    d.arm(0.0)
    p.heartbeat(autopilot=autopilot, vtype=vtype)
    fb = d.poll(0.1)
    assert "unsupported vehicle" in fb.error and text in fb.error
    assert p.received("COMMAND_LONG") == []


def test_stream_requests_then_data_stream_fallback_when_unanswered(peer_rig):
    """SET_MESSAGE_INTERVAL (ATTITUDE 30, LOCAL_POSITION_NED 32) with retries; nobody
    answers, so REQUEST_DATA_STREAM for EXTRA1 and POSITION, then GUIDED."""
    d, p = peer_rig
    d.arm(0.0)
    p.heartbeat()
    d.poll(0.0)
    for k in range(1, 3):
        p.heartbeat()
        d.poll(0.5 * k)
    sent = p.received("COMMAND_LONG")
    assert [m.command for m in sent] == [mavlink.MAV_CMD_SET_MESSAGE_INTERVAL] * 3
    assert (sent[0].param1, sent[0].param2) == (30, 100000)
    assert [m.confirmation for m in sent] == [0, 1, 2]
    d.poll(1.5)
    streams = p.received("REQUEST_DATA_STREAM")
    assert sorted((m.req_stream_id, m.req_message_rate, m.start_stop) for m in streams) == [
        (mavlink.MAV_DATA_STREAM_POSITION, 10, 1), (mavlink.MAV_DATA_STREAM_EXTRA1, 10, 1)]
    assert d.state == "set_mode" and d.feedback().error is None
    assert d.feedback().extra["stream_method"] == ("REQUEST_DATA_STREAM 10 Hz "
                                                   "(SET_MESSAGE_INTERVAL unanswered)")


def test_streams_are_checked_before_ready(peer_rig):
    d, p = peer_rig
    d.arm(0.0)
    p.heartbeat()
    d.poll(0.0)
    p.accept_streams(d, 0.0)
    p.ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED)
    d.poll(0.1)
    p.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED)
    d.poll(0.2)
    p.heartbeat(mode=GUIDED, armed=True)
    d.poll(0.3)
    assert d.state == "confirm"           # GUIDED and armed, but no telemetry yet
    p.telemetry()
    assert d.poll(0.4).ready


def test_unanswered_command_is_resent_then_fails_clearly(peer_rig):
    d, p = peer_rig
    d.arm(0.0)
    p.heartbeat()
    d.poll(0.0)
    p.accept_streams(d, 0.0)
    for k in range(1, 8):  # heartbeats keep the link up; nobody acks
        p.heartbeat()
        d.poll(0.5 * k)
    sent = [m for m in p.received("COMMAND_LONG")
            if m.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert [m.command for m in sent] == [mavlink.MAV_CMD_DO_SET_MODE] * 3
    assert [m.confirmation for m in sent] == [0, 1, 2]
    assert (sent[0].param1, sent[0].param2) == (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    err = d.poll(4.0).error
    assert "no COMMAND_ACK accepting GUIDED" in err and "after 3 attempts" in err


def test_temporarily_rejected_is_retried_and_acks_for_others_are_ignored(peer_rig):
    d, p = peer_rig
    d.arm(0.0)
    p.heartbeat()
    d.poll(0.0)
    p.accept_streams(d, 0.0)
    p.telemetry()
    p.ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
    d.poll(0.1)
    assert d.state == "set_mode" and d.feedback().error is None
    p.received()
    d.poll(0.4)
    assert len(p.received("COMMAND_LONG")) == 1  # resent after half the ack timeout
    p.ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED, target=(99, 1))  # not ours
    d.poll(0.45)
    assert d.state == "set_mode"
    p.ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED)
    d.poll(0.5)
    assert d.state == "arming"
    p.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED)
    d.poll(0.6)
    assert d.state == "confirm"
    p.heartbeat(mode=GUIDED, armed=False)  # acknowledged, but the heartbeat disagrees
    fb = d.poll(0.7)
    assert "acknowledged arming but reports disarmed" in fb.error


def test_garbage_and_foreign_systems_are_ignored(peer_rig):
    d, p = peer_rig
    d.arm(0.0)
    p.sock.sendto(bytes(range(256)), p.dest)
    p.sock.sendto(b"\xfd\xff\x00\x00" + b"\x00" * 20, p.dest)  # truncated MAVLink 2 header
    stranger = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    p.heartbeat(autopilot=mavlink.MAV_AUTOPILOT_PX4, mav=stranger)  # would be refused
    gimbal = mavlink.MAVLink(None, srcSystem=1, srcComponent=154)
    p.heartbeat(mode=GUIDED, armed=True, mav=gimbal)
    fb = d.poll(0.1)
    assert fb.error is None and d.state == "wait_heartbeat"
    assert fb.extra["ignored_foreign"] == 2 and fb.extra["bad_data"] >= 1
    p.heartbeat()  # the real vehicle: the handshake proceeds
    d.poll(0.2)
    assert d.state == "streams"
    assert len(p.received("COMMAND_LONG")) == 1


def test_odometry_feeds_v_and_w(peer_rig):
    d, p = peer_rig
    p.heartbeat()
    p.send(p.mav.odometry_encode(0, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                                 1, 2, 0, [1, 0, 0, 0], 0.4, 0.0, 0.0, 0.0, 0.0, -0.25,
                                 [math.nan] * 21, [math.nan] * 21))
    fb = d.poll(1.0)
    assert fb.v == pytest.approx(0.4) and fb.w == pytest.approx(0.25) and fb.last_rx == 1.0


def test_notify_sends_statustext_in_chunks(peer_rig):
    d, p = peer_rig
    p.heartbeat()
    d.poll(0.0)
    p.received()
    d.notify("tt1d: phase align")
    long = "tt1d: " + "x" * 70
    d.notify(long, severity=mavlink.MAV_SEVERITY_WARNING)
    msgs = p.received("STATUSTEXT")
    assert msgs[0].text == "tt1d: phase align" and msgs[0].severity == mavlink.MAV_SEVERITY_INFO
    assert [m.chunk_seq for m in msgs[1:]] == [0, 1] and msgs[1].id == msgs[2].id != 0
    assert msgs[1].text + msgs[2].text == long


# ------------------------------------------------------------------ signing
def test_signing_on_both_sides_works(rig_factory):
    rig = rig_factory(vehicle={"signing_key": KEY_A}, driver={"signing_key": KEY_A})
    assert rig.arm().ready
    for _ in range(10):
        rig.step(v=0.2)
    rig.step()  # the vehicle reads the last setpoint
    assert rig.vehicle.model.targets_accepted == 10


def test_mismatched_signing_key_is_refused_and_nothing_moves(rig_factory):
    rig = rig_factory(vehicle={"signing_key": KEY_B}, driver={"signing_key": KEY_A})
    fb = rig.arm()
    assert "no heartbeat" in fb.error and "signing key" in fb.error
    assert not rig.vehicle.model.armed and rig.vehicle.counters["commands"] == 0


def test_signed_vehicle_refuses_an_unsigned_controller(rig_factory):
    rig = rig_factory(vehicle={"signing_key": KEY_B})
    fb = rig.arm()
    assert "no COMMAND_ACK accepting GUIDED" in fb.error
    assert rig.vehicle.model.mode == 0 and rig.vehicle.counters["commands"] == 0


# ------------------------------------------------------------------ recording
def test_tlog_is_readable_by_pymavlink_and_mavlogdump(rig_factory, tmp_path):
    path = tmp_path / "run.tlog"
    rig = rig_factory(tlog=str(path))
    assert rig.arm().ready
    for _ in range(25):
        rig.step(v=0.2, w=0.1)
    rig.driver.notify("tt1d: phase position")
    rig.close()
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(path))
    msgs = []
    while (m := log.recv_match()) is not None:
        msgs.append(m)
    types = [m.get_type() for m in msgs]
    setpoints = [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert len(setpoints) == 26  # 25 commands and the zero sent by stop()
    assert (setpoints[0].vx, setpoints[0].yaw_rate) == pytest.approx((0.2, -0.1))
    assert (setpoints[-1].vx, setpoints[-1].yaw_rate) == (0.0, 0.0)
    assert all(b._timestamp >= a._timestamp for a, b in zip(msgs, msgs[1:], strict=False))
    for t in ("HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "ATTITUDE", "STATUSTEXT"):
        assert t in types
    tool = shutil.which("mavlogdump.py")
    if tool is None:
        pytest.skip("mavlogdump.py is not installed")
    out = subprocess.run([sys.executable, tool, "--types", "SET_POSITION_TARGET_LOCAL_NED",
                          str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert out.stdout.count("SET_POSITION_TARGET_LOCAL_NED") == 26
