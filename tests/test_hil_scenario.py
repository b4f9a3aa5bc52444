"""The pure parts of `tt1d hil`: scenarios (YAML, flags, bad input), the controller
configuration it derives, the simulator command lines, the progress line, and the loop's
phase notifications (`driver.notify`). Fast, no processes."""

from __future__ import annotations

import argparse
import io
import math
import time

import pytest
import yaml
from test_loop_support import Rig, ScriptedController

from drivers.fakes import FakeBase
from firmware_py.app.config import validate_config
from firmware_py.app.hil import register
from firmware_py.app.hil.controller_config import controller_config_data, patch_config
from firmware_py.app.hil.mavproxy import mavproxy_args, wait_for_vehicle_heartbeat
from firmware_py.app.hil.monitor import Monitor
from firmware_py.app.hil.processes import free_udp_port
from firmware_py.app.hil.run import build_scenario
from firmware_py.app.hil.simulator_command import kernel_can_unavailable, simulator_args
from firmware_py.app.usage import UsageError
from firmware_py.core.schema import ConfigError
from firmware_py.data import data_file
from firmware_py.runtime.phases import Phase
from hil_sim.can_node import NodeFileConfig
from hil_sim.scenario import (
    SCENARIO_DIR,
    Scenario,
    ScenarioError,
    load_scenario,
    node_config,
    pose_error,
    validate_scenario,
)


# ----------------------------------------------------------------------------- scenarios
def test_bundled_scenarios_load_and_room_is_the_embedded_default():
    files = sorted((f for f in SCENARIO_DIR.iterdir() if f.name.endswith(".yaml")),
                   key=lambda f: f.name)
    assert len(files) >= 7
    for f in files:
        load_scenario(f)
    assert load_scenario(SCENARIO_DIR / "room.yaml") == Scenario()
    sc = Scenario()
    # room scale, about 1.5 m from the target, the tolerances
    assert 1.3 < math.hypot(*sc.initial[:2]) < 1.7
    assert (sc.position_tolerance, sc.heading_tolerance) == (0.03, 1.0)
    assert sc.world.max_radius <= 6.0


@pytest.mark.parametrize("text, expect", [
    ("wrld: {}\n", "wrld: unknown key"),
    ("initial: [0, 0, 10]\n", "initial: the start position coincides with the target"),
    ("initial: [1, 2]\n", "initial[2]: value is missing"),
    ("initial: [1, .nan, 0]\n", "initial[1]: input should be a finite number"),
    ("time_scale: 0\n", "time_scale: input should be greater than 0"),
    ("time_scale: 500\n", "time_scale: input should be less than or equal to 100"),
    ("sensor: {outlier_ratio: 1.0}\n", "sensor.outlier_ratio: input should be less than 1"),
    ("transport: serial\n", "transport: input should be 'can' or 'mavlink'"),
    ("transport: mavlink\ninject: {stop_heartbeats_at: 1}\n",
     "(top level): inject.stop_heartbeats_at is a CAN fault"),
    ("inject: {refuse_arm: true}\n", "(top level): inject.refuse_mode / refuse_arm are MAVLink"),
    ("inject: {kill_simulator_at: -1}\n", "inject.kill_simulator_at: input should be greater"),
    ("mavproxy: true\n", "(top level): mavproxy routes a MAVLink link"),
    ("camera: rendered\ntime_scale: 3\n", "(top level): camera: rendered runs at time_scale"),
    ("camera: photo\n", "camera: input should be 'bearings' or 'rendered'"),
    ("render: {frame_rate_hz: 0}\n", "render.frame_rate_hz: input should be greater"),
    ("seed: 1\nseed: 2\n", "YAML syntax: line 2, column 1: duplicate key 'seed'"),
    ("seed: [\n", "YAML syntax: line 2"),
    ("- 1\n- 2\n", "(top level): must be a mapping"),
])
def test_bad_scenario_files_name_the_problem(tmp_path, text, expect):
    p = tmp_path / "s.yaml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert any(line.lower().startswith(expect.lower()) for line in info.value.problems), \
        info.value.problems
    assert str(p) in str(info.value)


def test_unreadable_scenario_is_a_scenario_error(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.yaml")
    with pytest.raises(ScenarioError, match="must be a mapping"):
        validate_scenario([1, 2])


def test_overrides_replace_fields_and_sub_fields_and_are_validated():
    sc = Scenario().with_overrides(**{"transport": "mavlink", "sensor.noise_deg": 0.3,
                                      "world.landmarks": 40, "seed": None,
                                      "inject.kill_simulator_at": 5.0})
    assert sc.transport == "mavlink" and sc.sensor.noise_deg == 0.3
    assert sc.sensor.outlier_ratio == Scenario().sensor.outlier_ratio   # untouched
    assert sc.world.landmarks == 40 and sc.seed == 0
    assert sc.inject.kill_simulator_at == 5.0 and sc.inject.any
    with pytest.raises(ScenarioError, match="world.landmarks"):
        Scenario().with_overrides(**{"world.landmarks": 0})
    with pytest.raises(ScenarioError, match="MAVLink faults"):
        Scenario().with_overrides(**{"inject.refuse_mode": True})


def test_relative_controller_config_is_resolved_against_the_scenario_file(tmp_path):
    (tmp_path / "sub").mkdir()
    p = tmp_path / "sub" / "s.yaml"
    p.write_text("controller_config: ../ctl.yaml\n")
    assert load_scenario(p).controller_config == str((tmp_path / "ctl.yaml").resolve())


def test_pose_error_is_distance_and_wrapped_heading():
    assert pose_error((0.03, -0.04, math.radians(0.5))) == pytest.approx((0.05, 0.5))
    assert pose_error((0.0, 0.0, 2 * math.pi - 0.01))[1] == pytest.approx(-math.degrees(0.01))
    assert pose_error((0.0, 0.0, -math.pi))[1] == pytest.approx(180.0)


def test_node_config_is_a_valid_can_node_file_with_the_controllers_geometry():
    cfg = _cfg()
    sc = Scenario(initial=(0.5, -1.2, 30.0), seed=7, time_scale=4.0)
    data = node_config(sc, cfg.robot.model_dump(mode="json"),
                       cfg.transport.can.model_dump(mode="json"), 40000)
    node = NodeFileConfig.model_validate(data)
    assert node.robot == cfg.robot and node.can.left_node_id == cfg.transport.can.left_node_id
    assert node.node.initial == pytest.approx((0.5, -1.2, math.radians(30.0)))
    assert (node.node.seed, node.node.time_scale, node.node.bearing_port) == (7, 4.0, 40000)
    assert node.world == sc.world and node.sensor == sc.sensor


# ----------------------------------------------------------------------------- config
def _cfg(transport="can", **kw):
    sc = Scenario(transport=transport, time_scale=5.0, seed=11)
    data, src = controller_config_data(sc, None)
    return validate_config(patch_config(data, sc, bearing_port=40001, mavlink_port=40002,
                                        can_port=40003, **kw), src)


def test_patched_config_is_a_hil_transport_at_the_scenario_time_scale():
    cfg = _cfg(view_file="/tmp/view.json", run_root="/tmp/r")
    t = cfg.transport
    assert t.kind == "can" and t.hil and t.seed == 11
    assert (t.can.interface, t.can.host, t.can.port) == ("socketcand", "127.0.0.1", 40003)
    assert t.bearing_udp.port == 40001 and cfg.loop.time_scale == 5.0
    assert cfg.target.view_file == "/tmp/view.json" and cfg.logging.root_dir == "/tmp/r"
    assert cfg.controller.phi1_mode != "known"      # the true heading stays in the simulator
    m = _cfg("mavlink").transport
    assert m.kind == "mavlink" and m.mavlink.connection == "udpin:127.0.0.1:40002"


def test_time_scale_and_a_missing_target_need_the_hil_flag_off_the_simulator():
    base = {"transport": {"kind": "can"}, "loop": {"time_scale": 5}}
    with pytest.raises(ConfigError) as info:
        validate_config(base)
    assert any(p.startswith("loop.time_scale: only the sim transport") for p in
               info.value.problems)
    assert any(p.startswith("target.view_file: required") for p in info.value.problems)
    cfg = validate_config({"transport": {"kind": "can", "hil": True}, "loop": {"time_scale": 5}})
    assert cfg.transport.hil and cfg.loop.time_scale == 5


def test_controller_config_of_the_wrong_transport_is_a_usage_error(tmp_path):
    with pytest.raises(UsageError, match="transport.kind is 'mavlink'"):
        controller_config_data(Scenario(transport="can"),
                               str(data_file("hil-mavlink.yaml")))
    with pytest.raises(UsageError, match="cannot read"):
        controller_config_data(Scenario(), str(tmp_path / "nope.yaml"))


def test_simulator_command_lines(tmp_path):
    cfg = _cfg()
    sc = Scenario(time_scale=5.0)
    args = simulator_args(sc, cfg, tmp_path, bearing_port=40001, mavlink_port=None,
                          record=None)
    assert args[0] == "hil_sim.can_node" and "--target-view" in args
    assert args[args.index("--port") + 1] == "0" and "--serve" in args
    assert (tmp_path / "node.yaml").exists()
    sc = Scenario(transport="mavlink", time_scale=4.0)
    args = simulator_args(sc, _cfg("mavlink"), tmp_path, bearing_port=40001,
                          mavlink_port=40002, record="x.tlog")
    assert args[0] == "hil_sim.mavlink_vehicle"
    assert args[args.index("--connection") + 1] == "udpout:127.0.0.1:40002"
    assert load_scenario(args[args.index("--scenario") + 1]) == sc
    assert float(args[args.index("--status-rate") + 1]) == pytest.approx(0.5)  # 2 Hz wall
    assert args[-2:] == ["--record-mavlink", "x.tlog"]
    # routed through MAVProxy: the vehicle sends to MAVProxy's master port, MAVProxy
    # forwards to the controller's port
    args = simulator_args(sc, _cfg("mavlink"), tmp_path, bearing_port=40001,
                          mavlink_port=40002, record=None, vehicle_port=40005)
    assert args[args.index("--connection") + 1] == "udpout:127.0.0.1:40005"
    mp = mavproxy_args(["mavproxy"], master_port=40005, out_port=40002,
                       state_dir=tmp_path)
    assert mp[:3] == ["mavproxy", "--master=udpin:127.0.0.1:40005",
                      "--out=udpout:127.0.0.1:40002"]
    assert "--daemon" in mp and "--non-interactive" in mp and "--default-modules=" in mp


def test_rendered_camera_command_lines_stream_the_truth_pose_instead_of_bearings(tmp_path):
    sc = Scenario(camera="rendered")
    with pytest.raises(ValueError, match="truth pose port"):
        simulator_args(sc, _cfg(), tmp_path, bearing_port=40001, mavlink_port=None,
                       record=None)
    args = simulator_args(sc, _cfg(), tmp_path, bearing_port=40001, mavlink_port=None,
                          record=None, truth_port=40007)
    assert args[args.index("--truth-udp") + 1] == "127.0.0.1:40007"
    node = NodeFileConfig.model_validate(yaml.safe_load((tmp_path / "node.yaml").read_text()))
    assert node.node.bearing_port is None          # no bearing frames from the node
    sc = Scenario(transport="mavlink", camera="rendered")
    args = simulator_args(sc, _cfg("mavlink"), tmp_path, bearing_port=40001,
                          mavlink_port=40002, record=None, truth_port=40007)
    assert "--bearings-out" not in args
    assert args[args.index("--truth-udp") + 1] == "127.0.0.1:40007"
    sc = Scenario(transport="mavlink")              # bearings: no truth stream
    args = simulator_args(sc, _cfg("mavlink"), tmp_path, bearing_port=40001,
                          mavlink_port=40002, record=None, truth_port=40007)
    assert "--truth-udp" not in args and "--bearings-out" in args


def test_truth_pose_stream_round_trip_bad_packets_order_and_timeout():
    import socket
    import struct

    from hil_sim.truth_udp import (
        PACKET,
        BadTruthPacket,
        TruthPoseReceiver,
        TruthPoseSender,
        decode_pose,
        encode_pose,
    )

    data = encode_pose(7, 12.5, (0.25, -1.5, -0.3))
    assert len(data) == PACKET.size == 44 and data[:4] == b"TT1T"
    assert decode_pose(data) == (7, 12.5, (0.25, -1.5, -0.3))
    with pytest.raises(ValueError):
        encode_pose(0, 0.0, (0.0, math.nan, 0.0))
    bad = {"size": data[:-1], "magic": b"XXXX" + data[4:], "version": data[:4] + b""
           + data[5:], "reserved": data[:5] + b"" + data[6:],
           "non_finite": data[:20] + struct.pack("<d", math.inf) + data[28:]}
    for reason, packet in bad.items():
        with pytest.raises(BadTruthPacket) as info:
            decode_pose(packet)
        assert info.value.reason == reason
    now = [0.0]
    rx = TruthPoseReceiver(timeout=0.5, clock=lambda: now[0])
    tx = TruthPoseSender("127.0.0.1", rx.port)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert rx.pose() is None                     # nothing yet
        for packet in bad.values():
            raw.sendto(packet, ("127.0.0.1", rx.port))
        tx.send(1.0, (0.1, -1.0, 0.2))
        tx.send(1.01, (0.2, -0.9, 0.3))
        raw.sendto(encode_pose(0, 0.5, (9.0, 9.0, 9.0)), ("127.0.0.1", rx.port))  # foreign
        deadline = time.monotonic() + 2.0
        while rx.counters["poses"] + rx.counters["foreign_sender"] + rx.counters["bad"] < 8 and \
                time.monotonic() < deadline:
            rx.pose()
            time.sleep(0.005)
        assert rx.pose() == (0.2, -0.9, 0.3)         # the newest, not the foreign one
        assert rx.counters["poses"] == 2 and rx.counters["foreign_sender"] == 1
        assert rx.counters["bad"] == 5 and rx.counters["bad_magic"] == 1
        now[0] = 0.6                                 # silence for > timeout: no pose
        assert rx.pose() is None
    finally:
        raw.close()
        tx.close()
        rx.close()


def test_mavproxy_route_check_needs_a_heartbeat_of_the_vehicle_system():
    """`wait_for_vehicle_heartbeat`: garbage and other systems' heartbeats do not count;
    a dead router ends the wait at once."""
    import socket
    import threading

    from drivers.mavlink_protocol import ensure_mavlink2

    mavlink = ensure_mavlink2()
    port = free_udp_port()

    def send(sys_id):
        mav = mavlink.MAVLink(None, srcSystem=sys_id, srcComponent=1)
        hb = mav.heartbeat_encode(mavlink.MAV_TYPE_GROUND_ROVER,
                                  mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0).pack(mav)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(20):
                s.sendto(b"\xfd\x09garbage", ("127.0.0.1", port))
                s.sendto(hb, ("127.0.0.1", port))
                time.sleep(0.02)

    t = threading.Thread(target=send, args=(7,))
    t.start()
    assert not wait_for_vehicle_heartbeat(port, 1, timeout=0.6)
    t.join()
    t = threading.Thread(target=send, args=(1,))
    t.start()
    assert wait_for_vehicle_heartbeat(port, 1, timeout=5.0)
    t.join()
    t0 = time.monotonic()
    assert not wait_for_vehicle_heartbeat(port, 1, timeout=5.0, alive=lambda: False)
    assert time.monotonic() - t0 < 0.5


def test_flags_build_the_scenario_and_bad_flags_are_usage_errors(tmp_path):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    ns = parser.parse_args(["hil", "--initial=0.8,-1.25,20", "--noise-deg", "0.2",
                            "--outlier-ratio", "0.2", "--seed", "4", "--landmarks", "50",
                            "--time-scale", "3", "--transport", "mavlink", "--refuse-arm",
                            "--mavproxy"])
    sc = build_scenario(ns)
    assert sc.initial == (0.8, -1.25, 20.0) and sc.name == "custom"
    assert (sc.sensor.noise_deg, sc.sensor.outlier_ratio, sc.seed) == (0.2, 0.2, 4)
    assert (sc.world.landmarks, sc.time_scale, sc.transport) == (50, 3.0, "mavlink")
    assert sc.inject.refuse_arm and sc.mavproxy
    with pytest.raises(SystemExit):
        parser.parse_args(["hil", "--initial=1,2"])
    with pytest.raises(SystemExit):
        parser.parse_args(["hil", "--initial=1,nan,3"])
    ns = parser.parse_args(["hil", "--stop-heartbeats-at", "3", "--transport", "mavlink"])
    with pytest.raises(UsageError, match="CAN fault"):
        build_scenario(ns)
    assert build_scenario(parser.parse_args(["hil", "--camera", "rendered"])).camera == \
        "rendered"
    with pytest.raises(UsageError, match="camera: rendered runs at time_scale <= 2"):
        build_scenario(parser.parse_args(["hil", "--camera", "rendered", "--time-scale",
                                          "5"]))


def test_kernel_can_check_gives_a_reason_or_none():
    reason = kernel_can_unavailable("tt1d-no-such-if0")
    assert reason is not None and reason   # never silently "available"


# ----------------------------------------------------------------------------- progress
class _FakeSim:
    class truth:
        pose = (0.3, -0.4, math.radians(-10.0))


def test_progress_line_shows_phase_true_distance_and_elapsed():
    rig = Rig(ScriptedController([(0.0, "bootstrap"), (1.0, "position")]))
    rig.until(Phase.POSITION)
    out = io.StringIO()
    mon = Monitor(rig.loop, _FakeSim(), Scenario(time_scale=2.0), stream=out)
    text = mon.progress_text(12.5)
    assert "phase position" in text and "true distance  0.500 m" in text
    assert "heading  -10.00 deg" in text and "t   12.5 s" in text and "x2" in text
    mon._progress(1.0)
    assert out.getvalue().endswith("\n") and not mon.tty   # a pipe: one line per update


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_on_a_terminal_refreshes_one_line():
    rig = Rig(ScriptedController([(0.0, "bootstrap")]))
    rig.until(Phase.BOOTSTRAP)
    out = _Tty()
    mon = Monitor(rig.loop, _FakeSim(), Scenario(), stream=out)
    mon._progress(1.0)
    mon._progress(2.0)
    assert mon.tty and out.getvalue().count("\r\x1b[K") == 2 and "\n" not in out.getvalue()
    mon.stop()                      # never started: just ends the refreshed line
    assert out.getvalue().endswith("\n")
    mon.stop()                      # idempotent
    assert out.getvalue().count("\n") == 1


# ----------------------------------------------------------------------------- notify
class NotifyingBase(FakeBase):
    def __init__(self, fail=False, **kw):
        super().__init__(**kw)
        self.notes: list[tuple[str, dict]] = []
        self.fail = fail

    def notify(self, text, **kw):
        if self.fail:
            raise OSError("link down")
        self.notes.append((text, kw))


def _rig_with(base):
    rig = Rig(ScriptedController([(0.0, "bootstrap"), (0.5, "position")], done_at=1.0))
    rig.base = rig.loop.driver = base
    return rig


def test_every_phase_change_is_sent_to_driver_notify():
    rig = _rig_with(NotifyingBase(arm_polls=2))
    rig.until(Phase.DONE)
    texts = [t for t, _ in rig.base.notes]
    assert [t.split(" (")[0] for t in texts] == [
        "tt1d: phase arming", "tt1d: phase bootstrap", "tt1d: phase position",
        "tt1d: phase done"]
    assert "initial view" in texts[1]


def test_a_fault_is_notified_as_an_error_and_a_failing_notify_changes_nothing():
    rig = _rig_with(NotifyingBase(arm_polls=2))
    rig.until(Phase.POSITION)
    rig.loop.trigger_estop("test e-stop")
    rig.step()
    text, kw = rig.base.notes[-1]
    assert text.startswith("tt1d: phase fault") and "test e-stop" in text
    assert kw == {"severity": 3}
    broken = _rig_with(NotifyingBase(fail=True, arm_polls=2))
    res = broken.until(Phase.DONE)
    assert res.phase is Phase.DONE and broken.supervisor.fault is None


# ----------------------------------------------------------------------------- README
def test_readme_main_command_is_bare_tt1d_hil_on_the_embedded_default(tmp_path):
    """The README states two set-up commands; the main one runs `tt1d hil` without
    arguments: the embedded room scene over CAN (socketcand on 127.0.0.1), as a separate
    simulator process (the homing tests run the same code path with flags)."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Set-up commands", 1)[1].split("\n## ", 1)[0]
    commands = [ln.strip() for ln in section.splitlines() if ln.startswith("    ")]
    assert len(commands) == 2, commands
    assert commands[0].endswith("&& tt1d hil")
    assert commands[1].endswith("&& python3 -m pytest -q -n 2 --dist worksteal")
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    sc = build_scenario(parser.parse_args(["hil"]))
    assert sc == Scenario() and sc.transport == "can" and sc.can_interface == "socketcand"
    assert not sc.inject.any and not sc.mavproxy
    args = simulator_args(sc, _cfg(), tmp_path, bearing_port=40001,
                          mavlink_port=None, record=None)
    assert args[0] == "hil_sim.can_node" and "--serve" in args


def test_truth_stream_addresses_are_loopback_only_and_rates_positive():
    from hil_sim.cli_args import loopback_address, positive
    from hil_sim.truth_udp import TruthPoseReceiver, TruthPoseSender
    assert loopback_address("127.0.0.1:5000") == ("127.0.0.1", 5000)
    assert loopback_address(":5001") == ("127.0.0.1", 5001)
    for bad in ["10.0.0.1:5000", "0.0.0.0:5000", "127.0.0.1", "127.0.0.1:x", "127.0.0.1:0",
                "127.0.0.1:70000"]:
        with pytest.raises(ValueError):
            loopback_address(bad)
    for bad in ["nan", "-1", "0", "inf"]:
        with pytest.raises(ValueError):
            positive(bad)
    with pytest.raises(ValueError, match="loopback"):
        TruthPoseSender("192.168.1.2", 5000)
    with pytest.raises(ValueError, match="loopback"):
        TruthPoseReceiver("0.0.0.0", 0)  # noqa: S104 - asserts that it is refused


def test_final_pose_reports_are_parsed_defensively():
    from hil_sim.events import event_pose
    assert event_pose({"t": 1.0, "pose": [0.1, -0.2, 0.03]}) == (0.1, -0.2, 0.03)
    # one shape: flat x, z, phi is not a pose of the protocol
    for bad in [{}, {"x": 1.0}, {"x": 0.1, "z": -0.2, "phi": 0.03}, {"pose": 3},
                {"pose": [1, 2]}, {"pose": ["a", 1, 2]}, {"pose": [float("nan"), 0, 0]},
                None, "pose"]:
        assert event_pose(bad) is None


def test_a_bare_name_loads_the_bundled_scenario(tmp_path, monkeypatch):
    from hil_sim.scenario import bundled_scenarios

    names = bundled_scenarios()
    assert "room" in names and "can-kill-simulator" in names
    monkeypatch.chdir(tmp_path)            # no file of that name here
    assert load_scenario("room") == Scenario()
    assert load_scenario("can-kill-simulator") == load_scenario(
        SCENARIO_DIR / "can-kill-simulator.yaml")
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario("no-such-scenario")
