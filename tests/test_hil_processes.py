"""The processes of `tt1d hil` (issue 15, items 4, 5, 7): a start failure reports the
simulator's own error; a SIGKILLed controller leaves the simulator running long enough
for the base watchdog to stop the wheels, its logs end up in the run record and no
work directory is left behind; a full disk still gives the result and keeps the logs.

Cross-process tests are marked ``hil``; every wait is bounded and the process groups
they start are killed in teardown. Durations here (2 cores, loaded): the start
failures ~2 s each, the SIGKILL test ~12 s, the full-disk test ~15 s.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from firmware_py.app.hil.artefacts import save_run_record
from firmware_py.app.hil.processes import SimulatorProcess, SimulatorStartError
from hil_sim.handoff import ORPHAN_TIMEOUT, Orphan, move_files, write_handoff
from hil_sim.odrive_axis import AxisState, firmware_model
from hil_sim.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]
TIME_SCALE = 3.0


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def _alive(pid: int) -> bool:
    """Running (not a zombie): the simulator is not our child, init reaps it."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _wait(predicate, timeout: float, step: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


class Controller:
    """``tt1d hil`` in its own process group, its stderr collected line by line."""

    def __init__(self, tmp_path: Path, *args: str):
        cmd = [sys.executable, "-m", "firmware_py.app.cli", "hil", "--run-root",
               str(tmp_path / "runs"), "--time-scale", str(TIME_SCALE), *args]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line)

    def find(self, needle: str) -> str | None:
        return next((ln for ln in list(self.lines) if needle in ln), None)

    def kill_group(self):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)


@pytest.fixture
def controllers():
    started: list[Controller] = []
    yield started
    for c in started:
        c.kill_group()
        with contextlib.suppress(subprocess.TimeoutExpired):
            c.proc.wait(5.0)


# ------------------------------------------------------------------- start failures
@pytest.mark.hil
def test_a_simulator_that_dies_at_start_is_reported_with_its_own_error(tmp_path):
    sim = SimulatorProcess(["hil_sim.no_such_simulator"], tmp_path)
    with pytest.raises(SimulatorStartError) as info:
        sim.wait_ready(20.0)
    text = str(info.value)
    assert "exited during start-up (exit code 1)" in text, text
    assert "No module named hil_sim.no_such_simulator" in text, text
    assert not info.value.bad_config
    assert not sim.alive()


@pytest.mark.hil
def test_tt1d_hil_start_failure_names_the_simulators_reason_and_leaks_nothing(tmp_path):
    before = set(Path("/tmp").glob("tt1d-hil-*"))
    record = tmp_path / "bus.unknown"            # python-can has no writer for it
    r = subprocess.run([sys.executable, "-m", "firmware_py.app.cli", "hil", "--run-root",
                        str(tmp_path / "runs"), "--record", str(record)], cwd=ROOT,
                       env=_env(), capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2, r.stderr[-3000:]
    assert "I/O operation on closed file" not in r.stderr
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert "the simulator exited during start-up (exit code 2)" in r.stderr, r.stderr[-3000:]
    assert f"cannot record the bus to {record}" in r.stderr
    assert "unknown log format" in r.stderr
    assert "hil can: error" in r.stdout                     # the result line still comes
    assert set(Path("/tmp").glob("tt1d-hil-*")) <= before


# ------------------------------------------------------------------- handing over
def test_files_move_across_file_systems_and_a_failed_copy_keeps_the_source(tmp_path):
    src = tmp_path / "work"
    src.mkdir()
    (src / "simulator.stderr").write_text("log\n")
    (src / "truth.csv").write_text("t,x\n")
    dest = tmp_path / "record"
    dest.mkdir()
    pairs = [(src / "simulator.stderr", dest / "simulator.stderr"),
             (src / "missing.csv", dest / "missing.csv"),
             (src / "truth.csv", Path("/proc/1/truth.csv"))]
    errors = move_files(pairs)
    assert (dest / "simulator.stderr").read_text() == "log\n"
    assert not (src / "simulator.stderr").exists()
    assert not (dest / "missing.csv").exists()
    assert len(errors) == 1 and errors[0].startswith("truth.csv -> /proc/1/truth.csv")
    assert (src / "truth.csv").read_text() == "t,x\n"       # kept where it was


def test_a_record_that_cannot_be_written_is_reported_not_raised(tmp_path):
    workdir = tmp_path / "work"
    workdir.mkdir()
    (workdir / "simulator.stderr").write_text("the simulator's log\n")
    (workdir / "truth.csv").write_text("t,x\n0,1\n")
    blocker = tmp_path / "record"
    blocker.write_text("a regular file where the run record should be\n")
    errors = save_run_record(blocker, workdir, Scenario(), {"result": "success"})
    names = sorted(e.split(" ", 1)[0] for e in errors)
    assert names == ["hil.json", "scenario.yaml", "simulator.stderr", "truth.csv"], errors
    assert (workdir / "simulator.stderr").read_text() == "the simulator's log\n"
    assert (workdir / "truth.csv").is_file()


def test_the_orphan_hands_over_only_when_its_parent_is_gone(tmp_path):
    harness = tmp_path / "work"
    harness.mkdir()
    (harness / "simulator.stderr").write_text("log\n")
    record = tmp_path / "record"
    record.mkdir()
    write_handoff(harness, [(harness / "simulator.stderr", record / "simulator.stderr")])
    orphan = Orphan(harness_dir=harness)
    orphan.finish()                                 # the parent (pytest) is alive
    assert (harness / "simulator.stderr").is_file() and not (record / "simulator.stderr").exists()
    orphan.parent = -1                              # as after a reparenting
    orphan.finish()
    assert (record / "simulator.stderr").read_text() == "log\n"
    assert not harness.exists()


# ------------------------------------------------------------------- controller SIGKILL
@pytest.mark.hil
def test_sigkilled_controller_the_simulator_survives_and_its_watchdog_stops_the_wheels(
        tmp_path, controllers):
    c = Controller(tmp_path, "--max-wall-time", "40")
    controllers.append(c)
    assert _wait(lambda: c.find("phase position") or c.proc.poll() is not None, 40.0), \
        "".join(c.lines)[-3000:]
    assert c.proc.poll() is None, "".join(c.lines)[-3000:]
    line = c.find("simulator pid ")
    assert line, "".join(c.lines)[-3000:]
    sim_pid = int(line.split("simulator pid ", 1)[1].split(",")[0])
    workdir = Path(os.readlink(f"/proc/{sim_pid}/cwd"))
    assert workdir.name.startswith("tt1d-hil-")
    (run_dir,) = (tmp_path / "runs").iterdir()
    time.sleep(0.5)                                 # driving in the position step

    c.proc.send_signal(signal.SIGKILL)              # the controller only, not its group
    c.proc.wait(10.0)
    time.sleep(2.0)                                 # > the status period: stdout broke
    assert _alive(sim_pid), "the simulator died with its controller"
    wall_budget = ORPHAN_TIMEOUT / TIME_SCALE + 20.0
    assert _wait(lambda: not _alive(sim_pid), wall_budget), "the simulator did not exit"
    assert _wait(lambda: not workdir.exists(), 5.0), sorted(workdir.iterdir())

    for name in ("simulator.stderr", "simulator.stdout", "truth.csv", "node.yaml",
                 "target_view.json"):
        assert (run_dir / name).is_file(), (name, sorted(p.name for p in run_dir.iterdir()))
    stderr = (run_dir / "simulator.stderr").read_text()
    assert "events: stdout lost (BrokenPipeError" in stderr, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    lost_t = float(stderr.split("orphan: stdout lost at t=", 1)[1].split(" ", 1)[0])
    events = [json.loads(ln) for ln in stderr.splitlines() if ln.startswith("{")]
    final = next(e for e in events if e["event"] == "exit")
    watchdog = firmware_model("0.6").watchdog_error
    for side in ("left", "right"):
        assert final[f"{side}_state"] == int(AxisState.IDLE), final
        assert final[f"{side}_error"] & watchdog, final
        assert abs(final[f"{side}_vel"]) < 1e-3, final
    assert final["t"] >= lost_t + ORPHAN_TIMEOUT - 0.1, (final["t"], lost_t)

    rows = (run_dir / "truth.csv").read_text().splitlines()
    head = rows[0].split(",")
    table = [dict(zip(head, map(float, r.split(",")), strict=True)) for r in rows[1:]]
    moving = [r["t"] for r in table if abs(r["left_vel"]) + abs(r["right_vel"]) > 1e-3]
    assert moving, "the wheels never turned"
    assert moving[-1] > lost_t - 2.0 * TIME_SCALE, (moving[-1], lost_t)   # driving at the kill
    # the watchdog (0.5 s after the last command) and the 30 ms decay, within the
    # status period (0.5 wall s) it took to notice the broken stdout
    assert moving[-1] <= lost_t + 1.0, (moving[-1], lost_t)
    assert table[-1]["t"] >= lost_t + ORPHAN_TIMEOUT - 0.5


# ------------------------------------------------------------------- disk full
@pytest.fixture
def small_fs(tmp_path):
    """A 256 KiB tmpfs: room for the run record's first files, full within seconds."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)],
                       capture_output=True, text=True, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.hil
def test_disk_full_the_result_is_printed_and_the_simulator_logs_are_kept(small_fs):
    cmd = [sys.executable, "-m", "firmware_py.app.cli", "hil", "--run-root", str(small_fs),
           "--time-scale", str(TIME_SCALE), "--max-wall-time", "8"]
    p = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = p.communicate(timeout=90)
    finally:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGKILL)
    r = subprocess.CompletedProcess(cmd, p.returncode, out, err)
    assert r.returncode == 1, (r.stdout, r.stderr[-3000:])
    assert "hil can: " in r.stdout, (r.stdout, r.stderr[-3000:])
    assert "run record (incomplete): " in r.stdout, r.stdout
    assert "shutil" not in r.stderr and "Traceback (most recent call last)" not in r.stderr
    kept = r.stdout.split("simulator logs kept in ", 1)[1].strip().splitlines()[0]
    try:
        kept_dir = Path(kept)
        assert (kept_dir / "simulator.stderr").is_file() or \
            (Path(r.stdout.split("run record (incomplete): ", 1)[1].split()[0])
             / "simulator.stderr").is_file()
        assert (kept_dir / "hil.json").is_file()
        summary = json.loads((kept_dir / "hil.json").read_text())
        assert summary["record_errors"] and summary["work_dir_kept"] == kept
        assert any("No space left on device" in e for e in summary["record_errors"])
    finally:
        shutil.rmtree(kept, ignore_errors=True)
