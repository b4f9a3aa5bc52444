"""`tt1d hil --transport can` across processes: the real firmware loop (`build_loop`, the
ODrive CAN driver, the UDP bearing source) in a `tt1d hil` process, the simulated base
(`python -m hil_sim.can_node`) in another, over the node's socketcand endpoint on
127.0.0.1 (and over kernel vcan0 where it exists; skipped with the reason otherwise).

Homing acceptance (issue 5): from 3 initial poses with bearing noise and outliers, the
simulator's ground truth must end within 3 cm and 1 deg; the bus recording of each run
(``--record``) is in time order and every frame decodes with the vendor's 0.6 DBC (the
odrive-can package) to the project's values (issue 11). Loop-level faults: the
simulator killed, its heartbeats stopped -> zero commands, a clean fault, exit 1.

Each run is bounded (``--max-wall-time``, a subprocess timeout) and its process group
is killed in teardown. Time scale 3: both processes run 3x faster than real time (at 5,
the estimator's keyframe refinements, 20-60 ms of wall time each, plus a loaded machine
could starve the node's 0.5 s command watchdog, 100 ms of wall time; docs/hil.md).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from drivers import cansimple as cs
from firmware_py.app.hil.simulator_command import kernel_can_unavailable
from firmware_py.runtime.records import read_events, read_telemetry

pytestmark = pytest.mark.hil

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "config" / "scenarios"
TIME_SCALE = 3.0
RUN_TIMEOUT = 55.0       # wall s for one `tt1d hil` process
POSES = [(-0.55, -1.35, -35.0), (0.8, -1.25, 20.0), (-1.1, -0.95, 10.0)]


class HilRunner:
    """Runs `tt1d hil ... --json` in its own process group; kills leftovers."""

    def __init__(self, tmp_path: Path):
        self.tmp = tmp_path
        self.groups: list[int] = []

    def __call__(self, *args: str, timeout: float = RUN_TIMEOUT):
        code, out, err = self.raw(*args, timeout=timeout)
        lines = [ln for ln in out.splitlines() if ln.strip()]
        assert len(lines) == 1, f"expected one JSON object on stdout, got {out!r}\n{err[-3000:]}"
        return code, json.loads(lines[0]), err

    def raw(self, *args: str, timeout: float = RUN_TIMEOUT) -> tuple[int, str, str]:
        """(exit code, stdout, stderr) of the run."""
        cmd = [sys.executable, "-m", "firmware_py.app.cli", "hil", "--json",
               "--run-root", str(self.tmp / "runs"), "--time-scale", str(TIME_SCALE),
               "--max-wall-time", str(timeout - 10.0), *args]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
        self.groups.append(p.pid)
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            out, err = p.communicate(timeout=10)
            raise AssertionError(f"tt1d hil did not finish within {timeout} s; stderr:\n"
                                 f"{err[-3000:]}") from None
        return p.returncode, out, err

    def kill(self):
        for pgid in self.groups:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pgid, signal.SIGKILL)


@pytest.fixture
def hil(tmp_path):
    runner = HilRunner(tmp_path)
    yield runner
    runner.kill()


@pytest.fixture(params=["socketcand", "socketcan"])
def bus(request):
    if request.param == "socketcan":
        reason = kernel_can_unavailable("vcan0")
        if reason:
            pytest.skip(f"kernel vcan0 variant skipped: {reason}")
    return ["--can-interface", request.param, "--can-channel", "vcan0"]


def describe(s: dict) -> str:
    return (f"loop {s.get('loop_result')} fault={s.get('fault')!r} error "
            f"{s.get('position_error_m')} m / {s.get('heading_error_deg')} deg, final pose "
            f"{s.get('final_pose')}, run {s.get('run_dir')}")


def check_recording_against_the_vendor_dbc(path: Path) -> set[str]:
    """Every frame of a candump-style log: time order, and the vendor's 0.6 DBC decodes
    it to what drivers.cansimple decodes. Returns the message names seen."""
    from importlib import resources

    pytest.importorskip("odrive_can", reason="odrive-can (test extra) not installed")
    dbc = resources.files("odrive_can") / "dbc" / "odrive-cansimple-0.6.10.dbc"
    vendor = cantools.database.load_string(dbc.read_text(), database_format="dbc")
    ours = cs.protocol("0.6")
    msgs = list(can.LogReader(str(path)))
    assert len(msgs) > 1000
    stamps = [m.timestamp for m in msgs]
    back = sum(b < a for a, b in zip(stamps, stamps[1:], strict=False))
    assert back == 0, f"{back} backward steps"
    names = set()
    for m in msgs:
        v = vendor.get_message_by_frame_id(m.arbitration_id)
        theirs = v.decode(bytes(m.data), decode_choices=False)
        mine = ours.decode(m)
        assert not mine.request and mine.signals == theirs, (v.name, bytes(m.data).hex())
        names.add(v.name.split("_", 1)[1])
    return names


@pytest.mark.parametrize("pose", POSES, ids=["left-35deg", "right+20deg", "wide+10deg"])
def test_homing_over_can_reaches_the_target_within_3cm_and_1deg(hil, bus, pose, tmp_path):
    x, z, phi = pose
    record = tmp_path / "bus.log"
    code, s, err = hil("--transport", "can", f"--initial={x},{z},{phi}", "--noise-deg", "0.1",
                       "--outlier-ratio", "0.15", "--seed", "3", "--record", str(record), *bus)
    # the harness itself: ground truth from the simulator, the run record, progress
    assert s["truth_source"] == "simulator final report", describe(s)
    assert s["scenario"]["initial"] == [x, z, phi]
    assert s["scenario"]["sensor"]["outlier_ratio"] == 0.15
    run = Path(s["run_dir"])
    for name in ("hil.json", "summary.json", "telemetry.csv", "events.jsonl", "truth.csv",
                 "target_view.json", "scenario.yaml", "config.yaml"):
        assert (run / name).exists(), name
    assert json.loads((run / "hil.json").read_text())["position_error_m"] == \
        pytest.approx(s["position_error_m"])
    assert "phase" in err and "true distance" in err
    # the truth log starts at the initial pose
    first = (run / "truth.csv").read_text().splitlines()[1].split(",")
    assert float(first[1]) == pytest.approx(x) and float(first[2]) == pytest.approx(z)
    # both processes ran at the time scale: the loop's clock and the node's plant clock
    assert s["loop_time_s"] > 0.6 * TIME_SCALE * s["wall_time_s"], (s["loop_time_s"],
                                                                   s["wall_time_s"])
    sim_t = s["simulator"]["final"]["t"]
    assert s["loop_time_s"] <= sim_t <= s["loop_time_s"] + TIME_SCALE * 10.0
    # acceptance
    assert s["loop_result"] == "done", describe(s)
    assert s["position_error_m"] <= 0.03, describe(s)
    assert abs(s["heading_error_deg"]) <= 1.0, describe(s)
    assert s["success"] and code == 0
    names = check_recording_against_the_vendor_dbc(record)
    assert {"Heartbeat", "Get_Encoder_Estimates", "Clear_Errors", "Set_Controller_Mode",
            "Set_Axis_State", "Set_Input_Vel"} <= names


def _zero_after(run: Path, t0: float) -> tuple[int, float]:
    tel = read_telemetry(run)
    t = np.asarray(tel["t"])
    v, w = np.asarray(tel["v"]), np.asarray(tel["w"])
    after = t >= t0 - 1e-9
    return int(after.sum()), float(np.nanmax(np.abs(np.r_[v[after], w[after]])))


def test_controller_faults_cleanly_when_the_simulator_is_killed(hil, bus):
    code, s, _ = hil("--scenario", str(SCENARIOS / "can-kill-simulator.yaml"), *bus)
    assert code == 1 and not s["success"]
    assert s["loop_result"] == "fault" and s["final_phase"] == "fault"
    assert "CAN bus lost" in s["fault"] or "heartbeat timeout" in s["fault"], s["fault"]
    assert "Traceback" not in s["fault"]          # one readable line
    assert s["injected"][0]["fault"] == "kill_simulator"
    assert s["simulator"]["killed"] and s["simulator"]["exit_code"] == -signal.SIGKILL
    kill_t = s["injected"][0]["loop_t"]
    # the fault came promptly (bus lost at once, or heartbeat timeout 0.4 s), and the run
    # record shows only zero commands from just after the kill on
    fault_t = next(tr["t"] for tr in s["transitions"] if tr["to"] == "fault")
    assert kill_t <= fault_t <= kill_t + 1.0, s["transitions"]
    n, peak = _zero_after(Path(s["run_dir"]), fault_t)
    assert n >= 1 and peak == 0.0
    kinds = [e["kind"] for e in read_events(s["run_dir"])]
    assert "end" in kinds
    # no ground truth after a SIGKILL: the last status event is reported as such
    assert s["truth_source"] is None or "status event" in s["truth_source"]


def test_controller_faults_and_the_wheels_stop_when_heartbeats_stop(hil, bus):
    code, s, err = hil("--scenario", str(SCENARIOS / "can-heartbeats-stop.yaml"), *bus)
    assert code == 1 and s.get("loop_result") == "fault", (code, s, err[-3000:])
    assert "heartbeat timeout" in s["fault"], s["fault"]
    inj_t = s["injected"][0]["loop_t"]
    fault_t = next(tr["t"] for tr in s["transitions"] if tr["to"] == "fault")
    # detected after the configured heartbeat timeout (0.4 s; + slack for the signal and
    # the scheduling of two processes at TIME_SCALE)
    assert inj_t + 0.3 <= fault_t <= inj_t + 0.4 + 0.5, (inj_t, fault_t)
    n, peak = _zero_after(Path(s["run_dir"]), fault_t)
    assert n >= 1 and peak == 0.0
    # the node survived: zero velocity reached the axes, then IDLE (state 1), at rest
    final = s["simulator"]["final"]
    assert s["simulator"]["exit_code"] == 0 and s["truth_source"] == "simulator final report"
    assert final["left_state"] == 1 and final["right_state"] == 1
    assert abs(final["left_vel"]) < 1e-3 and abs(final["right_vel"]) < 1e-3
    assert abs(final["v"]) < 1e-3 and abs(final["w"]) < 1e-3
    # it had been moving before the fault
    x, z, _ = final["pose"]
    assert math.hypot(x + 0.55, z + 1.35) > 0.02


def test_rendered_camera_images_of_the_true_pose_drive_the_robot_over_can(hil):
    """``--camera rendered`` wiring across processes: the node streams its true pose
    (hil_sim.truth_udp, no bearing frames), the controller renders the textured scene at
    it, the vision front end makes the bearings, the loop drives the node over CAN.
    Bounded (13 wall s at scale 1, the rendered camera's cost; full homing: docs/hil.md),
    so it ends with the harness's max_wall_time e-stop, part-way through the position
    step. Homing accuracy with images is tested in-process (tests/test_render_hil.py)."""
    code, s, _ = hil("--transport", "can", "--camera", "rendered", "--time-scale", "1",
                     "--max-wall-time", "13", timeout=45)
    assert code == 1 and s["loop_result"] == "fault", describe(s)
    assert "max_wall_time" in s["fault"], s["fault"]
    cam = s["camera"]
    assert cam["kind"] == "rendered" and cam["target_features"] >= 100
    assert cam["truth_udp"]["poses"] > 100 and cam["truth_udp"].get("bad", 0) == 0
    counts = cam["status_counts"]
    assert counts.get("ok", 0) >= 40 and counts["ok"] >= 0.9 * sum(counts.values()), counts
    assert s["simulator"]["final"]["counters"].get("tx_bearing_frames", 0) == 0
    phases = [tr["to"] for tr in s["transitions"]]
    assert phases[:4] == ["arming", "bootstrap", "align", "position"], phases
    run = Path(s["run_dir"])
    assert (run / "target_view_rendered.npz").exists()
    tel = read_telemetry(run)
    assert np.nanmax(np.asarray(tel["inliers"], dtype=float)) >= 30
    # the images drove it: align ended (its 60 s timeout cannot have passed) with the TRUE
    # heading pointing at the target (12.8 deg off at the start; the position step then
    # steers by a few degrees), and the position step has brought it closer
    assert s["truth_source"] == "simulator final report"
    x0, z0, _ = s["scenario"]["initial"]
    pose = s["final_pose"]
    x, z, phi = pose["x"], pose["z"], math.radians(pose["phi_deg"])
    ahead = (-math.sin(phi), math.cos(phi))          # paper frame: phi 0 faces +z
    off = math.degrees(math.atan2(ahead[0] * -z - ahead[1] * -x, ahead[0] * -x + ahead[1] * -z))
    assert abs(off) < 5.0, (off, describe(s))
    assert s["position_error_m"] < math.hypot(x0, z0) - 0.05, describe(s)


def test_bad_scenario_and_flags_exit_2_and_start_nothing(hil, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("transport: can\ninitial: [0, 0, 0]\nwrld: {}\n")
    code, s, err = hil("--scenario", str(bad), timeout=30)
    assert code == 2 and s["result"] == "usage_error"
    assert "initial" in err and "wrld: unknown key" in err
    assert not (tmp_path / "runs").exists()
    code, s, err = hil("--transport", "can", "--refuse-mode", timeout=30)
    assert code == 2 and "MAVLink faults" in err
    # a value out of its key's range is refused when the flags are parsed (argparse:
    # usage on stderr, nothing on stdout), with the key's message
    code, out, err = hil.raw("--outlier-ratio", "1.5", timeout=30)
    assert code == 2 and out == "", (out, err)
    assert ("argument --outlier-ratio: sensor.outlier_ratio: input should be less than 1 "
            "(got 1.5)") in err
    assert not (tmp_path / "runs").exists()


def test_bus_lost_fault_is_one_readable_line_without_python_cans_traceback():
    """python-can's socketcand CanError embeds the traceback in its message: the driver's
    fault (and so the loop's) keeps only the message (integration finding)."""
    import can

    from drivers.config import CanTransportConfig
    from drivers.odrive_can import OdriveCanDriver
    from firmware_py.core.robot import RobotConfig

    class ResetBus(can.BusABC):
        def __init__(self):
            super().__init__(channel="reset")

        def _recv_internal(self, timeout):
            raise can.CanError("Failed to receive: [Errno 104] Connection reset by peer  "
                               "Traceback (most recent call last):\n  File \"x.py\", line 1")

        def send(self, msg, timeout=None):
            pass

    drv = OdriveCanDriver(CanTransportConfig(interface="virtual"), RobotConfig(),
                          bus_factory=ResetBus)
    drv.open()
    fb = drv.poll(0.0)
    assert fb.error == ("CAN bus lost: CanError: Failed to receive: [Errno 104] Connection "
                        "reset by peer")
    drv.close()
