"""`tt1d run --config FILE`: the deployment entry point (a foreground daemon).

* validates the configuration first (exit 2 on any problem, nothing moves);
* logs to stderr; under systemd (``JOURNAL_STREAM`` set) each line carries a
  ``<N>`` syslog priority prefix that journald understands and no timestamp (journald
  adds its own); elsewhere lines carry a timestamp;
* one instance at a time: an exclusive non-blocking ``flock`` on ``logging.lock_file``
  (a second instance exits 1 and says who holds it);
* SIGINT / SIGTERM: the next cycle sends zero, the base is stopped, the run record is
  closed, exit 0; SIGUSR1: e-stop (latched fault, exit 1);
* ``--live [HOST:PORT]``: the run record's channels served to Foxglove over WebSocket
  (`firmware_py.app.live`; 127.0.0.1:8765 by default), stopped after the run;
* a run record that cannot be written (``logging.on_write_error: stop``, the default):
  zero, fault "record lost: disk full" (or the error), summary finalised if possible,
  exit 1 with the message;
* exit codes: 0 done or stopped by a signal, 1 fault or error (also: the live server
  cannot bind, the record lost), 2 bad configuration (also: ``--live`` without a run record).
"""

from __future__ import annotations

import argparse
import fcntl
import logging
import os
import signal
import sys
from pathlib import Path

from firmware_py.app.config import bundled_configs, load_config
from firmware_py.app.live import LiveError, add_live_argument, start_live
from firmware_py.app.wiring import build_loop
from firmware_py.core.schema import ConfigError

log = logging.getLogger("tt1d.run")

_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
             logging.CRITICAL: 2}


class JournaldFormatter(logging.Formatter):
    """``<priority>logger: message`` (sd-daemon(3) prefixes; journald adds the time)."""

    def format(self, record: logging.LogRecord) -> str:
        prio = _PRIORITY.get(record.levelno, 6)
        text = super().format(record)
        return "\n".join(f"<{prio}>{line}" for line in text.splitlines() or [""])


def setup_logging(level: str = "INFO", journald: bool | None = None) -> None:
    """Log to stderr (journald format when ``journald`` or when JOURNAL_STREAM is set)."""
    if journald is None:
        journald = bool(os.environ.get("JOURNAL_STREAM"))
    handler = logging.StreamHandler(sys.stderr)
    if journald:
        handler.setFormatter(JournaldFormatter("%(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(getattr(logging, level))


class InstanceLock:
    """Exclusive, non-blocking flock on a file; released when the process ends."""

    def __init__(self, path):
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self) -> None:
        """Raises RuntimeError if another process holds the lock."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise RuntimeError(f"another tt1d run holds {self.path} (pid {holder})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()


def _set_realtime(priority: int | None) -> None:
    if priority is None:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        log.info("SCHED_FIFO priority %d", priority)
    except (OSError, AttributeError) as exc:
        log.warning("cannot set SCHED_FIFO priority %d: %s (running unprivileged)",
                    priority, exc)


def run_main(args) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    if args.run_root:
        cfg.logging.root_dir = args.run_root
    if cfg.logging.record:
        from firmware_py.app.output_paths import OutputPathError, check_output_dir
        try:
            check_output_dir(cfg.logging.root_dir,
                             "--run-root" if args.run_root else "logging.root_dir")
        except OutputPathError as exc:
            print(f"tt1d run: {exc}", file=sys.stderr)
            return 2
    setup_logging(cfg.logging.level, journald=args.journald)
    lock = InstanceLock(cfg.logging.lock_file)
    try:
        lock.acquire()
    except (RuntimeError, OSError) as exc:
        log.error("%s", exc)
        return 1
    built = live = None
    old_handlers = {}
    try:
        try:
            built = build_loop(cfg)
        except ConfigError as exc:
            print(str(exc), file=sys.stderr)
            return 2
        except Exception as exc:  # noqa: BLE001 - config files that point at broken things
            log.error("cannot start: %s: %s", type(exc).__name__, exc)
            return 1
        loop = built.loop
        if args.live is not None:
            if built.record is None:
                print("tt1d run: --live needs the run record (logging.record: true)",
                      file=sys.stderr)
                return 2
            try:
                live = start_live(built.record, args.live)
            except LiveError as exc:
                log.error("%s", exc)
                return 1

        def on_stop(signum, _frame):
            loop.request_stop(signal.Signals(signum).name)

        def on_estop(signum, _frame):
            loop.trigger_estop(f"{signal.Signals(signum).name} e-stop")

        for sig, fn in ((signal.SIGINT, on_stop), (signal.SIGTERM, on_stop),
                        (signal.SIGUSR1, on_estop)):
            old_handlers[sig] = signal.signal(sig, fn)
        _set_realtime(cfg.loop.realtime_priority)
        where = built.record.path if built.record is not None else "(not recorded)"
        log.info("run starting: transport %s, %g Hz, record %s", cfg.transport.kind,
                 cfg.loop.rate_hz, where)
        result = loop.run(max_cycles=args.max_cycles)
        log.info("run ended: %s (final phase %s)%s", result.result, result.final_phase,
                 f", fault: {result.fault}" if result.fault else "")
        t = result.timing
        log.info("timing: %d cycles, jitter p99 %.3f ms, compute p99 %.3f ms, %d overruns",
                 result.cycles, t["jitter"]["p99_ms"], t["compute"]["p99_ms"], result.overruns)
        if built.transport.truth is not None:
            x, z, phi = built.transport.truth()
            log.info("simulated final pose: x %.4f m, z %.4f m, phi %.3f deg", x, z,
                     phi * 57.29577951308232)
        if built.record is not None and built.record.lost and built.record.stop_on_loss:
            print(f"tt1d run: {built.record.lost} ({built.record.path})", file=sys.stderr)
            return 1
        return result.exit_code
    finally:
        for sig, old in old_handlers.items():
            signal.signal(sig, old)
        if live is not None:
            live.stop()
        if built is not None:
            built.transport.close()
            if built.record is not None and not built.record.closed:
                built.record.close({"result": "not started"})
        lock.release()


def register(subparsers) -> None:
    p = subparsers.add_parser("run", help="run the homing firmware (foreground daemon)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", default=None,
                   help="YAML configuration file, or the name of a bundled one ("
                        f"{', '.join(bundled_configs())}; default: the embedded "
                        "config/default.yaml)")
    p.add_argument("--run-root", metavar="DIR", default=None,
                   help="override logging.root_dir (where run records go)")
    p.add_argument("--max-cycles", type=int, default=None, metavar="N",
                   help="stop after N cycles (testing)")
    p.add_argument("--journald", action=argparse.BooleanOptionalAction, default=None,
                   help="journald log format (default: when JOURNAL_STREAM is set)")
    add_live_argument(p)
    p.set_defaults(func=run_main)
