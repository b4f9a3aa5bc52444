"""`tt1d run` as a process: SIGTERM / SIGINT stop it cleanly with a zero command as the
last one sent, SIGUSR1 is an e-stop (exit 1); also the in-process sim end to end."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_py.app.config import load_config
from firmware_py.app.report import report_main
from firmware_py.core.clock import SimClock
from firmware_py.runtime.records import read_telemetry

ROOT = Path(__file__).resolve().parent.parent


def write_config(tmp_path: Path) -> Path:
    cfg = tmp_path / "run.yaml"
    cfg.write_text(
        "controller: {tau: 12.0, metric_normaliser: 1.5}\n"
        "transport:\n  kind: sim\n  initial_pose: [-0.55, -1.35, -35.0]\n"
        "  world: {landmarks: 40, min_radius: 1.5, max_radius: 6.0, clearance: 0.3}\n"
        f"logging:\n  root_dir: {tmp_path / 'runs'}\n  lock_file: {tmp_path / 'lock'}\n"
        "  flush_interval: 0.2\n")
    return cfg


@pytest.fixture
def proc(tmp_path):
    procs = []

    def start(cfg):
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        p = subprocess.Popen([sys.executable, "-m", "firmware_py", "run", "--config", str(cfg),
                              "--journald"], cwd=tmp_path, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.communicate(timeout=10)


def wait_rows(runs: Path, n: int, timeout: float = 60.0) -> Path:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for d in runs.glob("*-run*"):
            try:
                if len(read_telemetry(d)["t"]) >= n:
                    return d
            except (OSError, ValueError, KeyError):
                pass
        time.sleep(0.1)
    raise AssertionError(f"no run record with {n} rows in {timeout} s")


@pytest.mark.parametrize("sig,code,result", [(signal.SIGTERM, 0, "stopped"),
                                             (signal.SIGINT, 0, "stopped"),
                                             (signal.SIGUSR1, 1, "fault")])
def test_signal_sends_zero_then_exits(tmp_path, proc, sig, code, result):
    p = proc(write_config(tmp_path))
    run_dir = wait_rows(tmp_path / "runs", 30)     # about 1 s of 30 Hz cycles
    p.send_signal(sig)
    out, err = p.communicate(timeout=30)
    assert p.returncode == code, err
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["result"] == result
    cols = read_telemetry(run_dir)
    assert cols["v"][-1] == 0.0 and cols["w"][-1] == 0.0   # last command sent: zero
    assert any(v != 0.0 for v in cols["v"] if v == v)       # it was moving before
    if sig == signal.SIGUSR1:
        assert "e-stop" in summary["fault"]
    else:
        assert summary["stop_cause"] == signal.Signals(sig).name
    # journald format: every stderr line starts with a syslog priority prefix
    lines = [ln for ln in err.splitlines() if ln]
    assert lines and all(ln.startswith("<") and ln[1].isdigit() for ln in lines)
    # the record renders
    assert report_main(type("A", (), {"run_dir": str(run_dir), "out": None})) == 0
    assert sorted(f.name for f in (run_dir / "plots").iterdir()) == [
        "estimate.png", "outputs.png", "tensor.png", "timing.png", "velocity.png"]


def test_in_process_sim_runs_the_real_controller_and_estimator(tmp_path):
    from firmware_py.app.wiring import build_loop

    cfg = load_config(write_config(tmp_path))
    clock = SimClock(0.0)
    built = build_loop(cfg, clock=clock, record_threaded=False)
    res = built.loop.run(max_cycles=300)          # 10 s of simulated time, no sleeping
    phases = [str(t.target) for t in res.transitions]
    assert phases[:3] == ["arming", "bootstrap", "align"], res.transitions
    assert res.fault is None and res.overruns == 0
    x, z, phi = built.transport.truth()
    # the simulated robot moved (bootstrap arc) and turned towards the target (align)
    assert abs(x + 0.55) + abs(z + 1.35) > 0.01 and abs(phi - math.radians(-35.0)) > 0.1
    summary = json.loads((built.record.path / "summary.json").read_text())
    assert summary["result"] == "stopped" and summary["cycles"] == 300


def test_report_rejects_a_non_run_directory(tmp_path, capsys):
    assert report_main(type("A", (), {"run_dir": str(tmp_path), "out": None})) == 2
    (tmp_path / "telemetry.csv").write_text("t,phase\n1.0,x,extra\n2,y\n3,z,w\n")
    assert report_main(type("A", (), {"run_dir": str(tmp_path), "out": None})) == 2
    assert "cannot read" in capsys.readouterr().err
