"""A simulator process that outlives its harness (the `tt1d hil` controller SIGKILLed).

Both simulators (`hil_sim.can_node`, `hil_sim.mavlink_vehicle`) take two arguments
(`add_arguments`):

* ``--orphan-timeout T`` (simulated s, default `ORPHAN_TIMEOUT`): once stdout is lost
  (`hil_sim.events.stdout_lost`: EPIPE, its reader is gone) the process serves T more
  seconds, so that its own watchdogs (the ODrive axes' command watchdog, the vehicle's
  GUIDED timeout) stop the base as the real ones would, then it exits (at the latest
  at ``--duration``). `Orphan.expired` is the check of the main loops.
* ``--harness-dir DIR``: the harness's work directory. When the process ends and its
  parent process is gone (it was reparented), `Orphan.finish` moves the files listed in
  ``DIR/handoff.json`` (`HANDOFF_NAME`: ``{"keep": [[src, dest], ...]}``, written by the
  harness once its run record exists) and removes DIR. A file that cannot be moved
  keeps DIR; stderr (itself a file of DIR under `tt1d hil`) says where everything is.

`move_files` is also the harness's own way of moving the same files (one list, one
mover): rename, else copy and remove; a file that cannot be copied stays where it was.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
from pathlib import Path

from hil_sim.cli_args import positive
from hil_sim.events import stdout_lost

#: Simulated s a simulator serves on once its stdout is lost (> every base watchdog).
ORPHAN_TIMEOUT = 10.0
#: The file of the harness directory that lists what to keep: {"keep": [[src, dest], ...]}.
HANDOFF_NAME = "handoff.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--orphan-timeout`` and ``--harness-dir`` (see the module docstring)."""
    parser.add_argument("--orphan-timeout", type=positive, default=ORPHAN_TIMEOUT,
                        metavar="S", help="simulated s to serve on once stdout is lost (its "
                        f"reader gone), default {ORPHAN_TIMEOUT:g}")
    parser.add_argument("--harness-dir", type=Path, default=None, metavar="DIR",
                        help="the harness's work directory: if the harness is gone at exit, "
                        f"move the files DIR/{HANDOFF_NAME} lists and remove DIR")


def log(text: str) -> None:
    """One diagnostic line on stderr (never raises)."""
    with contextlib.suppress(OSError, ValueError):
        print(text, file=sys.stderr, flush=True)


def move_files(pairs) -> list[str]:
    """Move each existing ``src`` to ``dest`` (rename; across file systems copy, then
    remove ``src``); returns one line per file that could not be moved, which stays at
    ``src`` (a partial copy is removed)."""
    errors = []
    for src, dest in pairs:
        src, dest = Path(src), Path(dest)
        if not src.is_file():
            continue
        try:
            try:
                os.replace(src, dest)
            except OSError:
                try:
                    shutil.copyfile(src, dest)
                except OSError:
                    with contextlib.suppress(OSError):
                        dest.unlink()
                    raise
                src.unlink()
        except OSError as exc:
            errors.append(f"{src.name} -> {dest}: {exc.strerror or exc}")
    return errors


def write_handoff(harness_dir: Path, pairs) -> None:
    """The harness's side: ``harness_dir/handoff.json`` listing (src, dest) pairs,
    replaced atomically."""
    tmp = harness_dir / (HANDOFF_NAME + ".tmp")
    tmp.write_text(json.dumps({"keep": [[str(s), str(d)] for s, d in pairs]}),
                   encoding="utf-8")
    os.replace(tmp, harness_dir / HANDOFF_NAME)


def read_handoff(harness_dir: Path) -> list[tuple[str, str]]:
    """The (src, dest) pairs of ``harness_dir/handoff.json``; [] when there is none or
    it is unreadable."""
    try:
        data = json.loads((harness_dir / HANDOFF_NAME).read_text(encoding="utf-8"))
        return [(str(s), str(d)) for s, d in data["keep"]]
    except (OSError, ValueError, KeyError, TypeError):
        return []


class Orphan:
    """The orphan rules of one simulator process: ``timeout`` (simulated s) after its
    stdout was lost it should stop (`expired`); at exit `finish` hands the harness
    directory over when its parent is gone."""

    def __init__(self, timeout: float = ORPHAN_TIMEOUT, harness_dir: Path | None = None):
        self.timeout = float(timeout)
        self.harness_dir = None if harness_dir is None else Path(harness_dir)
        self.parent = os.getppid()
        self.deadline: float | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> Orphan:
        return cls(args.orphan_timeout, args.harness_dir)

    def expired(self, now: float) -> bool:
        """True once ``timeout`` simulated s passed since stdout was found lost (``now``:
        simulated s)."""
        if self.deadline is None:
            why = stdout_lost()
            if why is None:
                return False
            self.deadline = now + self.timeout
            log(f"orphan: stdout lost at t={now:.3f} s; serving on until t="
                f"{self.deadline:.3f} s (--orphan-timeout {self.timeout:g})")
        return now >= self.deadline

    def harness_gone(self) -> bool:
        """The process that started this one has ended (this one was reparented)."""
        return os.getppid() != self.parent

    def finish(self) -> None:
        """At exit, with ``--harness-dir`` and the harness gone: move the listed files,
        remove the directory (kept if a file could not be moved), say so on stderr."""
        d = self.harness_dir
        if d is None or not d.is_dir() or not self.harness_gone():
            return
        pairs = read_handoff(d)
        where = sorted({str(Path(dest).parent) for _, dest in pairs})
        log(f"orphan: the harness is gone; moving its files to {', '.join(where) or '(none)'}")
        errors = move_files(pairs)
        if errors:
            log(f"orphan: kept {d}: " + "; ".join(errors))
            return
        shutil.rmtree(d, ignore_errors=True)


def run_simulator(parser: argparse.ArgumentParser, body, argv: list[str] | None) -> int:
    """A simulator's ``main``: parse ``argv``, run ``body(args, orphan)`` and, whatever
    happens, `Orphan.finish` (hand the harness directory over when the harness is gone)."""
    args = parser.parse_args(argv)
    orphan = Orphan.from_args(args)
    try:
        return body(args, orphan)
    finally:
        orphan.finish()
