"""``--live``: the Foxglove WebSocket server on the run record's channels
(`firmware_py.app.live`). A client (bench/foxglove_client.py, RFC 6455 over a socket)
receives serverInfo, the advertisements and the messages; a client that never reads
neither blocks the record nor the other clients; the address, the loopback bind and the
exit codes of ``tt1d run``. Every connection is to 127.0.0.1 and bounded in time."""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from firmware_py.app.cli import main as cli_main
from firmware_py.app.config import validate_config
from firmware_py.app.live import (
    LiveError,
    LiveServer,
    add_live_argument,
    parse_address,
    start_live,
)
from firmware_py.app.wiring import build_loop
from firmware_py.core.clock import SimClock
from firmware_py.core.schema import parse_yaml
from firmware_py.data import data_file
from firmware_py.runtime.mcap_read import read_mcap_telemetry
from firmware_py.runtime.records import RunRecord, read_telemetry
from firmware_py.runtime.telemetry_channels import TOPICS

ROOT = Path(__file__).resolve().parents[1]
PACE = 1000.0   # loop cycles per wall second in the stuck-client test (max loop.rate_hz)
TIMEOUT = 10.0   # s for any one wait on the server


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


fc = _load("foxglove_client")


def sim_config(tmp_path, **logging):
    data = parse_yaml(data_file("default.yaml").read_text(encoding="utf-8"))
    data["logging"].update({"root_dir": str(tmp_path / "runs"), **logging})
    return validate_config(data)


@pytest.fixture
def served(tmp_path):
    """A sim loop on a simulated clock, its record, and a live server on a free port."""
    built = build_loop(sim_config(tmp_path), clock=SimClock(0.0))
    server = start_live(built.record, ("127.0.0.1", 0))
    yield built, server
    server.stop()
    if not built.record.closed:
        built.loop.finish()


def test_a_client_gets_server_info_advertisements_and_messages(served):
    built, server = served
    client = fc.connect("127.0.0.1", server.port, timeout=TIMEOUT, min_channels=len(TOPICS))
    try:
        assert client.server_info["op"] == "serverInfo" and client.server_info["name"] == "tt1d"
        declared = {t.name: t for t in TOPICS}
        advertised = {ch["topic"]: ch for ch in client.channels.values()}
        assert set(advertised) == set(declared)
        for topic, ch in advertised.items():
            assert ch["schemaName"] == declared[topic].schema_name
            json_topic = isinstance(declared[topic].schema, dict)
            assert ch["encoding"] == ("json" if json_topic else "protobuf")
            if json_topic:
                assert json.loads(ch["schema"]) == declared[topic].schema
        built.loop.run(max_cycles=60)
        got = []
        client.read_until(lambda op: op["op"] == "message" and op["topic"] == "/tt1d/cmd_vel"
                          and got.append(json.loads(op["payload"])) is None
                          and got[-1]["cycle"] == 59, TIMEOUT)
        cycles = [p["cycle"] for p in got]
        assert cycles == sorted(cycles) and cycles[-1] == 59
        assert client.out_of_order == 0
        assert {"/tt1d/tensor", "/tt1d/truth", "/tt1d/bearings"} <= set(client.counts)
    finally:
        client.close()


def test_a_client_that_never_reads_blocks_neither_the_record_nor_other_clients(served):
    built, server = served
    stuck = fc.connect("127.0.0.1", server.port, timeout=TIMEOUT, rcvbuf=4096,
                       min_channels=len(TOPICS))
    reader = fc.connect("127.0.0.1", server.port, timeout=TIMEOUT, min_channels=len(TOPICS))
    seen: list[int] = []
    stop = threading.Event()

    def read():
        def note(op):
            if op["op"] == "message" and op["topic"] == "/tt1d/cmd_vel":
                seen.append(json.loads(op["payload"])["cycle"])
            return stop.is_set()
        with contextlib.suppress(TimeoutError, OSError, fc.ProtocolError):
            reader.read_until(note, 60.0)

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    try:
        # ~17 MB of messages (the cycles after done are recorded too): far more than the
        # stuck client's socket buffers hold, so a server that waited for it would stall
        # the record's writer here
        # at most PACE cycles per wall second, the fastest loop a configuration allows
        # (loop.rate_hz <= 1000): the record's writer keeps up with any real-time loop,
        # but an unpaced loop on virtual time outran it (6000 cycles in 3.2 s filled its
        # queue whatever the clients did)
        loop, clock, n = built.loop, built.loop.clock, 6000
        t0 = time.monotonic()
        for k in range(n):
            loop.run_cycle(clock.now(), clock.now())
            clock.advance(loop.period)
            ahead = t0 + k / PACE - time.monotonic()
            if ahead > 0.0:
                time.sleep(ahead)
        loop.finish()
        elapsed = time.monotonic() - t0
        deadline = time.monotonic() + TIMEOUT
        while (not seen or seen[-1] != n - 1) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert seen and seen[-1] == n - 1, "the reading client stopped getting messages"
        assert elapsed < 120.0
        cols, truncated = read_mcap_telemetry(built.record.path)
        assert truncated is None and len(cols["t"]) == n
        assert len(read_telemetry(built.record.path)["t"]) == n
    finally:
        stop.set()
        stuck.close()
        reader.close()
        thread.join(5.0)


def test_stopping_the_server_is_bounded_while_a_stuck_client_is_connected(tmp_path):
    rec = RunRecord.create(tmp_path, {}, threaded=False)
    server = LiveServer(rec.telemetry.context, "127.0.0.1", 0)
    stuck = fc.connect("127.0.0.1", server.port, timeout=TIMEOUT, rcvbuf=4096,
                       min_channels=len(TOPICS))
    try:
        for k in range(3000):                 # megabytes queued towards the stuck client
            rec.cycle({"t": 0.02 * k, "cycle": k, "phase": "idle" + "x" * 2000})
        t0 = time.monotonic()
        server.stop(timeout=1.0)
        assert time.monotonic() - t0 < 3.0
    finally:
        stuck.close()
        rec.close({"result": "stopped"})


def test_the_default_address_is_loopback_and_addresses_parse():
    assert parse_address("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_address(":9000") == ("127.0.0.1", 9000)
    assert parse_address("9001") == ("127.0.0.1", 9001)
    assert parse_address("[::1]:9002") == ("::1", 9002)
    assert parse_address("0.0.0.0:0") == ("0.0.0.0", 0)  # noqa: S104 - parsing only
    for bad in ("host:", "host:port", "127.0.0.1:70000", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_address(bad)
    parser = argparse.ArgumentParser()
    add_live_argument(parser)
    assert parser.parse_args(["--live"]).live == ("127.0.0.1", 8765)
    assert parser.parse_args([]).live is None


def _listening(port: int) -> list[str]:
    """Local addresses (hex, /proc/net/tcp*) of the LISTEN sockets on ``port``."""
    out = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.rsplit(":", 1)
            if int(p, 16) == port and state == "0A":
                out.append(addr)
    return out


def test_the_server_binds_the_loopback_interface_only(tmp_path):
    rec = RunRecord.create(tmp_path, {}, threaded=False)
    try:
        server = LiveServer(rec.telemetry.context, "127.0.0.1", 0)
        try:
            addrs = _listening(server.port)
            if not addrs:
                pytest.skip("no /proc/net/tcp to inspect")
            assert addrs == ["0100007F"]          # 127.0.0.1, little-endian hex
            assert server.url == f"ws://127.0.0.1:{server.port}"
        finally:
            server.stop()
    finally:
        rec.close({"result": "stopped"})


def test_a_taken_port_is_a_live_error(tmp_path):
    rec = RunRecord.create(tmp_path, {}, threaded=False)
    try:
        first = LiveServer(rec.telemetry.context, "127.0.0.1", 0)
        try:
            with pytest.raises(LiveError, match="cannot serve live"):
                LiveServer(rec.telemetry.context, "127.0.0.1", first.port)
        finally:
            first.stop()
        with pytest.raises(LiveError, match="logging.record"):
            start_live(None, ("127.0.0.1", 0))
    finally:
        rec.close({"result": "stopped"})


# ----------------------------------------------------------------------------- tt1d run
def _config_file(tmp_path, **logging) -> Path:
    data = parse_yaml(data_file("default.yaml").read_text(encoding="utf-8"))
    data["logging"].update({"root_dir": str(tmp_path / "runs"),
                            "lock_file": str(tmp_path / "tt1d.lock"), **logging})
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_tt1d_run_live_serves_the_run_and_stops_on_sigint(tmp_path):
    cfg = _config_file(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "firmware_py.app.cli", "run", "--config",
                             str(cfg), "--live", "127.0.0.1:0", "--max-cycles", "3000"],
                            cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        port = None
        deadline = time.monotonic() + 30.0
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            m = re.search(r"live: ws://127\.0\.0\.1:(\d+)", line)
            port = int(m.group(1)) if m else None
        assert port, "tt1d run did not announce its live server"
        client = fc.connect("127.0.0.1", port, timeout=TIMEOUT, min_channels=5)
        try:
            op = client.read_until(lambda op: op["op"] == "message"
                                   and op["topic"] == "/tt1d/timing", TIMEOUT)
            assert "jitter_ms" in json.loads(op["payload"])
        finally:
            client.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err[-2000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    (run_dir,) = (tmp_path / "runs").iterdir()
    cols, truncated = read_mcap_telemetry(run_dir)
    assert truncated is None and len(cols["t"]) == len(read_telemetry(run_dir)["t"]) > 0


def test_tt1d_run_live_without_a_record_is_exit_2_and_a_taken_port_exit_1(tmp_path, capsys):
    cfg = _config_file(tmp_path, record=False)
    assert cli_main(["run", "--config", str(cfg), "--live", "--max-cycles", "5"]) == 2
    assert "--live needs the run record" in capsys.readouterr().err
    rec = RunRecord.create(tmp_path / "other", {}, threaded=False)
    blocker = LiveServer(rec.telemetry.context, "127.0.0.1", 0)
    try:
        cfg = _config_file(tmp_path)
        code = cli_main(["run", "--config", str(cfg), "--live", f"127.0.0.1:{blocker.port}",
                         "--max-cycles", "5"])
        assert code == 1
    finally:
        blocker.stop()
        rec.close({"result": "stopped"})
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert json.loads((run_dir / "summary.json").read_text())["result"] == "not started"
    with pytest.raises(SystemExit) as exc:
        cli_main(["run", "--live", "nowhere:port"])
    assert exc.value.code == 2


# ----------------------------------------------------------------------------- bench
def test_loop_bench_with_a_stuck_live_client_runs_and_reports(capsys):
    bench = _load("loop")
    assert bench.main(["--duration", "1", "--live-client", "stuck", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["live_client"] == "stuck" and out["cycles"] == 50 and out["mcap_bytes"] > 0
    assert out["fault"] is None and out["ab"] is None


def test_loop_bench_alternates_a_reading_client_and_compares_the_jitter(capsys):
    bench = _load("loop")
    assert bench.main(["--duration", "2", "--live-client", "read", "--alternate", "0.5",
                       "--json"]) == 0
    ab = json.loads(capsys.readouterr().out)["ab"]
    assert ab["connected"]["cycles"] >= 20 and ab["disconnected"]["cycles"] >= 20
    assert ab["connected"]["cycles"] + ab["disconnected"]["cycles"] == 100
    assert ab["p99_change_ms"] == pytest.approx(ab["connected"]["p99_ms"]
                                                - ab["disconnected"]["p99_ms"])
    assert bench.connected_intervals(["on 1.0", "off 2.5", "on 3.0"]) == [(1.0, 2.5),
                                                                          (3.0, math.inf)]
    with pytest.raises(SystemExit):
        bench.main(["--alternate", "1"])
