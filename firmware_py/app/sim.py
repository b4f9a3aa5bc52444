"""`tt1d sim`: the HIL simulator alone, in the foreground, for external tools.

    tt1d sim                                        # ODrive CAN node, socketcand 127.0.0.1:29536
    tt1d sim --transport can --port 29600 --bearings-to 127.0.0.1:29537
    tt1d sim --transport can --can-interface socketcan --can-channel vcan0
    tt1d sim --transport mavlink                    # ArduPilot Rover, udpout:127.0.0.1:14550
    tt1d sim --transport mavlink --connection tcpin:127.0.0.1:5760 --initial=1,-2,30
    tt1d sim --transport mavlink --gcs-connection udpout:127.0.0.1:14540   # + MAVSDK

The same simulator process `tt1d hil` starts (`firmware_py.app.hil.simulator_command`,
`processes.SimulatorProcess`), with the same scenario flags, but no controller: point
can.viewer, odrive-can, MAVProxy, QGroundControl or MAVSDK at it. One line with the
endpoint goes to stdout when it is ready (``--json``: the simulator's ``ready`` event
as one JSON object); the simulator's diagnostics go to stderr. It runs until SIGINT or
SIGTERM and exits 0; 1 when the simulator fails, 2 on bad flags or configuration.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

from firmware_py.app.hil.controller_config import (
    controller_config_data,
    patch_config,
    validate_controller_config,
)
from firmware_py.app.hil.processes import EXIT_TIMEOUT, READY_TIMEOUT, SimulatorProcess
from firmware_py.app.hil.scenario_flags import SCENE_FLAGS, add_scenario_flags, scenario_of
from firmware_py.app.hil.simulator_command import (
    SimEndpoints,
    kernel_can_unavailable,
    simulator_command,
)
from firmware_py.app.usage import UsageError
from hil_sim.cli_args import geodetic, host_port, integer
from hil_sim.scenario import Scenario, ScenarioError

SOCKETCAND_PORT = 29536               # socketcand's own default port
MAVLINK_CONNECTION = "udpout:127.0.0.1:14550"   # where QGroundControl and MAVProxy listen
FOREVER = 1e9                         # simulated s: the vehicle's --duration (until a signal)


def build_scenario(args) -> Scenario:
    """The scenario of the flags (over ``--scenario``); raises UsageError."""
    try:
        return scenario_of(args, SCENE_FLAGS)
    except ScenarioError as exc:
        raise UsageError(str(exc)) from None


def command_line(args, sc: Scenario, workdir: Path) -> list[str]:
    """The simulator's command line (`simulator_command`); raises UsageError."""
    if sc.transport == "can" and sc.can_interface == "socketcan":
        reason = kernel_can_unavailable(sc.can_channel)
        if reason:
            raise UsageError(f"--can-interface socketcan: {reason}")
    if sc.transport != "mavlink" and (args.connection or args.home or args.gcs_connection):
        raise UsageError("--connection, --gcs-connection and --home are MAVLink flags "
                         "(--transport mavlink)")
    if sc.transport != "can" and args.port is not None:
        raise UsageError("--port is the CAN node's socketcand port (--transport can)")
    data, source = controller_config_data(sc, args.config)
    cfg = validate_controller_config(patch_config(data, sc, bearing_port=0), source)
    endpoints = SimEndpoints(
        can_port=SOCKETCAND_PORT if args.port is None else args.port,
        mavlink=args.connection or MAVLINK_CONNECTION, bearings_to=args.bearings_to,
        target_view=Path(args.target_view).resolve() if args.target_view else None)
    cmd = simulator_command(
        sc, workdir, robot=cfg.robot.model_dump(mode="json"),
        can=cfg.transport.can.model_dump(mode="json") if sc.transport == "can" else {},
        endpoints=endpoints, duration=None if sc.transport == "can" else FOREVER,
        record=str(Path(args.record).resolve()) if args.record else None)
    cmd += ["--harness-dir", str(workdir)]     # removed by the simulator if we are killed
    for conn in args.gcs_connection:
        cmd += ["--gcs-connection", conn]
    if args.home:
        cmd += ["--home", ",".join(f"{v:.9g}" for v in args.home)]
    return cmd


def ready_line(sc: Scenario, ready: dict, args) -> str:
    """The one human-readable line printed when the simulator is up."""
    if sc.transport == "can":
        where = (f"socketcand on 127.0.0.1:{ready.get('port')} (bus {ready.get('channel')})"
                 if ready.get("interface") == "socketcand"
                 else f"kernel SocketCAN {ready.get('channel')}")
        what = f"tt1d sim can: ODrive CANSimple node, {where}"
    else:
        links = " and ".join([str(ready.get("connection")), *args.gcs_connection])
        what = f"tt1d sim mavlink: ArduPilot Rover on {links}"
    extra = [f"time scale {ready.get('time_scale', sc.time_scale):g}"]
    if args.bearings_to:
        extra.append(f"bearings to {args.bearings_to[0]}:{args.bearings_to[1]}")
    if args.target_view:
        extra.append(f"target view {args.target_view}")
    return f"{what}; {'; '.join(extra)}; SIGINT or SIGTERM stops"


def _simulator_error(sim: SimulatorProcess) -> tuple[int, str]:
    """(exit code, why) of a simulator that ended by itself."""
    bad = [e for e in sim.truth.events if e["event"] in ("bad_config", "fault")]
    code = sim.proc.poll()
    why = bad[-1].get("error") if bad else f"exit code {code}"
    return (2 if bad and bad[-1]["event"] == "bad_config" else 1), str(why)


def sim_main(args) -> int:
    """The command: start, print the ready line, serve until a signal; the exit code."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.set())
    workdir = Path(tempfile.mkdtemp(prefix="tt1d-sim-"))
    sim = None
    try:
        sc = build_scenario(args)
        sim = SimulatorProcess(command_line(args, sc, workdir), workdir, echo_stderr=True)
        deadline = time.monotonic() + READY_TIMEOUT
        while (sim.truth.ready is None and sim.alive() and not stop.is_set()
               and time.monotonic() < deadline):
            time.sleep(0.02)
        if sim.truth.ready is None:
            if stop.is_set():
                return 0 if sim.finish(EXIT_TIMEOUT) == 0 else 1
            sim.finish(EXIT_TIMEOUT)
            code, why = _simulator_error(sim) if sim.proc.poll() is not None else (1, "")
            print(f"tt1d sim: the simulator did not start within {READY_TIMEOUT:g} s: {why}",
                  file=sys.stderr)
            return code
        ready = sim.truth.ready
        print(json.dumps(ready) if args.json else ready_line(sc, ready, args), flush=True)
        while not stop.is_set() and sim.alive():
            stop.wait(0.2)
        if not stop.is_set():
            code, why = _simulator_error(sim)
            print(f"tt1d sim: the simulator stopped: {why}", file=sys.stderr)
            return code if code else 1
        return 0 if sim.finish(EXIT_TIMEOUT) == 0 else 1
    except UsageError as exc:
        print(f"tt1d sim: {exc}", file=sys.stderr)
        return 2
    finally:
        if sim is not None:
            sim.kill()
        shutil.rmtree(workdir, ignore_errors=True)


def _can_port(text: str) -> int:
    port = integer(text, 0)
    if port > 65535:
        raise argparse.ArgumentTypeError(f"port must be 0-65535, got {port}")
    return port


def register(subparsers) -> None:
    p = subparsers.add_parser("sim", help="the HIL simulator alone, for external tools",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_flags(p, SCENE_FLAGS)
    p.add_argument("--port", type=_can_port, metavar="PORT",
                   help=f"CAN: socketcand port on 127.0.0.1 (default {SOCKETCAND_PORT}; 0: any)")
    p.add_argument("--connection", metavar="CONN",
                   help=f"MAVLink: the vehicle's pymavlink connection string (default "
                        f"{MAVLINK_CONNECTION})")
    p.add_argument("--gcs-connection", action="append", default=[], metavar="CONN",
                   help="MAVLink: a further link with its own stream rates, e.g. a ground "
                        "station (repeatable)")
    p.add_argument("--home", type=geodetic, metavar="LAT,LON,ALT",
                   help="MAVLink: WGS-84 home at the target, deg, deg, m (default ArduPilot "
                        "SITL's)")
    p.add_argument("--bearings-to", type=host_port, metavar="HOST:PORT",
                   help="send bearing frames (drivers.bearing_udp) there")
    p.add_argument("--target-view", metavar="FILE",
                   help="write the taught target view (at the origin, heading 0) there")
    p.add_argument("--config", metavar="FILE",
                   help="tt1d YAML whose robot and transport.can sections the CAN node takes "
                        "(default: the bundled hil-<transport>.yaml)")
    p.add_argument("--record", metavar="FILE",
                   help="record the bus: .log/.asc/.blf (CAN) or .tlog (MAVLink)")
    p.add_argument("--json", action="store_true",
                   help="print the ready event as one JSON object instead of the line")
    p.set_defaults(func=sim_main)
