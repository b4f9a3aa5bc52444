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
"""

from __future__ import annotations

import json
import math
import sys


def format_event(event: str, **fields) -> str:
    """One protocol line (no newline): ``{"event": event, **fields}`` as JSON."""
    return json.dumps({"event": str(event), **fields})


def emit(event: str, **fields) -> None:
    """Print one event line on stdout and flush it."""
    print(format_event(event, **fields), file=sys.stdout, flush=True)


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
