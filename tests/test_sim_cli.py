"""`tt1d sim`: the HIL simulator alone in the foreground (both transports), its ready
line, SIGTERM / SIGINT -> exit 0, bad flags -> exit 2, and the command line it shares
with `tt1d hil` (`firmware_py.app.hil.simulator_command`). Loopback only; every wait
is bounded."""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import time

import pytest

from drivers.mavlink_protocol import ensure_mavlink2
from firmware_py.app import sim

mavlink = ensure_mavlink2()


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse(*argv: str):
    parser = argparse.ArgumentParser()
    sim.register(parser.add_subparsers())
    return parser.parse_args(["sim", *argv])


class Sim:
    """`python -m firmware_py.app.cli sim ...` with its stdout lines read as they come."""

    def __init__(self, *argv: str):
        self.p = subprocess.Popen([sys.executable, "-m", "firmware_py.app.cli", "sim", *argv],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def ready_line(self, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        import selectors
        sel = selectors.DefaultSelector()
        sel.register(self.p.stdout, selectors.EVENT_READ)
        while time.monotonic() < deadline:
            if sel.select(timeout=0.2):
                line = self.p.stdout.readline()
                if line:
                    return line.strip()
                break
        raise AssertionError(f"no ready line (exit code {self.p.poll()}): "
                             f"{self.p.stderr.read() if self.p.poll() is not None else ''}")

    def stop(self, sig=signal.SIGTERM, timeout: float = 20.0) -> int:
        self.p.send_signal(sig)
        try:
            return self.p.wait(timeout)
        finally:
            self.kill()

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(5)


@pytest.fixture
def sims():
    started: list[Sim] = []

    def start(*argv: str) -> Sim:
        started.append(Sim(*argv))
        return started[-1]

    yield start
    for s in started:
        s.kill()


# ----------------------------------------------------------------------------- pure
def test_sim_and_hil_build_the_simulator_through_the_same_command(tmp_path):
    """The defaults: socketcand on 127.0.0.1:29536; the vehicle on udpout:14550 until a
    signal; the scenario flags reach the scenario both simulators read."""
    args = parse("--initial=0.5,-1.2,15", "--seed", "7", "--noise-deg", "0.3")
    sc = sim.build_scenario(args)
    cmd = sim.command_line(args, sc, tmp_path)
    assert cmd[0] == "hil_sim.can_node" and "--serve" in cmd
    assert cmd[cmd.index("--port") + 1] == "29536" and "--duration" not in cmd
    assert sc.initial == (0.5, -1.2, 15.0) and sc.seed == 7 and sc.sensor.noise_deg == 0.3
    args = parse("--transport", "mavlink", "--bearings-to", "127.0.0.1:40100",
                 "--home", "47.1,8.5,400")
    sc = sim.build_scenario(args)
    cmd = sim.command_line(args, sc, tmp_path)
    assert cmd[:3] == ["hil_sim.mavlink_vehicle", "--connection", "udpout:127.0.0.1:14550"]
    assert cmd[cmd.index("--bearings-out") + 1] == "127.0.0.1:40100"
    assert float(cmd[cmd.index("--duration") + 1]) == sim.FOREVER
    assert cmd[-2:] == ["--home", "47.1,8.5,400"]


@pytest.mark.parametrize("argv, why", [
    (["--transport", "can", "--connection", "udpout:127.0.0.1:9"], "MAVLink flags"),
    (["--transport", "mavlink", "--port", "5"], "socketcand port"),
])
def test_inconsistent_flags_are_usage_errors(argv, why, tmp_path):
    """(A value out of its key's range, ``--time-scale 1000``, is refused by argparse:
    tests/test_scenario_flags.py.)"""
    from firmware_py.app.usage import UsageError
    args = parse(*argv)
    with pytest.raises(UsageError, match=why):
        sim.command_line(args, sim.build_scenario(args), tmp_path)


def test_flags_inconsistent_with_the_scenario_file_are_usage_errors(tmp_path):
    from firmware_py.app.usage import UsageError
    scenario = tmp_path / "rendered.yaml"
    scenario.write_text("camera: rendered\ntime_scale: 2\n")
    with pytest.raises(UsageError, match="camera: rendered runs at time_scale <= 2"):
        sim.build_scenario(parse("--scenario", str(scenario), "--time-scale", "5"))
    with pytest.raises(UsageError, match="MAVLink faults"):
        (tmp_path / "refuse.yaml").write_text("transport: mavlink\ninject: {refuse_arm: true}\n")
        sim.build_scenario(parse("--scenario", str(tmp_path / "refuse.yaml"),
                                 "--transport", "can"))


# ----------------------------------------------------------------------------- processes
@pytest.mark.hil
def test_sim_can_serves_socketcand_with_odrive_heartbeats_until_sigterm(sims):
    import can

    port = free_port(socket.SOCK_STREAM)
    s = sims("--transport", "can", "--port", str(port))
    line = s.ready_line()
    assert line.startswith(f"tt1d sim can: ODrive CANSimple node, socketcand on 127.0.0.1:{port}")
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
    try:
        ids, deadline = set(), time.monotonic() + 10.0
        while time.monotonic() < deadline and len(ids) < 2:
            msg = bus.recv(0.5)
            if msg is not None and msg.arbitration_id & 0x1F == 0x01:   # Heartbeat
                ids.add(msg.arbitration_id >> 5)
        assert ids == {0, 1}
    finally:
        bus.shutdown()
    assert s.stop(signal.SIGTERM) == 0


@pytest.mark.hil
def test_sim_mavlink_heartbeats_streams_and_bearings_until_sigint(sims):
    from pymavlink import mavutil

    from drivers.bearing_udp import BearingUdpSource
    from drivers.config import BearingUdpConfig

    port = free_port()
    source = BearingUdpSource(BearingUdpConfig(port=0))
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    try:
        s = sims("--transport", "mavlink", "--connection", f"udpout:127.0.0.1:{port}",
                 "--bearings-to", f"127.0.0.1:{source.port}", "--json")
        ready = json.loads(s.ready_line())
        assert ready["event"] == "ready" and ready["connection"] == f"udpout:127.0.0.1:{port}"
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert hb is not None and hb.type == mavlink.MAV_TYPE_GROUND_ROVER
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED   # MANUAL
        assert gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5) is not None
        frame, deadline = None, time.monotonic() + 10.0
        while frame is None and time.monotonic() < deadline:
            frame = source.poll()
            time.sleep(0.05)
        assert frame is not None and len(frame.ids) > 8
        assert s.stop(signal.SIGINT) == 0
    finally:
        gcs.close()
        source.close()


@pytest.mark.hil
@pytest.mark.parametrize("argv", [
    ["--outlier-ratio", "2"], ["--port", "70000"], ["--bearings-to", "nohost"],
    ["--transport", "serial"], ["--time-scale", "1000"], ["--initial=0,0,0"],
    ["--transport", "mavlink", "--connection", "carrier-pigeon"],
    ["--transport", "mavlink", "--home", "95,0,0"],
])
def test_bad_flags_exit_2_and_start_nothing(argv):
    p = subprocess.run([sys.executable, "-m", "firmware_py.app.cli", "sim", *argv],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert p.stdout == "" and p.stderr.strip()


@pytest.mark.hil
def test_sim_can_on_kernel_socketcan_or_a_clear_exit_2(sims):
    """With vcan0 (kernel SocketCAN) the node joins it; without, exit 2 naming why."""
    from firmware_py.app.hil.simulator_command import kernel_can_unavailable

    reason = kernel_can_unavailable("vcan0")
    if reason is not None:
        p = subprocess.run([sys.executable, "-m", "firmware_py.app.cli", "sim",
                            "--can-interface", "socketcan", "--can-channel", "vcan0"],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and reason in p.stderr, p.stderr
        pytest.skip(f"kernel SocketCAN: {reason} (exit 2 checked)")
    s = sims("--can-interface", "socketcan", "--can-channel", "vcan0")
    assert "kernel SocketCAN vcan0" in s.ready_line()
    assert s.stop(signal.SIGTERM) == 0
