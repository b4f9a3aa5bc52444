"""`tt1d hil --transport mavlink` across processes: the real firmware loop with the
MAVLink driver and the UDP bearing source in a `tt1d hil` process, the simulated
ArduPilot Rover (`python -m hil_sim.mavlink_vehicle`) in another, on loopback UDP.

Homing acceptance (issue 6): from 3 initial poses (noise and outliers), the vehicle's
ground truth ends within 3 cm and 1 deg. Loop level: a mode or arm refusal is a clear
fault with no motion; the vehicle killed mid-run is a link-loss fault and exit 1; phase
changes reach the vehicle as STATUSTEXT (`driver.notify`).

Bounded waits, process groups killed in teardown, time scale 3 (see test_hil_can.py).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_hil_can import POSES, ROOT, SCENARIOS, TIME_SCALE, HilRunner, _zero_after, describe

from hil_sim.events import parse_event

pytestmark = pytest.mark.hil


@pytest.fixture
def hil(tmp_path):
    runner = HilRunner(tmp_path)
    yield runner
    runner.kill()


@pytest.mark.parametrize("pose", POSES, ids=["left-35deg", "right+20deg", "wide+10deg"])
def test_homing_over_mavlink_reaches_the_target_within_3cm_and_1deg(hil, pose):
    x, z, phi = pose
    code, s, err = hil("--transport", "mavlink", f"--initial={x},{z},{phi}", "--noise-deg",
                       "0.1", "--outlier-ratio", "0.15", "--seed", "3")
    assert s["truth_source"] == "simulator final report", describe(s)
    assert s["simulator"]["final"]["event"] == "exit"
    run = Path(s["run_dir"])
    for name in ("hil.json", "summary.json", "telemetry.csv", "target_view.json",
                 "scenario.yaml", "vehicle-scenario.yaml", "simulator.stdout"):
        assert (run / name).exists(), name
    assert "phase" in err and "true distance" in err
    # every phase change went to the ground station as STATUSTEXT (driver.notify)
    texts = " ".join(s["simulator"]["statustext"])
    for phase in ("bootstrap", "position"):
        assert f"tt1d: phase {phase}" in texts, texts
    assert s["loop_time_s"] > 0.6 * TIME_SCALE * s["wall_time_s"], (s["loop_time_s"],
                                                                   s["wall_time_s"])
    sim_t = s["simulator"]["final"]["t"]
    assert s["loop_time_s"] <= sim_t <= s["loop_time_s"] + TIME_SCALE * 10.0
    assert s["loop_result"] == "done", describe(s)
    assert "tt1d: phase done" in texts
    assert s["position_error_m"] <= 0.03, describe(s)
    assert abs(s["heading_error_deg"]) <= 1.0, describe(s)
    assert s["success"] and code == 0


@pytest.mark.parametrize("scenario, refused", [("mavlink-refuse-mode.yaml", "GUIDED"),
                                               ("mavlink-refuse-arm.yaml", "to arm")])
def test_mode_or_arm_refusal_is_a_clear_fault_and_nothing_moves(hil, scenario, refused):
    code, s, _ = hil("--scenario", str(SCENARIOS / scenario))
    assert code == 1 and s["loop_result"] == "fault" and s["final_phase"] == "fault"
    assert f"vehicle refused {refused}" in s["fault"], s["fault"]
    assert "base not ready after arm_timeout" in s["fault"]
    # the loop never left arming, sent no setpoint, the vehicle never moved
    assert [tr["to"] for tr in s["transitions"]] == ["arming", "fault"]
    final = s["simulator"]["final"]
    assert final["targets_accepted"] == 0 and final["armed"] is False
    x, z, phi = final["pose"]
    assert (x, z, math.degrees(phi)) == pytest.approx((-0.55, -1.35, -35.0), abs=1e-9)
    assert any("phase fault" in t for t in s["simulator"]["statustext"])


def test_vehicle_killed_mid_run_is_a_link_loss_fault_and_exit_1(hil):
    code, s, _ = hil("--scenario", str(SCENARIOS / "mavlink-kill-vehicle.yaml"))
    assert code == 1 and s["loop_result"] == "fault"
    fault = s["fault"]
    assert "feedback lost" in fault or "link lost" in fault, fault
    kill_t = s["injected"][0]["loop_t"]
    fault_t = next(tr["t"] for tr in s["transitions"] if tr["to"] == "fault")
    # within the configured link timeout (mavlink.link_timeout 3 s; the supervisor's
    # feedback_timeout, 1 s, usually sees it first), plus a cycle
    assert kill_t < fault_t <= kill_t + 3.0 + 0.2, (kill_t, fault_t)
    n, peak = _zero_after(Path(s["run_dir"]), fault_t)
    assert n >= 1 and peak == 0.0
    assert s["simulator"]["killed"]


def test_homing_routed_through_mavproxy_reaches_the_target(hil):
    """The ground-station compatibility run of issue 6: vehicle -> MAVProxy -> controller
    (and back), homing still within 3 cm and 1 deg."""
    from firmware_py.app.hil.mavproxy import mavproxy_command

    if mavproxy_command() is None:
        pytest.skip("MAVProxy is not installed (.ci/run: pip install --no-deps mavproxy)")
    code, s, _ = hil("--scenario", str(SCENARIOS / "mavlink-mavproxy.yaml"))
    mp = s.get("mavproxy")
    assert mp is not None and "--master=udpin:127.0.0.1:" in " ".join(mp["args"]), describe(s)
    # the route really went through MAVProxy: its own tlog holds both directions
    run = Path(s["run_dir"])
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(run / "mavproxy.tlog"))
    seen = set()
    while (m := log.recv_match()) is not None:
        seen.add(m.get_type())
    assert {"HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "SET_POSITION_TARGET_LOCAL_NED",
            "STATUSTEXT"} <= seen, seen
    assert s["loop_result"] == "done", describe(s)
    assert s["position_error_m"] <= 0.03, describe(s)
    assert abs(s["heading_error_deg"]) <= 1.0, describe(s)
    assert s["success"] and code == 0


def test_vehicle_refuses_a_bad_scenario_or_time_scale_with_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("transport: mavlink\ninitial: [0, 0, 0]\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for extra in (["--scenario", str(bad)], ["--time-scale", "0"],
                  ["--scenario", str(tmp_path / "missing.yaml")]):
        p = subprocess.run([sys.executable, "-m", "hil_sim.mavlink_vehicle", "--duration", "1",
                            *extra], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=30)
        assert p.returncode == 2, (extra, p.stdout, p.stderr)
        event = parse_event(p.stdout.splitlines()[0])
        assert event["event"] == "bad_config" and event["error"]


def test_vehicle_writes_the_target_view_of_the_scenario_scene(tmp_path):
    from firmware_py.vision.target_view import load_target_view
    from hil_sim.mavlink_vehicle import simulated_scene
    from hil_sim.scenario import load_scenario

    sc = SCENARIOS / "room-mavlink.yaml"
    view = tmp_path / "view.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "hil_sim.mavlink_vehicle", "--duration", "0.1",
                        "--connection", "udpout:127.0.0.1:9", "--scenario", str(sc),
                        "--target-view", str(view)], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=30)
    assert p.returncode == 0, p.stderr
    frame = load_target_view(view)
    s = load_scenario(sc)
    _, expected = simulated_scene(s.seed, world_config=s.world, sensor_config=s.sensor,
                                  path=[s.initial_rad[:2], (0.0, 0.0)])
    assert len(frame) == s.world.landmarks
    assert (frame.ids == expected.ids).all()
    assert frame.bearings == pytest.approx(expected.bearings, abs=1e-12)
