"""The MAVLink path across processes on loopback: the simulated ArduPilot Rover
(`python -m hil_sim.mavlink_vehicle`) and the driver (in this process or as
`tests/mavlink_drive.py`), optionally routed through MAVProxy.

Every wait is bounded; every process is killed in teardown. Times asserted here are
the behaviour under test (link-loss detection, GUIDED timeout), with generous slack
for a loaded machine; speed goals live in bench/mavlink_path.py.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from drivers.config import MavlinkTransportConfig
from drivers.mavlink_protocol import TYPE_MASK_VELOCITY_YAW_RATE, ensure_mavlink2
from drivers.mavlink_rover import MavlinkRoverDriver
from hil_sim.events import parse_event

pytestmark = pytest.mark.hil
mavlink = ensure_mavlink2()
ROOT = Path(__file__).resolve().parents[1]
KEY_A = "0123456789abcdef" * 4
KEY_B = "fedcba9876543210" * 4
POSE = ("0.5", "-3.0", "10.0")  # x m, z m, phi deg


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A child process printing JSON lines, read by a thread into a queue."""

    def __init__(self, args: list[str], cwd: Path = ROOT):
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen(args, cwd=cwd, env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True)
        self.lines: list = []
        self.q: queue.Queue = queue.Queue()
        self.t = threading.Thread(target=self._read, daemon=True)
        self.t.start()

    def _read(self):
        for line in self.p.stdout:
            item = parse_event(line)
            if item is None:
                item = {"raw": line.rstrip()}
            self.lines.append(item)
            self.q.put(item)

    def wait_for(self, pred, timeout: float):
        """First new line satisfying pred within timeout s (AssertionError otherwise)."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no matching line within {timeout} s; last lines: "
                                     f"{self.lines[-5:]}")
            try:
                item = self.q.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            if pred(item):
                return item

    def events(self, name: str) -> list[dict]:
        return [x for x in self.lines if x.get("event") == name]

    def finish(self, timeout: float) -> int:
        try:
            rc = self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"process did not finish within {timeout} s") from None
        self.t.join(timeout=5)
        return rc

    def terminate(self, timeout: float = 5.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        return self.finish(timeout)

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.p.wait(timeout=5)


@pytest.fixture
def procs():
    started: list[Proc] = []

    def start(*args: str) -> Proc:
        started.append(Proc([sys.executable, *args]))
        return started[-1]

    yield start
    for pr in started:
        pr.kill()


def vehicle(start, conn: str, *extra: str) -> Proc:
    v = start("-m", "hil_sim.mavlink_vehicle", "--connection", conn, "--heartbeat-rate", "4",
              "--status-rate", "20", "--duration", "60", "--pose", *POSE, *extra)
    v.wait_for(lambda x: x.get("event") == "ready", 20)
    return v


def controller(start, conn: str, *extra: str) -> Proc:
    return start(str(ROOT / "tests" / "mavlink_drive.py"), "--connection", conn,
                 "--ack-timeout", "0.5", "--heartbeat-timeout", "5", *extra)


def final_status(v: Proc) -> dict:
    assert v.terminate() == 0
    return v.events("exit")[-1]


def test_handshake_motion_mapping_statustext_and_tlog(procs, tmp_path):
    port = free_udp_port()
    vlog, dlog = tmp_path / "vehicle.tlog", tmp_path / "controller.tlog"
    v = vehicle(procs, f"udpout:127.0.0.1:{port}", "--record-mavlink", str(vlog))
    c = controller(procs, f"udpin:127.0.0.1:{port}", "--v", "0.4", "--w", "0.3",
                   "--duration", "1.5", "--notify", "tt1d: phase align",
                   "--record-mavlink", str(dlog))
    assert c.finish(30) == 0, c.lines
    assert [e["state"] for e in c.events("state")][-1] == "ready"
    end = final_status(v)
    assert end["mode"] == "HOLD" and end["armed"]  # stop() asked for HOLD
    x, z, phi = end["pose"]
    # w = +0.3 rad/s for ~1.5 s: counter-clockwise, heading up, nose swung towards -x
    assert phi - math.radians(10.0) == pytest.approx(0.45, abs=0.1)
    assert x < 0.5 and z > -3.0
    # two SET_MESSAGE_INTERVAL (ATTITUDE, LOCAL_POSITION_NED), mode, arm, HOLD
    assert end["targets_accepted"] >= 60 and end["commands"] == 5
    acks = [(e["command"], e["result"]) for e in v.events("ack")]
    assert acks[:2] == [(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED)] * 2
    assert any(e["text"] == "tt1d: phase align" for e in v.events("statustext"))
    from pymavlink import mavutil
    for path in (vlog, dlog):
        log = mavutil.mavlink_connection(str(path))
        seen = {}
        while (m := log.recv_match()) is not None:
            seen[m.get_type()] = m
        sp = seen["SET_POSITION_TARGET_LOCAL_NED"]
        assert sp.coordinate_frame == mavlink.MAV_FRAME_BODY_NED
        assert sp.type_mask == TYPE_MASK_VELOCITY_YAW_RATE
        assert {"HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "STATUSTEXT"} <= set(seen)
    assert seen["ATTITUDE"].get_srcSystem() == 1


@pytest.mark.parametrize("vehicle_args, text", [
    (("--refuse-mode", "GUIDED"), "refused GUIDED"),
    (("--refuse-arm",), "refused to arm"),
    (("--forbid-arm-in", "GUIDED"), "refused to arm"),
])
def test_refusal_is_a_clear_fault_and_no_motion(procs, vehicle_args, text):
    port = free_udp_port()
    v = vehicle(procs, f"udpout:127.0.0.1:{port}", *vehicle_args)
    c = controller(procs, f"udpin:127.0.0.1:{port}", "--v", "1.0", "--w", "0.5")
    assert c.finish(30) == 1
    fault = c.events("fault")[-1]["error"]
    assert text in fault and ("DENIED" in fault or "FAILED" in fault)
    end = final_status(v)
    assert end["pose"] == pytest.approx([0.5, -3.0, math.radians(10.0)], abs=1e-12)
    assert not end["armed"] and end["targets_accepted"] == 0


def test_vehicle_killed_mid_run_is_detected_within_the_link_timeout(procs):
    port = free_udp_port()
    v = vehicle(procs, f"udpout:127.0.0.1:{port}")
    link_timeout = 1.0
    d = MavlinkRoverDriver(MavlinkTransportConfig(connection=f"udpin:127.0.0.1:{port}",
                                                  link_timeout=link_timeout, ack_timeout=0.5))
    d.open()
    try:
        end = time.monotonic() + 20
        while not d.poll(time.monotonic()).ready:
            assert time.monotonic() < end, d.feedback().error
            d.arm(time.monotonic())
            time.sleep(0.01)
        for _ in range(25):
            d.send_velocity(0.3, 0.0, time.monotonic())
            assert d.poll(time.monotonic()).error is None
            time.sleep(0.02)
        v.kill()
        t_kill = time.monotonic()
        while (fb := d.poll(time.monotonic())).error is None:
            assert time.monotonic() - t_kill < link_timeout + 3.0, "link loss not detected"
            d.send_velocity(0.3, 0.0, time.monotonic())
            time.sleep(0.02)
        delay = time.monotonic() - t_kill
        assert "link lost" in fb.error and not fb.ready
        # heartbeats every 0.25 s: detected between link_timeout - 0.25 s and link_timeout
        # (+ scheduling slack)
        assert link_timeout - 0.3 <= delay <= link_timeout + 0.5
    finally:
        d.stop()
        d.close()


def test_controller_killed_the_vehicle_stops_within_its_guided_timeout(procs):
    port = free_udp_port()
    guided_timeout = 1.0
    v = vehicle(procs, f"udpout:127.0.0.1:{port}", "--guided-timeout", str(guided_timeout))
    c = controller(procs, f"udpin:127.0.0.1:{port}", "--v", "0.5", "--duration", "30")
    v.wait_for(lambda x: x.get("guided_active") and x.get("v", 0) > 0.4, 20)
    c.kill()
    t_kill = time.monotonic()
    stopped = v.wait_for(lambda x: "guided_active" in x and not x["guided_active"], 10)
    assert stopped["v"] == 0.0 and stopped["mode"] == "GUIDED"  # nobody asked for HOLD
    # the vehicle's status clock is the same system monotonic clock
    assert stopped["t"] - t_kill <= guided_timeout + 0.3
    later = v.wait_for(lambda x: "pose" in x and x["t"] > stopped["t"] + 0.3, 5)
    assert later["pose"] == stopped["pose"]


def test_garbage_and_foreign_systems_on_the_wire_are_ignored(procs):
    """Vehicle listens (udpin), driver sends (udpout); a stranger sprays both."""
    port = free_udp_port()
    v = vehicle(procs, f"udpin:127.0.0.1:{port}")
    d = MavlinkRoverDriver(MavlinkTransportConfig(connection=f"udpout:127.0.0.1:{port}",
                                                  ack_timeout=0.5))
    d.open()
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        d.poll(time.monotonic())  # our heartbeat: the vehicle learns our address
        driver_addr = ("127.0.0.1", d.connection.port.getsockname()[1])
        vehicle_addr = ("127.0.0.1", port)
        mav42 = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        spoof = [
            mav42.heartbeat_encode(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_PX4,
                                   0, 0, 0).pack(mav42),
            mav42.command_ack_encode(mavlink.MAV_CMD_DO_SET_MODE,
                                     mavlink.MAV_RESULT_DENIED, 0, 0, 1, 191).pack(mav42),
        ]
        to_vehicle = [
            mav42.command_long_encode(42, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                      1, 0, 0, 0, 0, 0, 0).pack(mav42),
            mav42.set_position_target_local_ned_encode(
                0, 7, 1, mavlink.MAV_FRAME_BODY_NED, TYPE_MASK_VELOCITY_YAW_RATE,
                0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 1.0).pack(mav42),
        ]

        def spray():
            for addr in (driver_addr, vehicle_addr):
                stranger.sendto(bytes(range(256)), addr)
                stranger.sendto(b"\xfe\xff" + os.urandom(40), addr)
                stranger.sendto(b"\xfd\x10\x00\x00\x05\x2a\x01\x4c\x00\x00" + os.urandom(8), addr)
            for pkt in spoof:
                stranger.sendto(pkt, driver_addr)
            for pkt in to_vehicle:
                stranger.sendto(pkt, vehicle_addr)

        end = time.monotonic() + 20
        k = 0
        while not (fb := d.poll(time.monotonic())).ready:
            assert fb.error is None, fb.error
            assert time.monotonic() < end
            if k % 5 == 0:
                spray()
            d.arm(time.monotonic())
            k += 1
            time.sleep(0.01)
        for k in range(50):
            if k % 5 == 0:
                spray()
            d.send_velocity(0.4, 0.0, time.monotonic())
            assert d.poll(time.monotonic()).error is None
            time.sleep(0.02)
        fb = d.poll(time.monotonic())
        # parsed and ignored before the vehicle's first heartbeat pins the link, dropped
        # unparsed from the stranger's address after it (the sprays while ready)
        assert fb.extra["foreign_address"] > 0
    finally:
        d.stop()
        d.close()
        stranger.close()
    v.wait_for(lambda x: x.get("mode") == "HOLD" and x.get("v") == 0.0, 5)
    end = final_status(v)
    assert end["bad_data"] > 0 and end["ignored_foreign"] > 0
    x, z, phi = end["pose"]
    assert phi == pytest.approx(math.radians(10.0), abs=1e-9)  # the stranger's yaw rate: ignored
    assert end["v"] == 0.0 and end["targets_accepted"] >= 40


def test_signing_both_sides_and_mismatched_keys(procs):
    p1, p2, p3 = free_udp_port(), free_udp_port(), free_udp_port()
    v_ok = vehicle(procs, f"udpout:127.0.0.1:{p1}", "--signing-key", KEY_A)
    v_bad = vehicle(procs, f"udpout:127.0.0.1:{p2}", "--signing-key", KEY_B)
    v_signed = vehicle(procs, f"udpout:127.0.0.1:{p3}", "--signing-key", KEY_B)
    c_ok = controller(procs, f"udpin:127.0.0.1:{p1}", "--signing-key", KEY_A, "--v", "0.3",
                      "--duration", "0.5")
    c_bad = controller(procs, f"udpin:127.0.0.1:{p2}", "--signing-key", KEY_A,
                       "--heartbeat-timeout", "2")
    c_unsigned = controller(procs, f"udpin:127.0.0.1:{p3}", "--v", "0.3")
    assert c_ok.finish(30) == 0, c_ok.lines
    assert c_bad.finish(30) == 1 and "signing key" in c_bad.events("fault")[-1]["error"]
    assert c_unsigned.finish(30) == 1
    assert "no COMMAND_ACK" in c_unsigned.events("fault")[-1]["error"]
    ok = final_status(v_ok)
    assert ok["targets_accepted"] > 10 and ok["armed"]
    for v in (v_bad, v_signed):
        end = final_status(v)
        assert end["commands"] == 0 and not end["armed"] and end["setpoints"] == 0
        assert end["pose"] == pytest.approx([0.5, -3.0, math.radians(10.0)], abs=1e-12)


def test_through_mavproxy(procs, tmp_path):
    from firmware_py.app.hil.mavproxy import mavproxy_args, mavproxy_command

    # the module with this interpreter: the mavproxy.py on PATH may be a pyenv shell shim
    command = mavproxy_command()
    if command is None:
        pytest.skip("MAVProxy is not installed (.ci/run: pip install --no-deps mavproxy)")
    master, out = free_udp_port(), free_udp_port()
    mp = Proc(mavproxy_args(command, master_port=master, out_port=out, state_dir=tmp_path),
              cwd=tmp_path)
    try:
        time.sleep(1.0)
        if mp.p.poll() is not None:
            pytest.skip(f"MAVProxy cannot run here: {mp.lines[-3:]}")
        v = vehicle(procs, f"udpout:127.0.0.1:{master}")
        c = controller(procs, f"udpin:127.0.0.1:{out}", "--v", "0.4", "--w", "-0.2",
                       "--duration", "1.5", "--notify", "tt1d via MAVProxy")
        assert c.finish(40) == 0, (c.lines, mp.lines[-10:])
        end = final_status(v)
        assert end["mode"] == "HOLD" and end["armed"] and end["targets_accepted"] > 40
        # w = -0.2 rad/s for ~1.5 s: clockwise seen from above, phi decreases
        assert end["pose"][2] - math.radians(10.0) == pytest.approx(-0.3, abs=0.08)
        assert any(e["text"] == "tt1d via MAVProxy" for e in v.events("statustext"))
        assert (tmp_path / "mav.tlog").stat().st_size > 0
    finally:
        mp.kill()
