"""`tt1d hil`: closed-loop hardware-in-the-loop homing across two processes.

    tt1d hil                                   # the embedded room-scale scene over CAN
    tt1d hil --transport mavlink --time-scale 4
    tt1d hil --initial=0.8,-1.2,20 --noise-deg 0.2 --outlier-ratio 0.2 --seed 3 --json
    tt1d hil --scenario can-heartbeats-stop         # a bundled scenario, by name
    tt1d hil --scenario my-scene.yaml
    tt1d hil --transport mavlink --mavproxy     # routed through MAVProxy
    tt1d hil --camera rendered                  # bearings from rendered images

Starts the simulator process (``python -m hil_sim.can_node``, serving socketcand on
127.0.0.1 or on kernel vcan0; or ``python -m hil_sim.mavlink_vehicle`` on loopback UDP)
with the scenario (`hil_sim.scenario`; ``--scenario FILE`` and/or flags), takes the
target view it measures at the origin (the teach step), then runs the real firmware loop
(`firmware_py.app.wiring.build_loop`: the CAN or MAVLink driver and the UDP bearing source)
in this process until it is done or faults. With ``--mavproxy`` (scenario ``mavproxy``)
the MAVLink link goes through a headless MAVProxy process (vehicle -> ``--master``,
``--out`` -> controller); the run starts once a vehicle heartbeat came through it.
With ``--camera rendered`` the simulator streams its true pose instead of bearing
frames (`hil_sim.truth_udp`, simulator-only) and this process renders the scene at it
for the vision front end. Both processes run ``time_scale`` times faster than real time.
Progress (phase, true distance to the target, elapsed time) goes to stderr once a second
(one refreshing line on a terminal).

Ground truth comes from the simulator process only (its stdout, the JSON-lines events of
`hil_sim.events`): its final ``exit`` event, after the base came to rest
(``settle_time``); the progress display reads its ``status`` events. The loop never
sees either.

Writes the run record (``<run-root>/<date-time>-hil/``: the loop's record plus
``scenario.yaml``, ``hil.json`` with the final error, the simulator's ground-truth log,
target view, stdout and stderr), prints the final error (``--json``: one JSON object on
stdout instead). When a file cannot go into the record (disk full) the result is still
printed and the work directory with the simulator's logs is kept (its path printed).
Output paths (``--record``, ``--run-root``) are checked before anything starts.
Exit code 0: done within the scenario's tolerances (3 cm, 1 deg by default), 1: anything
else (fault, timeout, out of tolerance, the simulator failed), 2: bad usage or bad
scenario/configuration, an unwritable output path, or the simulator refused its
arguments.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from firmware_py.app.hil.result import format_result
from firmware_py.app.hil.run import run_hil
from firmware_py.app.hil.scenario_flags import RUN_FLAGS, SCENE_FLAGS, add_scenario_flags
from firmware_py.app.live import add_live_argument
from firmware_py.app.run import setup_logging
from firmware_py.app.usage import UsageError
from firmware_py.runtime.records import finite_json


def hil_main(args) -> int:
    """The command: one run, its line (or JSON object) on stdout; the exit code."""
    setup_logging("WARNING" if args.json else "INFO", journald=False)
    # python-can's socketcand client warns on every TCP read that splits a frame
    # ("Got incomplete message"): normal on loopback at these rates, and it buries progress
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    try:
        code, summary = run_hil(args)
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        if args.json:
            print(json.dumps({"result": "usage_error", "success": False, "error": str(exc)}))
        return 2
    if args.json:
        print(json.dumps(finite_json(summary)), flush=True)
    else:
        print(format_result(summary), flush=True)
        if summary.get("run_dir"):
            incomplete = " (incomplete)" if summary.get("record_errors") else ""
            print(f"run record{incomplete}: {summary['run_dir']}", flush=True)
        if summary.get("work_dir_kept"):
            print(f"simulator logs kept in {summary['work_dir_kept']}", flush=True)
    return code


def register(subparsers) -> None:
    p = subparsers.add_parser("hil", help="closed-loop HIL homing against a simulator process",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_flags(p, SCENE_FLAGS + RUN_FLAGS)
    p.add_argument("--config", metavar="FILE",
                   help="controller-side tt1d YAML (default: the bundled hil-<transport>.yaml)")
    p.add_argument("--run-root", metavar="DIR", help="where the run record goes")
    p.add_argument("--record", metavar="FILE",
                   help="record the bus in the simulator: .log/.asc/.blf (CAN) or .tlog")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    add_live_argument(p)
    p.set_defaults(func=hil_main)
