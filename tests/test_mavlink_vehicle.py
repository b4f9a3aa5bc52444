"""The simulated ArduPilot Rover: the pure `RoverModel` (exact, injected times) and the
endpoint's message handling in one process (loopback UDP, bounded waits)."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from pydantic import ValidationError

from drivers.mavlink_protocol import ROVER_MODES, TYPE_MASK_VELOCITY_YAW_RATE, ensure_mavlink2
from hil_sim.config import PlantConfig
from hil_sim.mavlink_vehicle import MavlinkVehicle, MavlinkVehicleConfig, RoverModel
from hil_sim.plant import arc_step

mavlink = ensure_mavlink2()
GUIDED, HOLD, MANUAL = ROVER_MODES["GUIDED"], ROVER_MODES["HOLD"], ROVER_MODES["MANUAL"]
BODY = mavlink.MAV_FRAME_BODY_NED
ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
POSE0 = (1.0, -4.0, 0.3)


def model(**kw) -> RoverModel:
    kw.setdefault("initial_pose", POSE0)
    kw.setdefault("plant", PlantConfig())  # unlimited: exact comparisons with arc_step
    return RoverModel(MavlinkVehicleConfig(**kw), t0=10.0)


def guided_armed(m: RoverModel, t: float = 10.0) -> RoverModel:
    assert m.command_long(mavlink.MAV_CMD_DO_SET_MODE,
                          (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, 0, 0, 0, 0, 0),
                          t) == ACCEPTED
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert m.command_long(arm, (1, 0, 0, 0, 0, 0, 0), t) == ACCEPTED
    return m


# ------------------------------------------------------------------ pure model
def test_starts_disarmed_in_initial_mode_and_ignores_targets():
    m = model()
    assert (m.mode, m.armed) == (MANUAL, False)
    assert not m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, 0.2, 10.0)
    m.advance(20.0)
    assert m.plant.pose == POSE0
    assert m.targets_ignored == 1


def test_targets_ignored_when_armed_but_not_guided_and_when_guided_but_disarmed():
    m = model()
    assert m.arm(10.0) == ACCEPTED  # MANUAL allows arming
    assert not m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, 0.0, 10.0)
    m2 = model()
    assert m2.set_mode(GUIDED, 10.0) == ACCEPTED
    assert not m2.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, 0.0, 10.0)
    m.advance(12.0)
    m2.advance(12.0)
    assert m.plant.pose == POSE0 and m2.plant.pose == POSE0


def test_guided_target_moves_the_plant_exactly():
    m = guided_armed(model())
    assert m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 0.5, 0.0, 0.2, 10.0)
    m.advance(12.0)
    # yaw rate +0.2 rad/s (NED, clockwise) is w = -0.2 in the paper's frame
    expect = arc_step(POSE0, 0.5, -0.2, 2.0)
    assert m.plant.pose == pytest.approx(expect, abs=1e-12)
    assert m.commanded(11.0) == (0.5, -0.2)


def test_guided_timeout_stops_the_rover_exactly_at_the_timeout():
    m = guided_armed(model(guided_timeout=3.0))
    m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, -0.1, 10.0)
    m.advance(11.0)
    assert m.guided_active
    m.advance(17.0)  # 7 s after the last target, 3 s timeout
    assert not m.guided_active
    assert m.plant.pose == pytest.approx(arc_step(POSE0, 1.0, 0.1, 3.0), abs=1e-12)
    assert m.plant.v == 0.0 and m.commanded(17.0) == (0.0, 0.0)


def test_new_targets_keep_the_rover_going_past_the_timeout():
    m = guided_armed(model(guided_timeout=1.0))
    for k in range(10):
        m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, 0.0, 10.0 + 0.5 * k)
    m.advance(15.0)
    # last target at 14.5 s, timeout 1 s: moving until 15.0 s, 5 m along the heading
    assert m.plant.pose == pytest.approx(arc_step(POSE0, 1.0, 0.0, 5.0), abs=1e-9)


def test_reverse_speed_takes_the_sign_of_vx():
    m = guided_armed(model())
    m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, -0.3, 0.4, 0.0, 10.0)
    assert m.speed == pytest.approx(-0.5)


@pytest.mark.parametrize("mask", [
    TYPE_MASK_VELOCITY_YAW_RATE & ~mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE,   # accel used
    TYPE_MASK_VELOCITY_YAW_RATE & ~mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE,    # position used
    TYPE_MASK_VELOCITY_YAW_RATE | mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE,    # no velocity
    TYPE_MASK_VELOCITY_YAW_RATE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
    TYPE_MASK_VELOCITY_YAW_RATE & ~mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE,  # heading
])
def test_other_type_masks_are_not_obeyed(mask):
    m = guided_armed(model())
    assert not m.set_position_target(BODY, mask, 1.0, 0.0, 0.1, 10.0)
    m.advance(11.0)
    assert m.plant.pose == POSE0


def test_garbage_targets_and_frames_are_ignored():
    m = guided_armed(model())
    assert not m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, math.nan, 0.0, 0.0, 10.0)
    assert not m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, math.inf, 10.0)
    assert not m.set_position_target(mavlink.MAV_FRAME_GLOBAL, TYPE_MASK_VELOCITY_YAW_RATE,
                                     1.0, 0.0, 0.0, 10.0)
    m.advance(12.0)
    assert m.plant.pose == POSE0


def test_mode_change_and_disarm_clear_the_target():
    m = guided_armed(model())
    m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, 0.0, 10.0)
    assert m.set_mode(HOLD, 11.0) == ACCEPTED
    m.advance(13.0)
    assert m.plant.pose == pytest.approx(arc_step(POSE0, 1.0, 0.0, 1.0), abs=1e-12)
    m = guided_armed(model())
    m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, 0.0, 10.0)
    assert m.disarm(10.5) == ACCEPTED
    m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, 0.0, 10.6)
    m.advance(13.0)
    assert m.plant.pose == pytest.approx(arc_step(POSE0, 1.0, 0.0, 0.5), abs=1e-12)


def test_command_results():
    m = model(arm_forbidden_modes=[HOLD], refuse_modes=[ROVER_MODES["AUTO"]])
    cmd = mavlink.MAV_CMD_DO_SET_MODE
    flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert m.command_long(cmd, (flag, ROVER_MODES["AUTO"], 0, 0, 0, 0, 0), 10) == DENIED
    assert m.command_long(cmd, (flag, 42, 0, 0, 0, 0, 0), 10) == mavlink.MAV_RESULT_UNSUPPORTED
    assert m.command_long(cmd, (0, GUIDED, 0, 0, 0, 0, 0), 10) == mavlink.MAV_RESULT_UNSUPPORTED
    assert m.command_long(cmd, (flag, math.nan, 0, 0, 0, 0, 0), 10) == ACCEPTED  # NaN -> 0
    assert m.mode == MANUAL
    assert m.command_long(cmd, (flag, HOLD, 0, 0, 0, 0, 0), 10) == ACCEPTED
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert m.command_long(arm, (1, 0, 0, 0, 0, 0, 0), 10) == DENIED  # arming forbidden in HOLD
    assert m.command_long(arm, (0.5, 0, 0, 0, 0, 0, 0), 10) == DENIED
    assert not m.armed
    takeoff = mavlink.MAV_CMD_NAV_TAKEOFF
    assert m.command_long(takeoff, (0,) * 7, 10) == mavlink.MAV_RESULT_UNSUPPORTED
    m2 = model(refuse_arm=True)
    assert m2.command_long(arm, (1, 0, 0, 0, 0, 0, 0), 10) == mavlink.MAV_RESULT_FAILED
    assert not m2.armed


def test_heartbeat_and_streams_in_ned():
    m = guided_armed(model(initial_pose=(2.0, -3.0, 0.25)))
    base, custom, status = m.heartbeat_fields()
    assert custom == GUIDED and status == mavlink.MAV_STATE_ACTIVE
    assert base & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, 0.4, 10.0)
    m.advance(10.5)
    x, z, phi = m.plant.pose
    yaw, yaw_rate = m.attitude()
    assert yaw == pytest.approx(-phi) and yaw_rate == pytest.approx(0.4)
    n, e, vn, ve = m.local_position()
    assert (n, e) == (z, x)
    # NED velocity equals the paper-frame velocity (x' = -v sin phi, z' = v cos phi)
    assert vn == pytest.approx(math.cos(phi)) and ve == pytest.approx(-math.sin(phi))


def test_time_going_backwards_or_nan_is_ignored():
    m = guided_armed(model())
    m.set_position_target(BODY, TYPE_MASK_VELOCITY_YAW_RATE, 1.0, 0.0, 0.0, 10.0)
    m.advance(11.0)
    pose = m.plant.pose
    m.advance(10.5)
    m.advance(math.nan)
    assert m.plant.pose == pose and m.t == 11.0


@pytest.mark.parametrize("bad", [
    {"connection": "carrier-pigeon"}, {"connection": "udpin:127.0.0.1:99999"},
    {"guided_timeout": 0.0}, {"signing_key": "abc"}, {"initial_pose": (0.0, math.nan, 0.0)},
    {"heartbeat_rate": -1.0}, {"unknown_field": 1},
])
def test_bad_vehicle_config_is_refused(bad):
    with pytest.raises(ValidationError):
        MavlinkVehicleConfig(**bad)


# ------------------------------------------------------------------ endpoint, one process
def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RawPeer:
    """A bare UDP socket speaking MAVLink 2 as system `sysid`."""

    def __init__(self, dest, sysid=255, compid=190):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.0)
        self.dest = dest
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink.MAVLink(None)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.dest)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def recv_all(self) -> list:
        out = []
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return out
            out += [m for m in self.rx.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def endpoint():
    port = free_udp_port()
    t = [50.0]
    events = []
    v = MavlinkVehicle(MavlinkVehicleConfig(connection=f"udpin:127.0.0.1:{port}",
                                            heartbeat_rate=1.0, attitude_rate=10.0,
                                            position_rate=5.0),
                       clock=lambda: t[0], events=events.append)
    v.open()
    peer = RawPeer(("127.0.0.1", port))
    yield v, peer, t, events
    peer.close()
    v.close()


def spin(v, t, seconds, dt=0.01):
    for _ in range(int(round(seconds / dt))):
        v.spin_once(t[0])
        t[0] += dt


def test_endpoint_acks_commands_to_the_sender_and_streams(endpoint):
    v, peer, t, events = endpoint
    peer.send(peer.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                           mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED,
                                           0, 0, 0, 0, 0))
    spin(v, t, 1.0)
    msgs = peer.recv_all()
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].result == ACCEPTED
    assert (acks[0].target_system, acks[0].target_component) == (255, 190)
    types = [m.get_type() for m in msgs]
    assert types.count("ATTITUDE") == pytest.approx(10, abs=1)
    assert types.count("LOCAL_POSITION_NED") == pytest.approx(5, abs=1)
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert hb and hb[-1].type == mavlink.MAV_TYPE_GROUND_ROVER
    assert hb[-1].autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb[-1].custom_mode == GUIDED
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in msgs)
    assert events and events[0]["event"] == "ack"


def test_endpoint_ignores_garbage_and_other_systems_commands(endpoint):
    v, peer, t, events = endpoint
    peer.send_raw(b"\xfd\x09garbage that is not mavlink\xfe\x00\x00")
    peer.send_raw(bytes(range(256)))
    for target in (42, 1):
        comp = 1 if target == 42 else 77
        peer.send(peer.mav.command_long_encode(target, comp, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               GUIDED, 0, 0, 0, 0, 0))
        peer.send(peer.mav.set_position_target_local_ned_encode(
            0, target, comp, BODY, TYPE_MASK_VELOCITY_YAW_RATE, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0))
    spin(v, t, 0.2)
    assert v.model.mode == MANUAL
    assert v.counters["ignored_foreign"] == 4
    assert v.counters["bad_data"] > 0
    assert not [m for m in peer.recv_all() if m.get_type() == "COMMAND_ACK"]
    # still healthy: a well-addressed command works
    peer.send(peer.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                           1, 0, 0, 0, 0, 0, 0))
    spin(v, t, 0.05)
    assert v.model.armed


def test_signed_vehicle_drops_unsigned_and_wrongly_signed_commands():
    port = free_udp_port()
    key = bytes(range(32))
    t = [5.0]
    v = MavlinkVehicle(MavlinkVehicleConfig(connection=f"udpin:127.0.0.1:{port}",
                                            signing_key=key.hex()), clock=lambda: t[0])
    v.open()
    peer = RawPeer(("127.0.0.1", port))
    try:
        arm = peer.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                           1, 0, 0, 0, 0, 0, 0)
        peer.send(arm)  # unsigned
        peer.mav.signing.secret_key = bytes(32)  # wrong key
        peer.mav.signing.sign_outgoing = True
        peer.mav.signing.link_id = 3
        peer.mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)  # 10 us units
        peer.send(peer.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                               1, 0, 0, 0, 0, 0, 0))
        spin(v, t, 0.1)
        assert not v.model.armed and v.counters["commands"] == 0
        peer.mav.signing.secret_key = key  # the right key
        peer.send(peer.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                               1, 0, 0, 0, 0, 0, 0))
        spin(v, t, 0.1)
        assert v.model.armed and v.counters["commands"] == 1
    finally:
        peer.close()
        v.close()


def test_endpoint_publishes_bearing_frames_of_the_true_pose():
    from drivers.bearing_udp import BearingUdpSender, BearingUdpSource
    from drivers.config import BearingUdpConfig
    from firmware_py.core.tensor import bearings_of_points
    from hil_sim.mavlink_vehicle import simulated_scene

    sensor, target = simulated_scene(seed=4)
    assert len(target) == len(sensor.world)
    source = BearingUdpSource(BearingUdpConfig(port=0), clock=lambda: 123.0)
    sender = BearingUdpSender("127.0.0.1", source.port)
    t = [7.0]
    v = MavlinkVehicle(MavlinkVehicleConfig(connection=f"udpin:127.0.0.1:{free_udp_port()}",
                                            initial_pose=(1.0, -9.0, 0.2)),
                       clock=lambda: t[0], sensor=sensor, bearing_out=sender, bearing_rate=50.0)
    v.open()
    try:
        spin(v, t, 0.1)
        frame = source.poll()
        assert frame is not None and source.counters["frames"] >= 4
        expect = bearings_of_points((1.0, -9.0, 0.2), sensor.world.points)
        assert frame.bearings == pytest.approx(np.angle(np.exp(1j * expect)))
        assert frame.stamp == 123.0  # stamped on the receiver's clock
    finally:
        v.close()
        sender.close()
        source.close()
