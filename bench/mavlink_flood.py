"""The MAVLink driver's loop rate under a UDP flood from many source ports.

`MavlinkRoverDriver` (udpin) runs in this process in a fixed-rate loop on absolute
deadlines (default 30 Hz, `loop.rate_hz` of config/hil-mavlink.yaml; like
`FirmwareLoop`, an overrun skips to the next future deadline): each cycle is `poll` then
`send_velocity`. The vehicle is the simulated Rover (`hil_sim.mavlink_vehicle`, udpout)
in its own process, logging every setpoint it receives. After the handshake the loop runs
`--before` s, then a flood process sends `--datagrams` datagrams from `--ports` sockets,
each bound to its own ephemeral source port (all open at once), paced over
`--flood-seconds` (a third spoofed HEARTBEATs of the vehicle's system in HOLD, or with
`--no-spoof` another system's, a third another system's heartbeats, a third garbage),
then the loop runs `--after` s more.

Per phase (before, during = first to last flood datagram sent, after): the loop's
achieved rate (from the mean interval between cycle starts) and its change from
before, overruns (cycle time > period), late wake-ups (a cycle started more than one
period after its deadline: the scheduler, not the driver; both skip deadlines), the
cycle time (poll + send) p50 / p99 / max, the vehicle messages the driver took, the
setpoints the vehicle received, and the driver's largest write fan-out
(`len(conn.clients)`, the addresses every message is sent to).

    python bench/mavlink_flood.py [--json] [--rate 30] [--datagrams 20000] [--ports 14000]

Goal: the rate changes by < 5 % during the flood and not at all after it.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mavlink_path import free_udp_port, stop_vehicle  # noqa: E402 - bench/, beside this file

from drivers.config import MavlinkTransportConfig  # noqa: E402
from drivers.mavlink_protocol import ensure_mavlink2  # noqa: E402
from drivers.mavlink_rover import MavlinkRoverDriver  # noqa: E402

GOAL_DURING_PCT = 5.0
GOAL_AFTER_PCT = 1.0   # "none": within the rate's scheduling noise


# ------------------------------------------------------------------ flood process
def flood_worker(port: int, datagrams: int, ports: int, seconds: float, spoof: bool) -> int:
    """Open `ports` sockets, print {"ready"}, wait for a line on stdin, send, print what
    was done (CLOCK_MONOTONIC times)."""
    mavlink = ensure_mavlink2()
    t_open = time.monotonic()
    socks = []
    try:
        for _ in range(ports):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
    except OSError as exc:
        print(json.dumps({"warning": f"opened {len(socks)} of {ports} sockets: {exc}"}),
              flush=True)
    opened = time.monotonic() - t_open
    distinct = len({s.getsockname()[1] for s in socks})
    target = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    hb = (mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
          mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, mavlink.MAV_STATE_STANDBY)
    first = target if spoof else other
    payloads = [first.heartbeat_encode(*hb).pack(first),
                other.heartbeat_encode(*hb).pack(other), bytes(range(64))]
    print(json.dumps({"ready": True, "sockets": len(socks), "distinct_ports": distinct,
                      "open_s": opened}), flush=True)
    sys.stdin.readline()
    dest = ("127.0.0.1", port)
    sent, errors = 0, 0
    start = time.monotonic()
    slice_s = 0.02
    while sent < datagrams:
        due = min(datagrams, int(datagrams * (time.monotonic() - start + slice_s) / seconds))
        while sent < due:
            try:
                socks[sent % len(socks)].sendto(payloads[sent % 3], dest)
            except OSError:
                errors += 1
            sent += 1
        time.sleep(slice_s)
    end = time.monotonic()
    for s in socks:
        s.close()
    print(json.dumps({"start": start, "end": end, "sent": sent, "send_errors": errors,
                      "sockets": len(socks), "distinct_ports": distinct}), flush=True)
    return 0


# ------------------------------------------------------------------ the loop
def wait_ready(drv: MavlinkRoverDriver, timeout: float = 30.0) -> None:
    drv.arm(time.monotonic())
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        fb = drv.poll(time.monotonic())
        if fb.ready:
            return
        if fb.error:
            raise SystemExit(f"driver fault: {fb.error}")
        drv.send_velocity(0.0, 0.0, time.monotonic())
        time.sleep(0.01)
    raise SystemExit(f"driver not ready within {timeout} s (state {drv.state})")


def run(args) -> dict:
    port = free_udp_port()
    tmp = Path(tempfile.mkdtemp(prefix="tt1d-flood-"))
    setpoint_log = tmp / "setpoints.log"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    total = args.before + args.flood_seconds + args.after
    drv = MavlinkRoverDriver(MavlinkTransportConfig(
        connection=f"udpin:127.0.0.1:{port}", heartbeat_timeout=10.0, link_timeout=3.0,
        stream_rate=10.0))
    drv.open()   # bound before the flood's sockets take ephemeral ports
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "hil_sim.mavlink_vehicle", "--connection",
         f"udpout:127.0.0.1:{port}", "--setpoint-log", str(setpoint_log),
         "--duration", str(total + 60.0), "--guided-timeout", "600"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    flood = None
    # (start, cycle s, rx so far, fan-out, wake-up lateness s)
    cycles: list[tuple[float, float, int, int, float]] = []
    try:
        wait_ready(drv)
        flood = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--flood-worker", str(port),
             str(args.datagrams), str(args.ports), str(args.flood_seconds),
             "0" if args.no_spoof else "1"],
            cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        ready = {}
        while "ready" not in ready:   # keep the link served while the sockets open
            if select.select([flood.stdout], [], [], 1.0 / args.rate)[0]:
                ready = json.loads(flood.stdout.readline())
                if "warning" in ready:
                    print(ready["warning"], file=sys.stderr)
            drv.poll(time.monotonic())
            drv.send_velocity(0.0, 0.0, time.monotonic())
        period = 1.0 / args.rate
        t0 = time.monotonic()
        k = 0
        flood_sent, fault = False, None
        while True:
            deadline = t0 + k * period
            if deadline > t0 + total:
                break
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            start = time.monotonic()
            if not flood_sent and start >= t0 + args.before:
                flood.stdin.write("go\n")
                flood.stdin.flush()
                flood_sent = True
            fb = drv.poll(start)
            drv.send_velocity(0.0, 0.0, start)
            end = time.monotonic()
            cycles.append((start, end - start, drv.counters["rx"], len(drv.connection.clients),
                           start - deadline))
            if fb.error and fb.error != fault:
                fault = fb.error
                print(f"driver fault during the run: {fault}", file=sys.stderr)
            k += 1
            if end > t0 + k * period:   # overran: the next deadline still in the future
                k = int((end - t0) / period) + 1
        flood_done = json.loads(flood.stdout.readline())
        counters = dict(drv.counters)
        fault = drv.feedback().error or fault
    finally:
        drv.stop()
        drv.close()
        for proc in (flood, vehicle):
            if proc is not None:
                stop_vehicle(proc)
    setpoints = [float(line.split()[1]) for line in setpoint_log.read_text().splitlines()
                 if line.startswith("setpoint")]
    return summarise(args, cycles, setpoints, ready, flood_done, counters, fault)


def summarise(args, cycles, setpoints, ready, flood, counters, fault) -> dict:
    starts = np.array([c[0] for c in cycles])
    period = 1.0 / args.rate
    bounds = {"before": (starts[0], flood["start"]), "during": (flood["start"], flood["end"]),
              "after": (flood["end"], starts[-1] + period)}
    rows = []
    for phase, (a, b) in bounds.items():
        sel = [c for c in cycles if a <= c[0] < b]
        dt = np.array([c[1] for c in sel]) * 1e3
        span = b - a
        rx = (sel[-1][2] - sel[0][2]) if len(sel) > 1 else 0
        overruns = int(np.sum(dt > period * 1e3)) if len(dt) else 0
        rows.append({
            "phase": phase, "seconds": span, "cycles": len(sel),
            # mean cycle-to-cycle interval: a fixed-rate loop gives exactly the rate
            # unless cycles overran and deadlines were skipped
            "rate_hz": ((len(sel) - 1) / (sel[-1][0] - sel[0][0]) if len(sel) > 1
                        else float("nan")),
            "overruns": overruns,
            "late_wakeups": int(sum(c[4] > period for c in sel)),
            "cycle_p50_ms": float(np.percentile(dt, 50)) if len(dt) else float("nan"),
            "cycle_p99_ms": float(np.percentile(dt, 99)) if len(dt) else float("nan"),
            "cycle_max_ms": float(dt.max()) if len(dt) else float("nan"),
            "vehicle_msgs_per_s": rx / span if span > 0 else float("nan"),
            "setpoints_received_per_s": sum(a <= t < b for t in setpoints) / span,
            "max_fanout": max((c[3] for c in sel), default=0),
        })
    base = rows[0]["rate_hz"]
    for r in rows:
        r["rate_change_pct"] = 100.0 * (r["rate_hz"] - base) / base
    during, after = rows[1]["rate_change_pct"], rows[2]["rate_change_pct"]
    return {
        "rate_hz": args.rate, "no_spoof": args.no_spoof, "phases": rows,
        "flood": {"datagrams": flood["sent"], "sockets": flood["sockets"],
                  "distinct_source_ports": flood["distinct_ports"],
                  "send_errors": flood["send_errors"],
                  "seconds": flood["end"] - flood["start"], "sockets_open_s": ready["open_s"]},
        "counters": counters, "fault": fault,
        "goal": {"during_pct": GOAL_DURING_PCT, "after_pct": GOAL_AFTER_PCT,
                 "met": abs(during) < GOAL_DURING_PCT and abs(after) < GOAL_AFTER_PCT
                 and fault is None},
    }


def print_table(res: dict) -> None:
    f = res["flood"]
    print(f"flood{' (no spoofed heartbeats)' if res['no_spoof'] else ''}: "
          f"{f['datagrams']} datagrams from {f['sockets']} sockets "
          f"({f['distinct_source_ports']} distinct source ports, opened in "
          f"{f['sockets_open_s']:.2f} s) over {f['seconds']:.2f} s; loop {res['rate_hz']:g} Hz")
    head = (f"{'phase':<7} {'s':>5} {'cycles':>6} {'rate Hz':>8} {'change %':>8} "
            f"{'overruns':>8} {'late':>4} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
            f"{'veh msg/s':>9} "
            f"{'setpt/s':>7} {'fan-out':>7}")
    print(head)
    print("-" * len(head))
    for r in res["phases"]:
        print(f"{r['phase']:<7} {r['seconds']:5.2f} {r['cycles']:6d} {r['rate_hz']:8.2f} "
              f"{r['rate_change_pct']:+8.2f} {r['overruns']:8d} {r['late_wakeups']:4d} "
              f"{r['cycle_p50_ms']:7.3f} "
              f"{r['cycle_p99_ms']:7.3f} {r['cycle_max_ms']:7.2f} "
              f"{r['vehicle_msgs_per_s']:9.1f} {r['setpoints_received_per_s']:7.1f} "
              f"{r['max_fanout']:7d}")
    c = res["counters"]
    print("driver counters: " + ", ".join(f"{k} {v}" for k, v in c.items()))
    print(f"fault: {res['fault']}")
    g = res["goal"]
    print(f"goal (|change| < {g['during_pct']:g} % during, < {g['after_pct']:g} % after, "
          f"no fault): {'met' if g['met'] else 'NOT met'}")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--flood-worker"]:
        port, datagrams, ports, seconds, spoof = argv[1:6]
        return flood_worker(int(port), int(datagrams), int(ports), float(seconds),
                            spoof == "1")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=30.0, help="loop rate, Hz")
    ap.add_argument("--datagrams", type=int, default=20_000)
    ap.add_argument("--ports", type=int, default=14_000, help="flood sockets (source ports)")
    ap.add_argument("--flood-seconds", type=float, default=2.0)
    ap.add_argument("--before", type=float, default=5.0, help="s of loop before the flood")
    ap.add_argument("--after", type=float, default=5.0, help="s of loop after the flood")
    ap.add_argument("--no-spoof", action="store_true",
                    help="no spoofed heartbeats of the vehicle's system in the flood")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    res = run(args)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print_table(res)
    return 0 if res["goal"]["met"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
