"""A run record that cannot be written: disk full (Linux /dev/full: ENOSPC on write), a
writer too slow for its bounded queue. The robot stops (``logging.on_write_error: stop``)
or runs on unrecorded (``continue``); the summary is finalised; no thread dies; ``tt1d
run`` exits 1 with the message."""

from __future__ import annotations

import argparse
import json
import logging
import os
import threading
import time
from pathlib import Path

import pytest
from test_loop_support import Rig, ScriptedController

from firmware_py.app.run import run_main
from firmware_py.runtime import records
from firmware_py.runtime.phases import Phase
from firmware_py.runtime.records import RunRecord, read_telemetry

FULL = [(0.0, "bootstrap"), (1.0, "align"), (2.0, "position"), (3.0, "orientation")]
WAIT_S = 5.0   # wall-clock bound on waiting for the writer thread

pytestmark = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")


class Disk:
    """An opener for `RunRecord` that opens the real files and can fill the disk: `fill`
    points the open file descriptors of every file it opened at /dev/full (each later
    write fails with ENOSPC), by itself once ``capacity`` bytes went to telemetry.csv;
    ``full_at_open`` names files that are symlinks to /dev/full before they are opened."""

    def __init__(self, full_at_open=(), capacity: int | None = None):
        self.full_at_open = set(full_at_open)
        self.capacity = capacity
        self.files: dict[str, object] = {}
        self.used = 0

    def __call__(self, path: Path, mode: str):
        if path.name in self.full_at_open:
            path.symlink_to("/dev/full")
            mode = mode.replace("x", "w")
        fh = records.open_record_file(path, mode)
        self.files[path.name] = fh
        return _Counted(fh, self) if path.name == "telemetry.csv" else fh

    def fill(self) -> None:
        full = os.open("/dev/full", os.O_WRONLY)
        try:
            for fh in self.files.values():
                if not fh.closed:
                    os.dup2(full, fh.fileno())
        finally:
            os.close(full)


class _Counted:
    """A file that tells its `Disk` how much was written to it."""

    def __init__(self, fh, disk: Disk):
        self._fh, self._disk = fh, disk

    def write(self, data):
        disk = self._disk
        disk.used += len(data)
        if disk.capacity is not None and disk.used > disk.capacity:
            disk.capacity = None
            disk.fill()
        return self._fh.write(data)

    def __getattr__(self, name):
        return getattr(self._fh, name)


@pytest.fixture
def thread_errors(monkeypatch):
    """Exceptions that ended a thread (none may)."""
    seen = []
    monkeypatch.setattr(threading, "excepthook", seen.append)
    return seen


def wait_for(condition, what: str):
    end = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def record_errors(caplog):
    return [r for r in caplog.records if r.name == "tt1d.records" and r.levelno >= logging.ERROR]


def test_disk_full_during_a_run_stops_the_robot_and_the_summary_says_why(
        tmp_path, caplog, thread_errors):
    disk = Disk()
    rec = RunRecord.create(tmp_path, {"test": 1}, flush_interval=0.05, opener=disk)
    rig = Rig(ScriptedController(FULL), record=rec)
    rig.until(Phase.ALIGN)
    rec.flush()
    rows_before = len(read_telemetry(rec.path)["t"])
    disk.fill()
    end = time.monotonic() + WAIT_S
    while rec.lost is None and time.monotonic() < end:   # the writer notices at its flush
        res = rig.step()
        assert res.phase is Phase.ALIGN
        time.sleep(0.01)
    assert rec.lost == "record lost: disk full"
    res = rig.step()                                     # the next cycle: zero and fault
    assert res.phase is Phase.FAULT and rig.supervisor.fault == "record lost: disk full"
    assert rig.sent_zero_at(res.t) and rig.base.stops == 1
    result = rig.loop.finish()
    assert result.result == "fault" and result.exit_code == 1
    summary = json.loads((rec.path / "summary.json").read_text())
    assert summary["result"] == "fault" and summary["fault"] == "record lost: disk full"
    assert summary["record_lost"] == "record lost: disk full"
    assert summary["counters"]["record.write_errors"] == 1
    assert result.counters["record.write_errors"] == 1
    assert len(read_telemetry(rec.path)["t"]) >= rows_before   # what was written stays
    assert rec.summary_written and not rec._thread.is_alive()
    assert thread_errors == []
    errors = record_errors(caplog)
    assert len(errors) == 1 and "No space left on device" in errors[0].getMessage()
    assert not [r for r in caplog.records if r.exc_info]      # no traceback anywhere
    assert not [r for r in caplog.records if r.name.startswith("foxglove")]


def test_disk_full_with_continue_runs_on_unrecorded_and_counts_it(
        tmp_path, caplog, thread_errors):
    disk = Disk()
    rec = RunRecord.create(tmp_path, {}, flush_interval=0.05, opener=disk,
                           on_write_error="continue")
    rig = Rig(ScriptedController(FULL, done_at=4.0), record=rec)
    rig.until(Phase.BOOTSTRAP)
    disk.fill()
    wait_for(lambda: rig.step() and rec.lost is not None, "the write error")
    res = rig.until(Phase.DONE)                          # the run goes on to its end
    assert res.phase is Phase.DONE and rig.supervisor.fault is None
    assert not rec.stop_on_loss and rec.lost == "record lost: disk full"
    result = rig.loop.finish()
    assert result.result == "done" and result.exit_code == 0
    assert result.counters["record.write_errors"] == 1
    assert result.counters["record.unrecorded_rows"] > 0
    summary = json.loads((rec.path / "summary.json").read_text())
    assert summary["result"] == "done" and summary["record_lost"] == "record lost: disk full"
    assert summary["counters"]["record.unrecorded_rows"] == result.counters[
        "record.unrecorded_rows"]
    assert len(record_errors(caplog)) == 1 and thread_errors == []


def test_an_mcap_on_a_full_disk_is_a_lost_record_without_a_warning_per_message(
        tmp_path, caplog, thread_errors):
    rec = RunRecord.create(tmp_path, {}, opener=Disk(full_at_open={"run.mcap"}))
    assert (rec.path / "run.mcap").resolve() == Path("/dev/full")
    assert rec.lost == "record lost: disk full"          # the MCAP's start failed
    rig = Rig(ScriptedController(FULL), record=rec)
    res = rig.step()
    assert res.phase is Phase.FAULT and rig.sent_zero_at(res.t)
    rig.loop.finish()
    assert json.loads((rec.path / "summary.json").read_text())["fault"] == rec.lost
    assert len(record_errors(caplog)) == 1
    assert not [r for r in caplog.records if r.name.startswith("foxglove")]
    assert thread_errors == []


class StuckFile:
    """A file whose writes wait until `release` (a disk that hangs), at most WAIT_S."""

    def __init__(self, fh):
        self._fh = fh
        self.released = threading.Event()
        self.released.set()

    def write(self, data):
        self.released.wait(WAIT_S)
        return self._fh.write(data)

    def __getattr__(self, name):
        return getattr(self._fh, name)


def test_a_writer_too_slow_for_the_bounded_queue_drops_rows_and_stops_the_robot(
        tmp_path, thread_errors):
    stuck = {}

    def opener(path, mode):
        fh = records.open_record_file(path, mode)
        if path.name == "telemetry.csv":
            fh = stuck["csv"] = StuckFile(fh)
        return fh

    rec = RunRecord.create(tmp_path, {}, opener=opener, queue_size=8, mcap=False)
    stuck["csv"].released.clear()                        # the disk hangs from here on
    rig = Rig(ScriptedController(FULL), record=rec)
    faulted = None
    for _ in range(30):                                  # the writer takes one row, then waits
        res = rig.step()
        if res.phase is Phase.FAULT:
            faulted = res
            break
    assert faulted is not None, "a full queue must stop the robot"
    assert rec.lost == "record lost: writer too slow (queue of 8 items full)"
    assert rig.supervisor.fault == rec.lost and rig.sent_zero_at(faulted.t)
    dropped = rec.counters["dropped_rows"]
    assert dropped >= 1 and rec._queue.qsize() <= 8      # bounded: never more queued
    stuck["csv"].released.set()
    result = rig.loop.finish()
    summary = json.loads((rec.path / "summary.json").read_text())
    assert summary["fault"] == rec.lost and summary["counters"]["record.dropped_rows"] >= dropped
    assert result.counters["record.dropped_rows"] >= dropped
    rows = len(read_telemetry(rec.path)["t"])
    assert rows == rig.loop.cycles - result.counters["record.dropped_rows"]
    assert thread_errors == []


def test_a_summary_that_cannot_be_written_is_said_on_stderr(tmp_path, capsys):
    rec = RunRecord.create(tmp_path, {}, threaded=False, mcap=False)
    os.symlink("/dev/full", rec.path / "summary.json.tmp")
    logging.getLogger("tt1d.records").addHandler(handler := logging.StreamHandler())
    try:
        rec.close({"result": "done"})
    finally:
        logging.getLogger("tt1d.records").removeHandler(handler)
    assert not rec.summary_written
    assert "cannot write summary.json" in capsys.readouterr().err
    assert json.loads((rec.path / "summary.json").read_text()) == {"result": "running"}


# --------------------------------------------------------------------------- tt1d run
def run_args(tmp_path, on_write_error: str, cycles: int = 20) -> argparse.Namespace:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"loop: {{time_scale: 4.0}}\n"
                   f"logging:\n  root_dir: {tmp_path}/runs\n  lock_file: {tmp_path}/lock\n"
                   f"  on_write_error: {on_write_error}\n")
    return argparse.Namespace(config=str(cfg), run_root=None, max_cycles=cycles,
                              journald=False, live=None)


def test_tt1d_run_exits_1_with_the_message_when_the_disk_fills(
        tmp_path, monkeypatch, capsys, thread_errors):
    disk = Disk(capacity=5000)                           # a few rows, then ENOSPC
    monkeypatch.setattr(records, "open_record_file", disk_opener(disk))
    code = run_main(run_args(tmp_path, "stop", cycles=600))
    err = capsys.readouterr().err
    assert disk.capacity is None, "the disk filled during the run"
    assert code == 1
    assert "tt1d run: record lost: disk full" in err
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["result"] == "fault" and summary["exit_code"] == 1
    assert summary["fault"] == "record lost: disk full"
    assert summary["transitions"][-1]["to"] == "fault"
    assert 0 < summary["cycles"] < 600                   # it stopped the run
    assert summary["counters"]["record.write_errors"] == 1
    assert "Traceback" not in err and thread_errors == []


def test_tt1d_run_with_continue_runs_on_unrecorded_and_exits_0(tmp_path, monkeypatch, capsys,
                                                              thread_errors):
    disk = Disk(capacity=5000)
    monkeypatch.setattr(records, "open_record_file", disk_opener(disk))
    code = run_main(run_args(tmp_path, "continue", cycles=150))
    err = capsys.readouterr().err
    assert disk.capacity is None and code == 0
    assert err.count("record lost: disk full") == 1 and "Traceback" not in err
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["result"] == "stopped" and summary["cycles"] == 150
    assert summary["record_lost"] == "record lost: disk full"
    assert summary["counters"]["record.unrecorded_rows"] > 0
    assert thread_errors == []


def disk_opener(disk: Disk):
    real_open = records.open_record_file

    def opener(path, mode):
        disk.files[path.name] = fh = real_open(path, mode)
        return _Counted(fh, disk) if path.name == "telemetry.csv" else fh

    return opener
