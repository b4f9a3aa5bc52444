"""One message instead of a raw traceback (issue 15, item 9): a non-UTF-8 ``tt1d hil
--config``, ``tt1d simulate --plot`` to a directory that cannot be written (refused
before the simulation), ``tt1d report --out`` that cannot be written (said so, not
"cannot read the run record"), and a lost socketcand bus: one line, no python-can
traceback, the counters kept.

Unwritable paths are unwritable for root too (the tests run as root): under /proc, or
below a regular file.
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from drivers.config import CanTransportConfig
from drivers.odrive_can import OdriveCanDriver
from firmware_py.core.robot import RobotConfig
from firmware_py.runtime.records import TELEMETRY_COLUMNS, RunRecord

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 60.0


def tt1d(*args: str, timeout: float = TIMEOUT) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "firmware_py.app.cli", *args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout,
                          check=False)


def test_non_utf8_hil_config_is_one_message_and_exit_2(tmp_path):
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes("loop:\n  rate_hz: 30  # caf\xe9\n".encode("latin-1"))
    r = tt1d("hil", "--config", str(bad), "--run-root", str(tmp_path / "runs"))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert str(bad) in r.stderr and "UTF-8" in r.stderr
    assert not (tmp_path / "runs").exists()


def test_simulate_plot_to_an_unwritable_directory_is_refused_before_the_run(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory\n")
    for target in ("/proc/1/tt1d-plots", str(blocker / "plots")):
        t0 = time.monotonic()
        # a long simulation: refused before it runs, or the test's timeout fails it
        r = tt1d("simulate", "--duration", "100000", "--plot", target, timeout=30.0)
        assert r.returncode == 2, (target, r.stderr)
        assert "Traceback" not in r.stderr, r.stderr
        assert f"--plot {target}" in r.stderr and "cannot write there" in r.stderr
        assert r.stdout == ""
        assert time.monotonic() - t0 < 30.0


def _run_record(root: Path) -> Path:
    record = RunRecord.create(root, {}, threaded=False, mcap=False)
    for i in range(5):
        record.cycle({c: 0.0 for c in TELEMETRY_COLUMNS} | {"t": i / 30, "phase": "align"})
    record.close({"result": "done"})
    return record.path


def test_report_to_an_unwritable_directory_says_it_cannot_write(tmp_path):
    run_dir = _run_record(tmp_path / "runs")
    r = tt1d("report", str(run_dir), "--out", "/proc/1/tt1d-plots")
    assert r.returncode == 2
    assert "--out /proc/1/tt1d-plots: cannot write there" in r.stderr, r.stderr
    assert "cannot read" not in r.stderr and "Traceback" not in r.stderr
    # the default RUN_DIR/plots, blocked by a regular file of that name
    (run_dir / "plots").write_text("in the way\n")
    r = tt1d("report", str(run_dir))
    assert r.returncode == 2
    assert f"{run_dir / 'plots'}: cannot write there" in r.stderr, r.stderr
    assert "cannot read" not in r.stderr and "Traceback" not in r.stderr
    # and a writable --out works
    r = tt1d("report", str(run_dir), "--out", str(tmp_path / "plots"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "plots" / "velocity.png").is_file()


class ResettingSocketcand:
    """A socketcand server on 127.0.0.1 that greets (the driver's probe, then
    python-can's client), opens the bus in raw mode, then resets the connection (RST):
    a server that died under its client."""

    def __init__(self, reset_after: float = 0.2):
        self.reset_after = reset_after
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(10.0)
        self.port = self.sock.getsockname()[1]
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        try:
            probe, _ = self.sock.accept()          # make_bus's greeting probe
            probe.sendall(b"< hi >")
            probe.close()
            conn, _ = self.sock.accept()           # python-can's client
            conn.settimeout(5.0)
            conn.sendall(b"< hi >")
            for _ in range(2):                     # < open can0 >, < rawmode >
                conn.recv(64)
                conn.sendall(b"< ok >")
            time.sleep(self.reset_after)
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            conn.close()                           # RST
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc
        finally:
            self.sock.close()


def test_lost_socketcand_bus_is_one_line_without_python_cans_traceback(caplog):
    server = ResettingSocketcand()
    cfg = CanTransportConfig(interface="socketcand", host="127.0.0.1", port=server.port,
                             channel="can0", connect_timeout=2.0)
    drv = OdriveCanDriver(cfg, RobotConfig())
    caplog.set_level(logging.DEBUG)
    try:
        drv.open()
        deadline = time.monotonic() + 10.0
        fb = drv.poll(0.0)
        while drv.counters["bus_lost"] == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
            fb = drv.poll(time.monotonic())
    finally:
        drv.close()
    server.thread.join(5.0)
    assert server.error is None, server.error
    assert drv.counters["bus_lost"] == 1, dict(drv.counters)
    assert fb.error.startswith("CAN bus lost: CanError: Failed to receive:"), fb.error
    assert "\n" not in fb.error and "Traceback" not in fb.error
    texts = [r.getMessage() for r in caplog.records]
    assert not [t for t in texts if "Traceback" in t], texts
    assert not [r for r in caplog.records
                if r.name.startswith("can.") and r.levelno >= logging.ERROR], texts
