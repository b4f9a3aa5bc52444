"""The stdout protocol of the simulator processes (`hil_sim.can_node`,
`hil_sim.mavlink_vehicle`): one JSON object per line, each with an ``event`` name.

Both processes print:

* ``ready``: once, when the simulator serves its link (CAN: ``port``, ``interface``,
  ``channel``, ``landmarks``; MAVLink: ``connection``; both: ``time_scale``);
* ``status``: ground truth at ``--status-rate`` Hz (simulated);
* ``exit``: once, the final report as the process ends;
* ``bad_config`` (exit code 2) or ``fault`` (``error``: one line).

``status`` and ``exit`` share one shape (`truth_fields`, read back by `event_pose`):
``t`` (simulated s) and ``pose`` [x, z, phi] (m, m, rad), flat, plus the fields of the
transport: CAN: body and wheel velocities, axis states and errors (``exit`` also
``counters``, ``server``); MAVLink: ``mode``, ``armed``, velocities, targets (``exit``
also the vehicle's counters). The vehicle adds ``ack`` and ``statustext``. Units: m, rad,
simulated s.

A broken stdout (EPIPE: the reader, e.g. the `tt1d hil` controller, is gone) is not an
error of the simulator: `emit` says so once on stderr, points stdout at /dev/null and
writes every further event on stderr (the simulator's log file under `tt1d hil`);
`stdout_lost` tells the main loops, which then run on to their orphan timeout
(`hil_sim.handoff`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys

_lost: list[str] = []     # why stdout was lost (empty: it works)


def format_event(event: str, **fields) -> str:
    """One protocol line (no newline): ``{"event": event, **fields}`` as JSON."""
    return json.dumps({"event": str(event), **fields})


def emit(event: str, **fields) -> None:
    """Print one event line on stdout and flush it; once stdout is lost (`stdout_lost`),
    on stderr. Never raises for a broken stream."""
    line = format_event(event, **fields)
    if not _lost:
        try:
            print(line, file=sys.stdout, flush=True)
            return
        except (OSError, ValueError) as exc:   # EPIPE, or stdout closed
            _lose_stdout(exc)
    with contextlib.suppress(OSError, ValueError):
        print(line, file=sys.stderr, flush=True)


def stdout_lost() -> str | None:
    """Why the event stream's stdout broke (e.g. ``BrokenPipeError: [Errno 32] Broken
    pipe``), or None while it works."""
    return _lost[0] if _lost else None


def _lose_stdout(exc: BaseException) -> None:
    """Remember why, say it once on stderr, and point file descriptor 1 at /dev/null so
    that buffered output and the interpreter's exit flush no longer fail."""
    _lost.append(f"{type(exc).__name__}: {exc}")
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    with contextlib.suppress(OSError, ValueError):
        print(f"events: stdout lost ({_lost[0]}): its reader is gone; events go to stderr "
              f"from here on", file=sys.stderr, flush=True)


def parse_event(line: str) -> dict | None:
    """The event of one protocol line, or None when it is not one (not JSON, not an
    object, no string ``event``)."""
    try:
        data = json.loads(line)
    except (ValueError, TypeError, RecursionError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("event"), str):
        return None
    return data


def truth_fields(t: float, pose) -> dict:
    """The fields every ``status`` and ``exit`` event starts with: ``t`` (simulated s)
    and ``pose`` [x m, z m, phi rad]."""
    x, z, phi = pose
    return {"t": float(t), "pose": [float(x), float(z), float(phi)]}


def event_pose(event) -> tuple[float, float, float] | None:
    """(x m, z m, phi rad) of a ``status`` or ``exit`` event (its ``pose``), None when
    it has none or it is malformed or not finite."""
    try:
        pose = tuple(float(v) for v in event["pose"])
    except (KeyError, TypeError, ValueError, OverflowError):
        return None
    return pose if len(pose) == 3 and all(math.isfinite(v) for v in pose) else None
