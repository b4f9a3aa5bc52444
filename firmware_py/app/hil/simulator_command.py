"""The simulator process's command line, for `tt1d hil` (`simulator_args`) and `tt1d sim`
(`simulator_command`), and whether kernel SocketCAN can carry the bus here
(`kernel_can_unavailable`).

Durations and rates on these command lines are simulated (both simulators' clocks run
``time_scale`` times faster than the wall, docs/hil.md); the harness's wall-time figures
are converted here, by `firmware_py.core.clock.ScaledClock` at the scenario's scale.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass
from pathlib import Path

import yaml

from firmware_py.core.clock import ScaledClock
from hil_sim.scenario import SIMULATORS, node_config

STATUS_PERIOD_WALL = 0.5  # wall s between status events (progress display: 2 per wall s)
LIFETIME_SLACK = 30.0     # wall s the simulator outlives the harness's own wall limit


@dataclass(frozen=True)
class SimEndpoints:
    """Where the simulator serves and sends.

    can_port:     socketcand port the CAN node serves on 127.0.0.1 (0: ephemeral).
    mavlink:      the vehicle's pymavlink connection string.
    bearings_to:  (host, port) of the bearing frames (None: none are sent).
    truth_port:   127.0.0.1 port of the true-pose stream (`camera: rendered`; None: off).
    target_view:  where the simulator writes the taught target view (None: not written).
    """

    can_port: int = 0
    mavlink: str = "udpout:127.0.0.1:14550"
    bearings_to: tuple[str, int] | None = None
    truth_port: int | None = None
    target_view: Path | None = None


def simulator_command(sc, workdir: Path, *, robot: dict, can: dict, endpoints: SimEndpoints,
                      status_rate: float = 0.0, duration: float | None = None,
                      record: str | None = None) -> list[str]:
    """Command line (after ``python -m``) of the simulator of scenario ``sc``
    (`hil_sim.scenario.SIMULATORS`): the CAN node
    (with the controller's ``robot`` and ``can`` sections, so geometry, wheel directions
    and node ids agree) or the MAVLink vehicle; its files go to ``workdir``.
    ``status_rate`` (Hz) and ``duration`` (s, None: until SIGTERM) are simulated."""
    timing = ["--status-rate", f"{status_rate:.6g}"]
    if duration is not None:
        timing += ["--duration", f"{duration:.1f}"]
    view = ["--target-view", str(endpoints.target_view)] if endpoints.target_view else []
    truth = ([] if endpoints.truth_port is None
             else ["--truth-udp", f"127.0.0.1:{endpoints.truth_port}"])
    bearings = endpoints.bearings_to
    if sc.transport == "can":
        node = node_config(sc, robot, can, None if bearings is None else bearings[1])
        if bearings is not None:
            node["node"]["bearing_host"] = bearings[0]
        node_yaml = workdir / "node.yaml"
        node_yaml.write_text(yaml.safe_dump(node, sort_keys=False))
        args = [SIMULATORS["can"], "--config", str(node_yaml), *view,
                "--truth-log", str(workdir / "truth.csv"), *timing, *truth]
        if sc.can_interface == "socketcand":
            args += ["--serve", "--port", str(endpoints.can_port)]
        else:
            args += ["--interface", "socketcan", "--channel", sc.can_channel, "--no-serve"]
        if record:
            args += ["--record-can", record]
        return args
    scen = workdir / "vehicle-scenario.yaml"
    scen.write_text(yaml.safe_dump(sc.resolved(), sort_keys=False))
    out = [] if bearings is None else ["--bearings-out", f"{bearings[0]}:{bearings[1]}"]
    args = [SIMULATORS["mavlink"], "--connection", endpoints.mavlink,
            "--scenario", str(scen), *out, *truth, *view, *timing]
    if record:
        args += ["--record-mavlink", record]
    return args


def simulator_args(sc, cfg, workdir: Path, *, bearing_port: int, mavlink_port: int | None,
                   record: str | None, vehicle_port: int | None = None,
                   truth_port: int | None = None) -> list[str]:
    """`tt1d hil`'s simulator command line for scenario ``sc`` and the controller's
    validated config ``cfg``. The MAVLink vehicle sends (udpout) to ``vehicle_port``
    (MAVProxy's master port when routed) or else straight to the controller's
    ``mavlink_port``. ``camera: rendered``: no bearing frames, the true pose goes to
    ``truth_port`` instead (`hil_sim.truth_udp`). Status events come twice per wall
    second; the lifetime is bounded by the harness's wall limit plus slack, and by
    the simulator's orphan timeout once this process is gone (``--harness-dir``:
    ``workdir``, whose files it then hands over, `hil_sim.handoff`)."""
    clock = ScaledClock(sc.time_scale)          # the simulator's: wall s <-> simulated s
    lifetime = clock.sim_seconds(sc.max_wall_time + LIFETIME_SLACK) + sc.settle_time
    rendered = sc.camera == "rendered"
    if rendered and truth_port is None:
        raise ValueError("camera: rendered needs the truth pose port")
    port = mavlink_port if vehicle_port is None else vehicle_port
    endpoints = SimEndpoints(
        can_port=0, mavlink=f"udpout:127.0.0.1:{port}",
        bearings_to=None if rendered else ("127.0.0.1", bearing_port),
        truth_port=truth_port if rendered else None,
        target_view=workdir / "target_view.json")
    can = cfg.transport.can.model_dump(mode="json") if sc.transport == "can" else {}
    key = cfg.transport.bearing_udp.auth_key_file  # the simulator tags its bearing frames
    keyed = [] if rendered or key is None else ["--bearing-key-file", str(Path(key).resolve())]
    args = simulator_command(sc, workdir, robot=cfg.robot.model_dump(mode="json"), can=can,
                             endpoints=endpoints,
                             status_rate=1.0 / clock.sim_seconds(STATUS_PERIOD_WALL),
                             duration=lifetime, record=record)
    return [args[0], "--harness-dir", str(workdir), *args[1:]] + keyed


def kernel_can_unavailable(channel: str) -> str | None:
    """None when kernel SocketCAN with ``channel`` is usable here, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel has no SocketCAN (AF_CAN: {exc})"
    try:
        s.bind((channel,))
    except OSError as exc:
        return f"no {channel} interface ({exc})"
    finally:
        s.close()
    return None
