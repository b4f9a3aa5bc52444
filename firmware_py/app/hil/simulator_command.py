"""The simulator process's command line for a scenario (`simulator_args`), and whether
kernel SocketCAN can carry the bus here (`kernel_can_unavailable`).

Durations and rates on these command lines are simulated (both simulators' clocks run
``time_scale`` times faster than the wall, docs/hil.md); the harness's wall-time figures
are converted here, by `firmware_py.core.clock.ScaledClock` at the scenario's scale.
"""

from __future__ import annotations

import socket
from pathlib import Path

import yaml

from firmware_py.core.clock import ScaledClock
from hil_sim.scenario import node_config

STATUS_PERIOD_WALL = 0.5  # wall s between status events (progress display: 2 per wall s)
LIFETIME_SLACK = 30.0     # wall s the simulator outlives the harness's own wall limit


def simulator_args(sc, cfg, workdir: Path, *, bearing_port: int, mavlink_port: int | None,
                   record: str | None, vehicle_port: int | None = None,
                   truth_port: int | None = None) -> list[str]:
    """Command line (after ``python -m``) of the simulator process for scenario ``sc``
    and the controller's validated config ``cfg``; its files go to ``workdir``. The
    MAVLink vehicle sends (udpout) to ``vehicle_port`` (MAVProxy's master port when
    routed) or else straight to the controller's ``mavlink_port``. ``camera: rendered``:
    no bearing frames, the true pose goes to ``truth_port`` instead (`hil_sim.truth_udp`)."""
    view = workdir / "target_view.json"
    clock = ScaledClock(sc.time_scale)          # the simulator's: wall s <-> simulated s
    # bounded lifetime: the harness's wall limit plus the settle time and some slack
    lifetime = clock.sim_seconds(sc.max_wall_time + LIFETIME_SLACK) + sc.settle_time
    timing = ["--status-rate", f"{1.0 / clock.sim_seconds(STATUS_PERIOD_WALL):.6g}",
              "--duration", f"{lifetime:.1f}"]
    rendered = sc.camera == "rendered"
    if rendered and truth_port is None:
        raise ValueError("camera: rendered needs the truth pose port")
    truth = ["--truth-udp", f"127.0.0.1:{truth_port}"] if rendered else []
    if sc.transport == "can":
        node_yaml = workdir / "node.yaml"
        can = cfg.transport.can.model_dump(mode="json")
        node_yaml.write_text(yaml.safe_dump(node_config(
            sc, cfg.robot.model_dump(mode="json"), can, None if rendered else bearing_port),
            sort_keys=False))
        args = ["hil_sim.can_node", "--config", str(node_yaml), "--target-view", str(view),
                "--truth-log", str(workdir / "truth.csv"), *timing, *truth]
        if sc.can_interface == "socketcand":
            args += ["--serve", "--port", "0"]
        else:
            args += ["--interface", "socketcan", "--channel", sc.can_channel, "--no-serve"]
        if record:
            args += ["--record-can", record]
        return args
    scen = workdir / "vehicle-scenario.yaml"
    scen.write_text(yaml.safe_dump(sc.resolved(), sort_keys=False))
    port = mavlink_port if vehicle_port is None else vehicle_port
    bearings = [] if rendered else ["--bearings-out", f"127.0.0.1:{bearing_port}"]
    args = ["hil_sim.mavlink_vehicle", "--connection", f"udpout:127.0.0.1:{port}",
            "--scenario", str(scen), *bearings, *truth, "--target-view", str(view), *timing]
    if record:
        args += ["--record-mavlink", record]
    return args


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
