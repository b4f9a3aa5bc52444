"""Benchmark of writing run.mcap: the cost per cycle on the record's writer thread and the
file size per minute.

    python bench/mcap_record.py [--duration 60] [--rate 50] [--live-client none|read|stuck]
                                [--json]

First the loop of bench/loop.py (100-landmark paper-scale world, 30 % wrong matches,
real estimator and controller, true pose) runs on a simulated clock for ``--duration``
simulated s and its cycles are captured: each telemetry row, `CycleSnapshot` and event,
exactly as `RunRecord` hands them to the writer thread. Then they are written to a fresh
run.mcap (`McapRecord`) and every cycle's write is timed: messages built, logged,
chunks compressed, the periodic chunk flush, and the close. The cost is CPU time
(`time.thread_time` of the writing thread, and `time.process_time` of the whole
process, SDK threads included), so other load on the machine does not count; the wall
time per cycle is reported beside it. ``--live-client`` also serves the file's channels
live to a client process (bench/foxglove_client.py) that reads every message or never
reads; then the cycles are written at their own pace (``--rate`` Hz of wall time, as the
loop would), not as fast as possible. Goal: <= 0.2 ms of CPU per cycle at 50 Hz.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import numpy as np  # noqa: E402

from firmware_py.app.live import LiveServer  # noqa: E402
from firmware_py.core.clock import SimClock  # noqa: E402
from firmware_py.runtime.mcap_record import McapRecord  # noqa: E402
from firmware_py.runtime.records import MCAP_FLUSH_INTERVAL  # noqa: E402
from firmware_py.runtime.snapshot import CycleSnapshot  # noqa: E402

GOAL_MS = 0.2


def _bench_loop():
    spec = importlib.util.spec_from_file_location("bench_loop", HERE / "loop.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Capture:
    """Stands in for the run record: keeps what `RunRecord` would queue."""

    closed = False
    lost = None            # `RunRecord.lost`: never
    stop_on_loss = True

    def __init__(self, truth):
        self.items: list[tuple] = []
        self.truth = truth            # () -> the true pose, as `RunRecord.attach` takes it
        self.origin: float | None = None

    def counter_snapshot(self) -> dict[str, int]:
        return {}

    def counter_sample(self, t: float, counters: dict) -> None:
        self.items.append(("counters", {"t": t, "counters": dict(counters)}, None))

    def begin(self, origin: float) -> None:
        self.origin = origin

    def cycle(self, row: dict, snapshot: CycleSnapshot) -> None:
        self.items.append(("cycle", row, replace(snapshot, truth=self.truth())))

    def event(self, t: float, kind: str, message: str, **fields) -> None:
        self.items.append(("event", {"t": t, "kind": kind, "message": message, **fields},
                           self.origin))

    def close(self, summary: dict) -> None:
        self.closed = True


def capture(duration: float, rate: float, seed: int = 0) -> tuple[list[tuple], tuple]:
    """(queued items, landmarks (ids, points)) of a run of ``duration`` simulated s."""
    bench = _bench_loop()
    clock = SimClock()
    built = bench.build(clock, duration, rate, 0.0, seed, record=False)
    cap = Capture(built.transport.truth)
    built.loop.record = cap
    built.loop.run(max_cycles=int(round(duration * rate)))
    return cap.items, built.transport.landmarks


def write(items, landmarks, path: Path, live_client: str = "none",
          client_duration: float = 600.0, paced: bool = False) -> dict:
    """Write ``items`` to ``path`` as the writer thread does; per-cycle wall and thread
    CPU times (s), process CPU and close time (s), messages per topic."""
    rec = McapRecord(path, config_yaml="bench: mcap_record\n")
    rec.publisher.set_landmarks(*landmarks)
    server = client = None
    if live_client != "none":
        server = LiveServer(rec.context, "127.0.0.1", 0, name="bench")
        client = _bench_loop().start_client(server.port, live_client, client_duration)
    wall: list[float] = []
    cpu: list[float] = []
    pending = [0.0, 0.0]
    last_flush = 0.0
    process0 = time.process_time()
    start = time.perf_counter()
    try:
        for kind, payload, extra in items:
            if paced and kind == "cycle":
                time.sleep(max(0.0, start + payload["t"] - time.perf_counter()))
            t0, c0 = time.perf_counter(), time.thread_time()
            if kind != "cycle":
                if kind == "counters":
                    rec.publisher.counters(payload)
                else:
                    if extra is not None:
                        rec.publisher.origin = extra
                    rec.publisher.event(payload)
                pending[0] += time.perf_counter() - t0
                pending[1] += time.thread_time() - c0
                continue
            rec.publisher.cycle(payload, extra)
            t = payload["t"]
            if t - last_flush >= MCAP_FLUSH_INTERVAL:
                rec.flush()
                last_flush = t
            wall.append(time.perf_counter() - t0 + pending[0])
            cpu.append(time.thread_time() - c0 + pending[1])
            pending = [0.0, 0.0]
        t0 = time.perf_counter()
        rec.close()
        close_s = time.perf_counter() - t0
        process_s = time.process_time() - process0
    finally:
        if client is not None:
            client.kill()
            client.wait()
        if server is not None:
            server.stop()
    return {"wall": np.asarray(wall), "cpu": np.asarray(cpu), "close_s": close_s,
            "process_s": process_s, "counts": dict(rec.publisher.counts)}


def run(duration: float, rate: float, seed: int = 0, live_client: str = "none") -> dict:
    items, landmarks = capture(duration, rate, seed)
    with tempfile.TemporaryDirectory(prefix="tt1d-bench-mcap-") as tmp:
        path = Path(tmp) / "run.mcap"
        res = write(items, landmarks, path, live_client, paced=live_client != "none")
        size = path.stat().st_size
    wall, cpu = res["wall"], res["cpu"]
    n = max(int(cpu.size), 1)
    cpu_mean = 1e3 * float(cpu.sum()) / n
    return {
        "duration_s": duration, "rate_hz": rate, "cycles": int(cpu.size),
        "live_client": live_client,
        "cpu_mean_ms": cpu_mean, "cpu_p50_ms": 1e3 * float(np.percentile(cpu, 50)),
        "cpu_p99_ms": 1e3 * float(np.percentile(cpu, 99)),
        "cpu_max_ms": 1e3 * float(cpu.max()),
        "process_cpu_mean_ms": 1e3 * res["process_s"] / n,
        "wall_mean_ms": 1e3 * float(wall.sum()) / n,
        "wall_p50_ms": 1e3 * float(np.percentile(wall, 50)),
        "wall_p99_ms": 1e3 * float(np.percentile(wall, 99)),
        "close_ms": 1e3 * res["close_s"],
        "file_bytes": size, "mb_per_min": size / 1e6 / (n / rate / 60.0),
        "messages": res["counts"], "goal_ms": GOAL_MS, "goal_met": cpu_mean <= GOAL_MS,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="simulated s")
    ap.add_argument("--rate", type=float, default=50.0, help="loop rate, Hz")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--live-client", choices=("none", "read", "stuck"), default="none",
                    help="also serve live to a client that reads / never reads")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    if not (args.duration > 0 and args.rate > 0):
        ap.error("duration and rate must be > 0")
    out = run(args.duration, args.rate, args.seed, args.live_client)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"run.mcap benchmark: {out['cycles']} cycles ({out['duration_s']:g} s at "
          f"{out['rate_hz']:g} Hz), live client: {out['live_client']}")
    print(f"{'metric':<34}{'value':>10}")
    for key, label in (("cpu_mean_ms", "CPU per cycle, mean (ms)"),
                       ("cpu_p50_ms", "CPU per cycle, p50 (ms)"),
                       ("cpu_p99_ms", "CPU per cycle, p99 (ms)"),
                       ("cpu_max_ms", "CPU per cycle, max (ms)"),
                       ("process_cpu_mean_ms", "process CPU per cycle, mean (ms)"),
                       ("wall_mean_ms", "wall per cycle, mean (ms)"),
                       ("wall_p99_ms", "wall per cycle, p99 (ms)"),
                       ("close_ms", "close (ms)"), ("mb_per_min", "file size (MB/min)")):
        print(f"{label:<34}{out[key]:>10.3f}")
    print(f"{'file size (bytes)':<34}{out['file_bytes']:>10d}")
    print(f"{'goal (CPU mean <= 0.2 ms)':<34}{'met' if out['goal_met'] else 'NOT met':>10}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
