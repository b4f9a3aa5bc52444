"""Latency of the MAVLink path, across processes on loopback.

Two measurements (all times on the system-wide CLOCK_MONOTONIC, shared by processes):

* ``driver``: `MavlinkRoverDriver.send_velocity` called at 50 Hz in this process ->
  the SET_POSITION_TARGET_LOCAL_NED received by the simulated vehicle process
  (`hil_sim.mavlink_vehicle`, matched by MAVLink sequence number).
* ``loop``: the full path. The vehicle process publishes bearing frames
  (drivers.bearing_udp) at 50 Hz; this process runs `firmware_py.runtime.loop.FirmwareLoop` at
  50 Hz (estimate -> controller -> supervisor -> driver). For each frame, the first
  SET_POSITION_TARGET sent from a cycle that consumed it: frame sent by the vehicle ->
  setpoint received by the vehicle ("frame_to_wire"; includes the wait for the next loop
  cycle, up to one period, because frames and cycles are not synchronised), and
  the cycle's own part, frame picked up at cycle start -> setpoint handed to the socket
  ("cycle_to_wire").

    python bench/mavlink_path.py [--seconds 10] [--rate 50] [--json]

Goal: p99 <= 5 ms for the part the software controls (driver, cycle_to_wire).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.config import MavlinkTransportConfig  # noqa: E402
from drivers.mavlink_rover import MavlinkRoverDriver  # noqa: E402

GOAL_P99_MS = 5.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_vehicle(port: int, log: Path, seconds: float, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-m", "hil_sim.mavlink_vehicle", "--connection",
         f"udpout:127.0.0.1:{port}", "--heartbeat-rate", "4", "--setpoint-log", str(log),
         "--duration", str(seconds + 30.0), "--pose", "2", "-12", "-5", *extra],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def stop_vehicle(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


def read_log(path: Path):
    setpoints, bearings = [], {}
    for line in path.read_text().splitlines():
        f = line.split()
        if f[0] == "setpoint":
            setpoints.append((float(f[1]), int(f[2])))
        elif f[0] == "bearing":
            bearings[int(f[2])] = float(f[1])
    return setpoints, bearings


def match(sent: list[tuple[float, int]], received: list[tuple[float, int]]) -> np.ndarray:
    """Latency (s) of each sent (time, mavlink seq) to the first reception of that seq
    at or after the send time (seq wraps at 256, so match forward in time)."""
    by_seq: dict[int, list[float]] = {}
    for t, seq in received:
        by_seq.setdefault(seq, []).append(t)
    out = []
    for t, seq in sent:
        cands = [r for r in by_seq.get(seq, []) if t <= r < t + 1.0]  # seq wraps in ~5 s
        if cands:
            out.append(min(cands) - t)
    return np.array(out)


def wait_ready(drv: MavlinkRoverDriver, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while True:
        now = time.monotonic()
        fb = drv.poll(now)
        if fb.ready:
            return
        if fb.error or now > end:
            raise RuntimeError(f"vehicle not ready: {fb.error or 'timeout'}")
        drv.arm(now)
        time.sleep(0.005)


def bench_driver(seconds: float, rate: float) -> dict:
    port = free_udp_port()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "vehicle.log"
        proc = start_vehicle(port, log, seconds)
        drv = MavlinkRoverDriver(MavlinkTransportConfig(connection=f"udpin:127.0.0.1:{port}"))
        drv.open()
        sent = []
        try:
            wait_ready(drv)
            period = 1.0 / rate
            t_next = time.monotonic()
            end = t_next + seconds
            while t_next < end:
                time.sleep(max(0.0, t_next - time.monotonic()))
                t_call = time.monotonic()
                drv.send_velocity(0.2, 0.05, t_call)
                sent.append((t_call, (drv.connection.mav.seq - 1) % 256))
                drv.poll(time.monotonic())
                t_next += period
        finally:
            drv.stop()
            drv.close()
            time.sleep(0.2)
            stop_vehicle(proc)
        received, _ = read_log(log)
    lat = match(sent, received)
    return {"name": "driver: send_velocity -> vehicle rx", "sent": len(sent),
            "matched": int(lat.size), **stats(lat)}


def bench_loop(seconds: float, rate: float) -> dict:
    from drivers.bearing_udp import BearingUdpSource
    from drivers.config import BearingUdpConfig
    from firmware_py.app.config import Tt1dConfig
    from firmware_py.app.wiring import Transport, build_loop
    from firmware_py.core.clock import MonotonicClock
    from hil_sim.mavlink_vehicle import simulated_scene

    cfg = Tt1dConfig()
    loop_cfg = cfg.loop.model_copy(update={"rate_hz": rate})
    port = free_udp_port()
    clock = MonotonicClock(loop_cfg.spin_s)
    source = BearingUdpSource(BearingUdpConfig(port=0), clock=clock.now)
    _, target = simulated_scene(seed=1)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "vehicle.log"
        proc = start_vehicle(port, log, seconds, "--bearings-out", f"127.0.0.1:{source.port}",
                             "--bearing-rate", str(rate), "--seed", "1",
                             "--bearing-noise-deg", "0.05")
        drv = MavlinkRoverDriver(MavlinkTransportConfig(connection=f"udpin:127.0.0.1:{port}"))
        drv.open()
        transport = Transport(driver=drv, source=source, target=target,
                              rng=np.random.default_rng(0))
        loop = build_loop(Tt1dConfig(loop=loop_cfg), clock=clock, transport=transport,
                          record=False).loop
        # (frame seq, frame arrival on our clock, send call, send done, mavlink seq); the
        # vehicle often reads the datagram before the send call has returned, so the wire
        # is matched from the call's start
        sends = []
        original = drv.send_velocity

        def send_velocity(v, w, now):
            before = drv.counters["tx_setpoints"]
            t_call = time.monotonic()
            original(v, w, now)
            if drv.counters["tx_setpoints"] > before and loop.frame is not None:
                sends.append((int(loop.frame.seq), source.last_arrival, t_call,
                              time.monotonic(), (drv.connection.mav.seq - 1) % 256))

        drv.send_velocity = send_velocity
        try:
            result = loop.run(max_cycles=int(seconds * rate))
        finally:
            drv.stop()
            drv.close()
            source.close()
            time.sleep(0.2)
            stop_vehicle(proc)
        received, bearings = read_log(log)
    first = {}
    for fseq, arrival, t_call, t_done, mseq in sends:
        first.setdefault(fseq, (arrival, t_call, t_done, mseq))
    rx = match([(t, m) for (_, t, _, m) in first.values()], received)
    wire = []
    for fseq, (_, t_call, _, mseq) in first.items():
        if fseq in bearings:
            got = match([(t_call, mseq)], received)
            if got.size:
                wire.append(t_call + got[0] - bearings[fseq])
    cycle = np.array([t_done - arr for (arr, _, t_done, _) in first.values() if arr is not None])
    return [
        {"name": "loop: bearing frame sent -> setpoint rx (frame_to_wire)",
         "frames": len(first), "matched": len(wire), **stats(np.array(wire))},
        {"name": "loop: frame picked up -> setpoint sent (cycle_to_wire)",
         "frames": len(first), "matched": int(cycle.size), **stats(cycle)},
        {"name": "loop: setpoint send call -> vehicle rx", "matched": int(rx.size), **stats(rx),
         "loop_result": getattr(result, "result", str(result))},
    ]


def stats(lat_s: np.ndarray) -> dict:
    if lat_s.size == 0:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    ms = lat_s * 1e3
    return {"p50_ms": round(float(np.percentile(ms, 50)), 3),
            "p99_ms": round(float(np.percentile(ms, 99)), 3),
            "max_ms": round(float(ms.max()), 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--driver-only", action="store_true")
    args = ap.parse_args(argv)
    rows = [bench_driver(args.seconds, args.rate)]
    if not args.driver_only:
        try:
            rows += bench_loop(args.seconds, args.rate)
        except Exception as exc:  # noqa: BLE001 - report, do not hide, a missing piece
            rows.append({"name": "loop", "error": f"{type(exc).__name__}: {exc}"})
    report = {"rate_hz": args.rate, "seconds": args.seconds, "goal_p99_ms": GOAL_P99_MS,
              "rows": rows}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"MAVLink path latency at {args.rate:g} Hz, {args.seconds:g} s "
              f"(goal p99 <= {GOAL_P99_MS} ms)")
        print(f"{'measurement':58s} {'n':>6s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}")
        for r in rows:
            if "error" in r:
                print(f"{r['name']:58s} error: {r['error']}")
                continue
            n = r.get("matched", 0)
            print(f"{r['name']:58s} {n:6d} {r['p50_ms']!s:>8s} {r['p99_ms']!s:>8s} "
                  f"{r['max_ms']!s:>8s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
