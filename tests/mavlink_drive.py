"""The cross-process test controller of tests/test_mavlink_hil.py: drives a constant
(v, w) through `drivers.mavlink_rover.MavlinkRoverDriver` on the real clock. Prints one
JSON line per event (state change, fault, done); exit 0 when the run completes, 1 on a
driver fault, 2 on bad usage.

    python tests/mavlink_drive.py --connection udpin:127.0.0.1:14550 --v 0.3 --w 0.1 \\
        --duration 5 --notify "tt1d: phase align" --record-mavlink controller.tlog
"""

from __future__ import annotations

import argparse
import json
import time

from drivers.config import MavlinkTransportConfig
from drivers.mavlink_rover import MavlinkRoverDriver
from firmware_py.core.ports import DriverError

COUNTERS = ("rx", "ignored_foreign", "bad_data", "tx_setpoints")


def say(**kw) -> None:
    print(json.dumps(kw), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python tests/mavlink_drive.py",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--connection", default=MavlinkTransportConfig().connection)
    ap.add_argument("--signing-key", default=None)
    ap.add_argument("--link-timeout", type=float, default=3.0)
    ap.add_argument("--heartbeat-timeout", type=float, default=10.0)
    ap.add_argument("--ack-timeout", type=float, default=1.0)
    ap.add_argument("--v", type=float, default=0.0, help="forward speed, m/s")
    ap.add_argument("--w", type=float, default=0.0, help="turn rate, rad/s (CCW from above)")
    ap.add_argument("--rate", type=float, default=50.0, help="command rate, Hz")
    ap.add_argument("--duration", type=float, default=5.0, help="s of driving once ready")
    ap.add_argument("--max-time", type=float, default=60.0, help="hard limit on the run, s")
    ap.add_argument("--notify", default=None, help="STATUSTEXT sent when ready")
    ap.add_argument("--record-mavlink", default=None, metavar="FILE")
    args = ap.parse_args(argv)
    try:
        cfg = MavlinkTransportConfig(connection=args.connection, signing_key=args.signing_key,
                                     link_timeout=args.link_timeout,
                                     heartbeat_timeout=args.heartbeat_timeout,
                                     ack_timeout=args.ack_timeout,
                                     record_tlog=args.record_mavlink)
    except ValueError as exc:
        say(event="bad_config", error=str(exc))
        return 2

    drv = MavlinkRoverDriver(cfg)
    clock = time.monotonic
    try:
        drv.open()
    except DriverError as exc:
        say(event="fault", error=str(exc))
        return 1
    t_start = clock()
    period = 1.0 / args.rate
    ready_at = None
    state = None
    code = 0
    try:
        next_t = t_start
        while True:
            now = clock()
            if now - t_start > args.max_time:
                say(event="fault", error="max time exceeded")
                code = 1
                break
            if ready_at is None:
                drv.arm(now)
            fb = drv.poll(now)
            if drv.state != state:
                state = drv.state
                say(event="state", state=state, t=now - t_start)
            if fb.error:
                say(event="fault", error=fb.error, t=now - t_start)
                code = 1
                break
            if fb.ready and ready_at is None:
                ready_at = now
                if args.notify:
                    drv.notify(args.notify)
            if ready_at is not None:
                if now - ready_at >= args.duration:
                    say(event="done", t=now - t_start, **{k: fb.extra[k] for k in COUNTERS})
                    break
                drv.send_velocity(args.v, args.w, now)
            next_t += period
            time.sleep(max(0.0, next_t - clock()))
    finally:
        drv.stop()
        drv.close()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
