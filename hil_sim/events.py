"""The stdout protocol of the simulator processes (`hil_sim.can_node`,
`hil_sim.mavlink_vehicle`): one JSON object per line, each with an ``event`` name.

Both processes print:

* ``ready``: once, when the simulator serves its link (CAN: ``port``, ``interface``,
  ``channel``, ``landmarks``; MAVLink: ``connection``; both: ``time_scale``);
* ``status``: ground truth at ``--status-rate`` Hz (simulated); CAN: the node snapshot
  (``t``, ``x``, ``z``, ``phi``, body and wheel velocities, axis states), MAVLink: ``t``,
  ``pose`` [x, z, phi], ``mode``, ``armed``, ...;
* ``exit``: once, the final report as the process ends (CAN: ``truth`` = the node
  snapshot, ``counters``, ``server``; MAVLink: the status fields and the counters);
* ``bad_config`` (exit code 2) or ``fault`` (``error``: one line).

The vehicle adds ``ack`` and ``statustext``. Units: m, rad, simulated s.
"""

from __future__ import annotations

import json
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
