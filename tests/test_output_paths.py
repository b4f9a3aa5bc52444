"""Output paths are checked before a command starts (issue 15): ``--record``, ``--plot``,
``--out``, ``--run-root`` of `tt1d hil`, `simulate`, `report`, `campaign` and `run`. An
unwritable one is exit 2 with one line naming the option and the path; nothing runs.

The tests run as root, for whom permission bits do not stop a write: the unwritable
paths are under /proc, below a regular file, or on a full file system (a 1 MiB tmpfs
filled up; skipped where this process may not mount one).
"""

from __future__ import annotations

import contextlib
import errno
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from firmware_py.app import cli
from firmware_py.app.output_paths import (
    PROBE_PREFIX,
    OutputPathError,
    check_output_dir,
    check_output_file,
)
from firmware_py.runtime.records import TELEMETRY_COLUMNS, RunRecord

FAST = 30.0     # wall s: a refused command starts nothing, so this is a generous bound


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def tt1d(capsys, monkeypatch):
    """Run ``tt1d ARGS`` in this process (`firmware_py.app.cli.main`); (Result, wall
    s). The commands' logging set-up is undone afterwards (tests/conftest.py)."""

    def run(*args: str, cwd: Path | None = None) -> tuple[Result, float]:
        if cwd is not None:
            monkeypatch.chdir(cwd)
        capsys.readouterr()
        t0 = time.monotonic()
        try:
            code = cli.main(list(args))
        except SystemExit as exc:
            code = exc.code
        out, err = capsys.readouterr()
        return Result(code, out, err), time.monotonic() - t0

    return run


@pytest.fixture
def blocked(tmp_path) -> Path:
    """A directory path below a regular file: unwritable for anyone."""
    f = tmp_path / "regular-file"
    f.write_text("in the way\n")
    return f / "out"


@pytest.fixture
def full_dir(tmp_path):
    """A directory on a full 1 MiB tmpfs (ENOSPC on the first byte written)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                       capture_output=True, text=True, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        with open(mnt / "filler", "wb", buffering=0) as fh, contextlib.suppress(OSError):
            while True:
                fh.write(b"\0" * 65536)
                fh.flush()
        with pytest.raises(OSError) as info, open(mnt / "probe", "wb") as fh:
            fh.write(b"\0" * 8192)
            fh.flush()
        assert info.value.errno == errno.ENOSPC
        (mnt / "probe").unlink(missing_ok=True)
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _run_record(root: Path) -> Path:
    record = RunRecord.create(root, {}, threaded=False, mcap=False)
    for i in range(3):
        record.cycle({c: 0.0 for c in TELEMETRY_COLUMNS} | {"t": i / 30, "phase": "align"})
    record.close({"result": "done"})
    return record.path


def _refused(r: Result, seconds: float, option: str, path) -> None:
    assert r.returncode == 2, (option, path, r.returncode, r.stderr[-2000:])
    assert f"{option} {path}: cannot write there" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    assert seconds < FAST


# ---------------------------------------------------------------------------- the helper
def test_the_check_leaves_nothing_behind_and_names_the_option(tmp_path, blocked):
    target = tmp_path / "a" / "b" / "c"
    assert check_output_dir(target, "--out") == target
    assert not (tmp_path / "a").exists()          # the directories it made are gone again
    existing = tmp_path / "existing"
    existing.mkdir()
    check_output_dir(existing, "--out")
    assert list(existing.iterdir()) == []         # no probe file left
    assert check_output_file(tmp_path / "x" / "bus.log", "--record") == tmp_path / "x" / "bus.log"
    assert not (tmp_path / "x").exists()
    for path in ("/proc/1/tt1d-out", blocked, blocked / "deeper"):
        with pytest.raises(OutputPathError, match=f"--out {path}: cannot write there"):
            check_output_dir(path, "--out")
    with pytest.raises(OutputPathError, match="it is a directory"):
        check_output_file(existing, "--record")
    with pytest.raises(OutputPathError, match="--record /proc/1/x.log: cannot write there"):
        check_output_file("/proc/1/x.log", "--record")


def test_a_full_disk_is_caught_by_the_probe(full_dir):
    with pytest.raises(OutputPathError, match="No space left on device"):
        check_output_dir(full_dir / "runs", "--run-root")
    assert not any(p.name.startswith(PROBE_PREFIX) for p in full_dir.iterdir())
    assert not (full_dir / "runs").exists()


# ---------------------------------------------------------------------------- commands
@pytest.mark.parametrize("option", ["--record", "--run-root"])
def test_hil_refuses_an_unwritable_output_before_starting(tmp_path, option, tt1d):
    path = "/proc/1/x.log" if option == "--record" else "/proc/1/tt1d-runs"
    before = set(Path("/tmp").glob("tt1d-hil-*"))
    extra = [] if option == "--run-root" else ["--run-root", str(tmp_path / "runs")]
    r, s = tt1d("hil", option, path, *extra)
    _refused(r, s, option, path)
    assert not (tmp_path / "runs").exists()
    assert set(Path("/tmp").glob("tt1d-hil-*")) <= before      # no work directory made


def test_hil_refuses_a_record_below_a_regular_file(tmp_path, blocked, tt1d):
    r, s = tt1d("hil", "--record", str(blocked / "bus.log"), "--run-root",
                str(tmp_path / "runs"))
    _refused(r, s, "--record", blocked / "bus.log")


@pytest.mark.parametrize("option", ["--plot", "--record"])
def test_simulate_refuses_an_unwritable_directory_before_the_run(blocked, option, tt1d):
    r, s = tt1d("simulate", "--duration", "100000", option, str(blocked))
    _refused(r, s, option, blocked)
    assert r.stdout == ""                                     # no result: nothing ran


def test_report_refuses_an_unwritable_out(tmp_path, blocked, tt1d):
    run_dir = _run_record(tmp_path / "runs")
    r, s = tt1d("report", str(run_dir), "--out", str(blocked))
    _refused(r, s, "--out", blocked)
    assert not (run_dir / "plots").exists()


def test_run_refuses_an_unwritable_run_root(tmp_path, blocked, tt1d):
    for path in ("/proc/1/tt1d-runs", str(blocked)):
        r, s = tt1d("run", "--run-root", path, "--max-cycles", "3", cwd=tmp_path)
        _refused(r, s, "--run-root", path)
        assert "run starting" not in r.stderr


def test_campaign_refuses_an_unwritable_out(tmp_path, blocked, tt1d):
    r, s = tt1d("campaign", "ci-room", "--out", str(blocked))
    _refused(r, s, "--out", blocked)


def test_every_command_refuses_a_full_disk(tmp_path, full_dir, tt1d):
    run_dir = _run_record(tmp_path / "runs")
    out = full_dir / "out"
    cases = [
        ("--run-root", ["hil", "--run-root", str(out)]),
        ("--record", ["hil", "--record", str(out / "bus.log"), "--run-root",
                      str(tmp_path / "hil-runs")]),
        ("--plot", ["simulate", "--plot", str(out)]),
        ("--record", ["simulate", "--record", str(out)]),
        ("--out", ["report", str(run_dir), "--out", str(out)]),
        ("--run-root", ["run", "--run-root", str(out), "--max-cycles", "3"]),
        ("--out", ["campaign", "ci-room", "--out", str(out)]),
    ]
    for option, args in cases:
        r, s = tt1d(*args, cwd=tmp_path)
        path = out / "bus.log" if args[0] == "hil" and option == "--record" else out
        _refused(r, s, option, path)
