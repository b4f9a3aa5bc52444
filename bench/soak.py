"""Soak: back-to-back time-scaled HIL homings under hostile traffic, in one controller
process, with its records checked and its memory watched.

Each run is one `tt1d hil` run (`firmware_py.app.hil.run`: the simulator in its own
process, the firmware loop in this one) from a random room-scale start, alternating CAN
(socketcand on 127.0.0.1) and MAVLink (UDP on 127.0.0.1). While a run drives, an
injector thread, every ``--inject-period`` wall seconds, sends in turn:

* bearing garbage: random datagrams to the controller's bearing port;
* a bearing spoof: valid frames from a foreign socket, seq 0xFFFFFFFF, random bearings;
* a flood on the link: MAVLink, datagrams from many source ports to the controller's
  MAVLink port; CAN, malformed and foreign frames from a second socketcand client.

One run (the ``--restart-run``-th) has its simulator SIGKILLed mid-run: the controller
must fault, and the next run starts a new simulator (the restart). Nothing else is
expected to fault.

Checked per run: the run record is complete (``summary.json`` finalised, one telemetry
row per loop cycle, ``run.mcap`` readable); a lost or torn record is a failure. Memory:
resident set size of this process after each run; growth is measured from the end of
the warm-up runs (imports, compiled kernels, first sockets) to the end.

Verdict (exit 0 only if all hold): no record lost, no unexpected exception, the killed
run faulted, RSS growth <= 10 %. Homing success under the injected traffic is reported,
not required. Usage::

    python bench/soak.py                    # >= 2 simulated hours (about 30 min here)
    python bench/soak.py --ci --json        # about 80 s, what tests/test_soak.py runs
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import math
import os
import random
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.bearing_udp import encode_frame  # noqa: E402
from firmware_py.app import hil  # noqa: E402
from firmware_py.app.hil.run import HilRun, plan_run  # noqa: E402
from firmware_py.core.frames import BearingFrame  # noqa: E402
from firmware_py.runtime.records import read_telemetry  # noqa: E402

GOAL_RSS_GROWTH = 0.10
WARMUP_RUNS = 2
SPOOF_SEQ = 0xFFFFFFFF


def rss_bytes() -> int:
    """Resident set size of this process, bytes (Linux /proc)."""
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def random_start(rng: random.Random, r_min: float, r_max: float) -> tuple[float, float, float]:
    """(x m, z m, phi deg): uniform over the annulus area, any heading."""
    r = math.sqrt(rng.uniform(r_min ** 2, r_max ** 2))
    a = rng.uniform(-math.pi, math.pi)
    return r * math.cos(a), r * math.sin(a), rng.uniform(-180.0, 180.0)


def _socketcand_open(s: socket.socket, channel: str) -> None:
    """The socketcand handshake up to rawmode (docs/can.md), bounded to 1 s per reply."""
    def expect(token: bytes) -> None:
        buf = b""
        deadline = time.monotonic() + 1.0
        while token not in buf:
            if time.monotonic() > deadline:
                raise TimeoutError(f"socketcand: no {token!r} (got {buf[-60:]!r})")
            chunk = s.recv(256)
            if not chunk:
                raise ConnectionError("socketcand closed the connection")
            buf += chunk
    expect(b"< hi >")
    s.sendall(f"< open {channel} >".encode("ascii"))
    expect(b"< ok >")
    s.sendall(b"< rawmode >")
    expect(b"< ok >")


class Burster:
    """Hostile traffic bursts on 127.0.0.1, bounded in size; each method sends one burst.
    Runs in its own process (`worker_main`), as an attacker would: it competes with the
    controller for the CPU, not for the controller's interpreter lock."""

    def __init__(self, rng: random.Random):
        self.rng = rng
        self.sent: Counter = Counter()

    def bearing_garbage(self, port: int, n: int = 200) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(n):
                s.sendto(self.rng.randbytes(self.rng.randrange(0, 400)), ("127.0.0.1", port))
                self.sent["bearing_garbage"] += 1

    def bearing_spoof(self, port: int, n: int = 50) -> None:
        ids = np.arange(30, dtype=np.int64)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(n):
                bearings = np.array([self.rng.uniform(-math.pi, math.pi) for _ in ids])
                frame = BearingFrame.create(ids, bearings, stamp=0.0, seq=SPOOF_SEQ)
                s.sendto(encode_frame(frame), ("127.0.0.1", port))
                self.sent["bearing_spoof"] += 1

    def mavlink_flood(self, port: int, ports: int = 200, per_port: int = 10) -> None:
        for _ in range(ports):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for _ in range(per_port):
                    # half with MAVLink v2's start byte, half noise
                    head = b"\xfd" if self.rng.random() < 0.5 else b""
                    s.sendto(head + self.rng.randbytes(self.rng.randrange(8, 120)),
                             ("127.0.0.1", port))
                    self.sent["mavlink_flood"] += 1

    def can_garbage(self, port: int, channel: str, left: int, right: int,
                    n: int = 200) -> None:
        """Frames a broken device could put on the bus: foreign node ids with any command,
        and our axes' status ids (heartbeat, encoder) with the wrong length. Never a
        well-formed command to our axes (that would be a second master, not garbage)."""
        with socket.create_connection(("127.0.0.1", port), timeout=1.0) as s:
            s.settimeout(1.0)
            _socketcand_open(s, channel)
            for _ in range(n):
                if self.rng.random() < 0.5:
                    arb = (self.rng.randrange(40, 63) << 5) | self.rng.randrange(0, 32)
                    data = self.rng.randbytes(self.rng.randrange(0, 9))
                else:
                    cmd = self.rng.choice([0x01, 0x09])  # heartbeat, encoder estimates
                    arb = (self.rng.choice((left, right)) << 5) | cmd
                    data = self.rng.randbytes(self.rng.randrange(0, 7))  # both need 8
                hexdata = " ".join(f"{b:02X}" for b in data)
                s.sendall(f"< send {arb:03X} {len(data)} {hexdata} >".encode("ascii"))
                self.sent["can_garbage"] += 1


def worker_main(seed: int) -> int:
    """The burst process: one JSON request per stdin line (``[method, *args]``), one JSON
    reply per line (``{"sent": {...}}`` or ``{"error": "..."}``)."""
    burster = Burster(random.Random(seed))
    for line in sys.stdin:
        method, *params = json.loads(line)
        before = Counter(burster.sent)
        try:
            getattr(burster, method)(*params)
            reply = {"sent": dict(burster.sent - before)}
        except OSError as exc:
            reply = {"error": f"{method}: {type(exc).__name__}"}
        print(json.dumps(reply), flush=True)
    return 0


class Injector(threading.Thread):
    """Every ``period`` wall seconds, one burst against the running `HilRun` (in turn:
    bearing garbage, bearing spoof, link flood), sent by the burst process."""

    def __init__(self, run: HilRun, period: float, worker: subprocess.Popen):
        super().__init__(name="soak-injector", daemon=True)
        self.hil = run
        self.period = period
        self.worker = worker
        self.sent: Counter = Counter()
        self.errors: Counter = Counter()
        self._halt = threading.Event()
        self._k = 0   # bursts sent so far: which kind is next
        self.target_gone = 0   # bursts refused because the simulator had ended

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=10.0)

    def _request(self) -> list | None:
        plan, k = self.hil.plan, self._k
        kind = ("bearing_garbage", "bearing_spoof", "link_flood")[k % 3]
        if kind != "link_flood":
            return [kind, plan.bearing_port]
        if self.hil.sc.transport == "mavlink":
            return ["mavlink_flood", plan.mavlink_port]
        built = self.hil.built
        cfg = getattr(getattr(built.transport, "driver", None), "config", None) if built else None
        if getattr(cfg, "port", None) is None:
            return None  # the controller is not connected yet
        return ["can_garbage", cfg.port, cfg.channel, cfg.left_node_id, cfg.right_node_id]

    def run(self) -> None:
        while not self._halt.wait(self.period):
            request = self._request()
            self._k += 1
            if request is None:
                continue
            sim = self.hil.sim                 # the simulator this burst is aimed at
            self.worker.stdin.write(json.dumps(request) + "\n")
            self.worker.stdin.flush()
            reply = json.loads(self.worker.stdout.readline() or '{"error": "burst process gone"}')
            self.sent.update(reply.get("sent", {}))
            if "error" in reply:
                if self._ended(sim):
                    self.target_gone += 1     # the run's simulator has ended (or was killed)
                else:
                    self.errors[reply["error"]] += 1

    def _ended(self, sim, grace_s: float = 1.0) -> bool:
        """True when the simulator a refused burst was aimed at is gone, replaced, or exits
        within ``grace_s`` wall s (a simulator closes its socket before it exits)."""
        end = time.monotonic() + grace_s
        while True:
            if sim is None or sim is not self.hil.sim or not sim.alive():
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.05)


def check_record(run_dir: Path | None, cycles: int | None) -> str | None:
    """None when the run record is complete, else what is wrong with it."""
    if run_dir is None:
        return "no run record"
    try:
        summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return f"summary.json: {type(exc).__name__}: {exc}"
    if summary.get("result") in (None, "running"):
        return f"summary.json not finalised: result {summary.get('result')!r}"
    try:
        rows = len(read_telemetry(run_dir).get("t", []))
    except (OSError, ValueError) as exc:
        return f"telemetry.csv: {type(exc).__name__}: {exc}"
    if cycles is not None and rows != cycles:
        return f"telemetry.csv has {rows} rows for {cycles} cycles"
    mcap = run_dir / "run.mcap"
    try:
        with open(mcap, "rb") as fh:
            head = fh.read(8)
            fh.seek(-8, os.SEEK_END)
            tail = fh.read(8)
    except OSError as exc:
        return f"run.mcap: {type(exc).__name__}: {exc}"
    if head[:5] != b"\x89MCAP" or tail[:5] != b"\x89MCAP":
        return "run.mcap is not a complete MCAP file (no closing magic)"
    return None


def _hil_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="tt1d")
    hil.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(["hil", *argv])


@dataclass
class Soak:
    """Back-to-back runs and what they add up to."""

    time_scale: float
    seed: int
    inject_period: float
    restart_run: int
    root: Path
    r_min: float = 0.8
    r_max: float = 2.0
    progress: object = sys.stderr
    runs: list = field(default_factory=list)
    rss: list = field(default_factory=list)
    injected: Counter = field(default_factory=Counter)
    inject_errors: Counter = field(default_factory=Counter)
    counters: Counter = field(default_factory=Counter)
    simulated: float = 0.0
    bursts_after_end: int = 0   # link bursts refused because the run's simulator had ended

    def __post_init__(self):
        self.rng = random.Random(self.seed)

    def execute(self, sim_seconds: float, max_wall: float) -> dict:
        """Runs until ``sim_seconds`` simulated or ``max_wall`` wall seconds; the report."""
        logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
        wall0 = time.monotonic()
        worker = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--burst-worker",
             "--seed", str(self.rng.randrange(2 ** 31))],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            while self.simulated < sim_seconds and time.monotonic() - wall0 < max_wall:
                self.one_run(len(self.runs), worker)
        finally:
            worker.stdin.close()
            try:
                worker.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait()
        return self.report(time.monotonic() - wall0)

    def one_run(self, i: int, worker: subprocess.Popen) -> None:
        """One HIL homing under injection: its row, its record check, the RSS after it."""
        transport = "can" if i % 2 == 0 else "mavlink"
        x, z, phi = random_start(self.rng, self.r_min, self.r_max)
        run_root = self.root / f"run-{i:04d}"
        argv = ["--transport", transport, f"--initial={x:.3f},{z:.3f},{phi:.2f}",
                "--seed", str(self.rng.randrange(2 ** 31)), "--noise-deg", "0.2",
                "--outlier-ratio", "0.1", "--time-scale", f"{self.time_scale:g}",
                "--run-root", str(run_root)]
        killed = i == self.restart_run
        if killed:
            argv += ["--kill-simulator-at", "8"]
        row = {"run": i, "transport": transport, "start": [x, z, phi], "killed": killed}
        t0 = time.monotonic()
        run = injector = None
        try:
            run = HilRun(plan_run(_hil_args(argv)), progress_stream=io.StringIO())
            injector = Injector(run, self.inject_period, worker)
            injector.start()
            code, s = run.execute()
            injector.stop()
            row.update(exit_code=code, success=bool(s.get("success")),
                       loop_result=s.get("loop_result"), fault=s.get("fault"),
                       position_error_m=s.get("position_error_m"),
                       loop_time_s=s.get("loop_time_s"), cycles=s.get("cycles"))
            row["record"] = check_record(Path(s["run_dir"]) if s.get("run_dir") else None,
                                         s.get("cycles"))
            self.counters.update({k: v for k, v in (s.get("counters") or {}).items()
                                  if isinstance(v, int)})
            self.simulated += float(s.get("loop_time_s") or 0.0)
        except Exception as exc:  # noqa: BLE001 - a soak reports, it does not stop
            row.update(exception=f"{type(exc).__name__}: {exc}", success=False)
        finally:
            if injector is not None:
                injector.stop()
                self.injected.update(injector.sent)
                self.inject_errors.update(injector.errors)
                self.bursts_after_end += injector.target_gone
            if run is not None:
                run.close()
        row["wall_s"] = time.monotonic() - t0
        self.runs.append(row)
        shutil.rmtree(run_root, ignore_errors=True)
        self.rss.append(rss_bytes())
        if self.progress is not None:
            print(f"soak: run {i} {transport} {row.get('loop_result')} "
                  f"err {row.get('position_error_m')} record {row.get('record') or 'ok'} "
                  f"rss {self.rss[-1] / 2**20:.1f} MiB, simulated {self.simulated:.0f} s",
                  file=self.progress, flush=True)

    def report(self, wall_s: float) -> dict:
        runs, rss = self.runs, self.rss
        base = rss[min(WARMUP_RUNS, len(rss)) - 1] if rss else 0
        growth = (rss[-1] - base) / base if base else math.nan
        records_lost = [r for r in runs if r.get("record")]
        exceptions = [r for r in runs if r.get("exception")]
        killed = [r for r in runs if r["killed"]]
        unexpected = [r for r in runs if not r["killed"] and r.get("loop_result") == "fault"]
        verdict = {
            "no_record_lost": not records_lost,
            "no_exception": not exceptions,
            "restart_faulted": bool(killed) and all(r.get("loop_result") == "fault"
                                                    for r in killed),
            "rss_growth_ok": len(rss) > WARMUP_RUNS and growth <= GOAL_RSS_GROWTH,
        }
        return {
            "runs": len(runs), "simulated_s": self.simulated, "wall_s": wall_s,
            "time_scale": self.time_scale, "seed": self.seed,
            "success": sum(1 for r in runs if r.get("success")),
            "faults": sum(1 for r in runs if r.get("loop_result") == "fault"),
            "unexpected_faults": [{k: r.get(k) for k in ("run", "transport", "start", "fault")}
                                  for r in unexpected],
            "records_lost": [{"run": r["run"], "why": r["record"]} for r in records_lost],
            "exceptions": [{"run": r["run"], "why": r["exception"]} for r in exceptions],
            "injected": dict(self.injected), "inject_errors": dict(self.inject_errors),
            "bursts_after_simulator_end": self.bursts_after_end,
            "counters": dict(self.counters),
            "rss_mib": {"after_warmup": base / 2**20,
                        "final": rss[-1] / 2**20 if rss else None,
                        "max": max(rss) / 2**20 if rss else None},
            "rss_growth": growth, "goal_rss_growth": GOAL_RSS_GROWTH,
            "verdict": verdict, "ok": all(verdict.values()),
            "per_run": runs,
        }


def print_table(r: dict) -> None:
    rows = [
        ("runs", r["runs"]), ("simulated (s)", f"{r['simulated_s']:.0f}"),
        ("wall (s)", f"{r['wall_s']:.0f}"), ("homed within tolerance", r["success"]),
        ("faults (all)", r["faults"]), ("unexpected faults", len(r["unexpected_faults"])),
        ("records lost", len(r["records_lost"])), ("exceptions", len(r["exceptions"])),
        ("RSS after warm-up (MiB)", f"{r['rss_mib']['after_warmup']:.1f}"),
        ("RSS final (MiB)", f"{r['rss_mib']['final']:.1f}" if r["rss_mib"]["final"] else "-"),
        ("RSS growth", f"{100 * r['rss_growth']:.1f} % (goal <= "
                       f"{100 * r['goal_rss_growth']:.0f} %)"),
    ]
    rows += [(f"injected {k}", v) for k, v in sorted(r["injected"].items())]
    rows += [(f"counter {k}", v) for k, v in sorted(r["counters"].items()) if v]
    rows += [(f"verdict {k}", v) for k, v in r["verdict"].items()]
    for name, value in rows:
        print(f"{name:<40} {value!s:>20}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim-hours", type=float, default=2.0, help="simulated time to cover")
    ap.add_argument("--time-scale", type=float, default=5.0,
                    help="simulated s per wall s (5: the base's 0.4 s heartbeat timeout is 80 ms "
                         "of wall time)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--inject-period", type=float, default=0.5, help="wall s between bursts")
    ap.add_argument("--restart-run", type=int, default=3,
                    help="the run whose simulator is killed mid-run")
    ap.add_argument("--max-wall", type=float, default=3 * 3600.0, help="wall-time bound, s")
    ap.add_argument("--ci", action="store_true",
                    help="about 60 s: 4 simulated minutes, restart in run 2")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--burst-worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.burst_worker:
        return worker_main(args.seed)
    sim_seconds = args.sim_hours * 3600.0
    restart, max_wall = args.restart_run, args.max_wall
    if args.ci:
        sim_seconds, restart, max_wall = 330.0, 2, 150.0
    with tempfile.TemporaryDirectory(prefix="tt1d-soak-") as tmp:
        r = Soak(time_scale=args.time_scale, seed=args.seed, inject_period=args.inject_period,
                 restart_run=restart, root=Path(tmp)).execute(sim_seconds, max_wall)
    if args.json:
        print(json.dumps(r, default=str))
    else:
        print_table(r)
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
