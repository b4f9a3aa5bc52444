"""The pieces both HIL simulator processes and `tt1d hil` share: the one time-scale
validator and its single limit, the JSON-lines event protocol on the simulators' stdout,
the command-line argument types; and both simulators honouring them as processes (a bad
``--time-scale`` is exit 2 with a ``bad_config`` event, ``--duration`` is simulated
time, the app's `SimulatorProcess` reads the protocol from a work directory)."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time

import pytest

from firmware_py.core.clock import MAX_TIME_SCALE, ScaledClock, check_time_scale
from hil_sim.cli_args import BadArgument, loopback_address, parse_pose, pose_deg, positive
from hil_sim.events import emit, format_event, parse_event

ABOVE_MAX = math.nextafter(MAX_TIME_SCALE, math.inf)


# ----------------------------------------------------------------------------- time scale
def test_time_scale_validator_accepts_0_to_the_limit_and_nothing_else():
    assert MAX_TIME_SCALE == 100.0
    for ok in (1e-3, 1, 3.0, "2.5", MAX_TIME_SCALE):
        value = check_time_scale(ok)
        assert isinstance(value, float) and value == float(ok)
    for bad, why in [(0, "greater than 0"), (-1.0, "greater than 0"),
                     (ABOVE_MAX, "less than or equal to 100"), (1000, "less than or equal"),
                     (math.nan, "finite"), (math.inf, "finite"), ("fast", "number"),
                     (None, "number"), (True, "number")]:
        with pytest.raises(ValueError, match=why):
            check_time_scale(bad)


def test_every_time_scale_field_and_clock_has_the_one_limit():
    """LoopConfig, Scenario, the CAN node's config, the vehicle and ScaledClock accept
    MAX_TIME_SCALE and refuse the next float up."""
    from pydantic import ValidationError

    from firmware_py.runtime.loop import LoopConfig
    from hil_sim.can_node import CanNodeConfig
    from hil_sim.mavlink_vehicle import MavlinkVehicle
    from hil_sim.scenario import Scenario

    models = [(LoopConfig, {}), (CanNodeConfig, {}), (Scenario, {})]
    for model, extra in models:
        assert model(time_scale=MAX_TIME_SCALE, **extra).time_scale == MAX_TIME_SCALE
        for bad in (ABOVE_MAX, 0.0, math.nan):
            with pytest.raises(ValidationError, match="time_scale"):
                model(time_scale=bad, **extra)
    assert ScaledClock(MAX_TIME_SCALE).scale == MAX_TIME_SCALE
    assert MavlinkVehicle(clock=ScaledClock(MAX_TIME_SCALE)).clock.scale == MAX_TIME_SCALE
    with pytest.raises(ValueError, match="scale: input should be less than or equal"):
        ScaledClock(ABOVE_MAX)
    with pytest.raises(ValueError, match="less than or equal"):
        MavlinkVehicle(clock=ScaledClock(ABOVE_MAX))


def test_scaled_clock_with_start_at_its_origin_is_the_monotonic_clock():
    t0 = time.monotonic()
    clock = ScaledClock(1.0, start=t0, origin=t0)
    before = time.monotonic()
    now = clock.now()
    assert before - 1e-6 <= now <= time.monotonic() + 1e-6
    fast = ScaledClock(10.0, start=0.0, origin=t0)
    assert fast.now() == pytest.approx(10.0 * (time.monotonic() - t0), abs=0.05)


# ----------------------------------------------------------------------------- events
@pytest.mark.parametrize("event, fields", [
    ("ready", {"port": 40001, "interface": "socketcand", "channel": "vcan0",
               "landmarks": 60, "time_scale": 3.0}),
    ("status", {"t": 1.5, "pose": [0.25, -1.0, -0.3], "v": 0.1, "left_state": 8}),
    ("status", {"t": 1.5, "pose": [0.25, -1.0, -0.3], "mode": "GUIDED", "armed": True}),
    ("exit", {"t": 2.0, "pose": [0.0, 0.0, 0.0], "counters": {"tx_heartbeat": 3},
              "server": None}),
    ("bad_config", {"error": "--time-scale: input should be greater than 0"}),
    ("statustext", {"text": "tt1d: phase done", "severity": 6, "src": [255, 190]}),
])
def test_events_round_trip_one_json_object_per_line(event, fields):
    line = format_event(event, **fields)
    assert "\n" not in line and json.loads(line)["event"] == event
    assert parse_event(line) == {"event": event, **fields}
    assert parse_event(line + "\n") == parse_event("  " + line) == {"event": event, **fields}
    record = {"event": event, **fields}
    assert parse_event(format_event(**record)) == record       # emit(**record) form


def test_emit_prints_one_flushed_line_on_stdout(capsys):
    emit("ready", port=1, time_scale=1.0)
    emit(**{"event": "ack", "command": 176, "result": 0})
    out = capsys.readouterr().out.splitlines()
    assert [parse_event(line)["event"] for line in out] == ["ready", "ack"]


@pytest.mark.parametrize("line", [
    "", "\n", "   ", "READY {\"port\": 1}", "STATS {}", "STATUS {\"x\": 1}", "{",
    "[1, 2]", "null", "3", "\"event\"", "{\"x\": 1}", "{\"event\": 3}",
    "{\"event\": null}", "{\"event\": [\"ready\"]}", "\x00\xff garbage", "[" * 100_000,
])
def test_garbage_lines_are_not_events(line):
    assert parse_event(line) is None


def test_both_simulators_report_t_and_pose_in_one_flat_shape():
    """`BaseNode.status` and `RoverModel.status` (the status and exit events) start
    with the same flat ``t`` and ``pose`` (`truth_fields`), read by `event_pose`."""
    from drivers.config import CanTransportConfig
    from firmware_py.core.robot import RobotConfig
    from hil_sim.can_node import BaseNode, CanNodeConfig
    from hil_sim.events import event_pose, truth_fields
    from hil_sim.mavlink_vehicle import MavlinkVehicleConfig, RoverModel

    assert truth_fields(3, (0.1, -0.2, 0.03)) == {"t": 3.0, "pose": [0.1, -0.2, 0.03]}
    node = BaseNode(CanTransportConfig(), RobotConfig(),
                    CanNodeConfig(initial=(0.1, -0.2, 0.03)), t0=3.0)
    rover = RoverModel(MavlinkVehicleConfig(initial_pose=(0.1, -0.2, 0.03)), t0=3.0)
    for status in (node.status(), rover.status()):
        assert {k: status[k] for k in ("t", "pose")} == truth_fields(3.0, (0.1, -0.2, 0.03))
        exit_event = parse_event(format_event("exit", **status, counters={"garbage": 0}))
        assert event_pose(exit_event) == (0.1, -0.2, 0.03) and exit_event["t"] == 3.0
    assert "x" not in node.status() and node.snapshot()["x"] == 0.1   # the CSV row is flat
    assert event_pose({"pose": [1e400, 0, 0]}) is None
    assert event_pose({"pose": [10**400, 0, 0]}) is None


# ----------------------------------------------------------------------------- arguments
def test_argument_types_parse_or_raise_bad_argument_for_argparse():
    assert pose_deg("0.8, -1.25, 20") == (0.8, -1.25, 20.0)
    assert parse_pose("0,-1,90") == pytest.approx((0.0, -1.0, math.pi / 2))
    for bad in ("1,2", "a,b,c", "1,nan,0"):
        with pytest.raises(BadArgument):
            pose_deg(bad)
    assert loopback_address("localhost:9") == ("localhost", 9)
    assert positive("2.5") == 2.5
    parser = argparse.ArgumentParser()
    parser.add_argument("--initial", type=pose_deg)
    with pytest.raises(SystemExit):
        parser.parse_args(["--initial=1,2"])
    assert issubclass(BadArgument, ValueError)


# ----------------------------------------------------------------------------- processes
def _run_simulator(module: str, *args: str, timeout: float = 30.0):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.hil
@pytest.mark.parametrize("module, extra", [
    ("hil_sim.can_node", ["--port", "0"]),
    ("hil_sim.mavlink_vehicle", ["--connection", "udpout:127.0.0.1:9"]),
])
@pytest.mark.parametrize("scale", ["0", "-1", "nan", str(MAX_TIME_SCALE * 10)])
def test_both_simulators_refuse_a_bad_time_scale_with_exit_2(module, extra, scale):
    p = _run_simulator(module, *extra, "--duration", "1", "--time-scale", scale)
    assert p.returncode == 2, (p.stdout, p.stderr)
    events = [parse_event(line) for line in p.stdout.splitlines()]
    assert [e["event"] for e in events] == ["bad_config"], p.stdout
    assert "time_scale" in events[0]["error"] or "--time-scale" in events[0]["error"]


@pytest.mark.hil
@pytest.mark.parametrize("module, extra", [
    ("hil_sim.can_node", ["--port", "0"]),
    ("hil_sim.mavlink_vehicle", ["--connection", "udpout:127.0.0.1:9"]),
])
def test_both_simulators_take_their_duration_and_status_rate_in_simulated_seconds(
        module, extra):
    """At scale 10, ``--duration 10`` is about 1 wall second and ends near t = 10
    simulated s; ``--status-rate 2`` (simulated Hz) gives about 20 status events."""
    t0 = time.monotonic()
    p = _run_simulator(module, *extra, "--time-scale", "10", "--duration", "10",
                       "--status-rate", "2")
    wall = time.monotonic() - t0
    assert p.returncode == 0, p.stderr
    events = [parse_event(line) for line in p.stdout.splitlines()]
    assert None not in events, p.stdout
    names = [e["event"] for e in events]
    assert names[0] == "ready" and names[-1] == "exit" and events[0]["time_scale"] == 10.0
    final = events[-1]
    assert 9.5 <= final["t"] <= 12.0
    assert 15 <= names.count("status") <= 22
    assert wall < 10.0          # not 10 wall seconds (interpreter start-up included)


@pytest.mark.hil
def test_simulator_process_reads_the_protocol_from_its_work_directory(tmp_path):
    """The app's `SimulatorProcess` (this interpreter, the inherited environment, the
    run's work directory as cwd): ready event, status poses, the flat final report."""
    from firmware_py.app.hil.processes import SimulatorProcess

    sim = SimulatorProcess(["hil_sim.can_node", "--port", "0", "--status-rate", "20",
                            "--duration", "60", "--initial=0.5,-1.0,10"], tmp_path)
    try:
        ready = sim.wait_ready(30.0)
        assert ready["event"] == "ready" and ready["port"] > 0
        deadline = time.monotonic() + 10.0
        while sim.truth.pose is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sim.truth.pose == pytest.approx((0.5, -1.0, math.radians(10.0)))
        assert sim.finish() == 0
    finally:
        sim.kill()
    final = sim.truth.final
    assert final["event"] == "exit" and final["left_state"] == 1 and "counters" in final
    assert sim.bad_lines == 0
    assert (tmp_path / "simulator.stdout").read_text().splitlines()[0].startswith(
        '{"event": "ready"')
