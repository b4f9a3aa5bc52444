"""The HIL base node: two simulated ODrive axes on a CAN bus, driving the shared plant.

`BaseNode` is the pure core (no clock, no I/O): CANSimple commands and requests in
(`handle`), time advanced explicitly (`advance(now)` steps both
`hil_sim.odrive_axis.OdriveAxis` models and the `hil_sim.plant.Unicycle`, and returns the
answers to requests and the frames due: heartbeats every ``heartbeat_period``, encoder
estimates every ``encoder_period``). The firmware version is the ``can`` section's
(``firmware``: 0.6 or 0.5, docs/can.md). Wheel speeds become (v, w) through
`firmware_py.core.kinematics.body_velocity` with the robot geometry and wheel directions
of `firmware_py.core.robot.RobotConfig`. Garbage frames for our node ids (too short,
unknown cmd ids, NaN floats) are counted and ignored.

`main` is the process (``python -m hil_sim.can_node``): it optionally serves the bus
itself (`hil_sim.socketcand_server`, default when the interface is socketcand and no
external server is named), connects with python-can like any other client
(`drivers.can_bus.make_bus`, as the controller's driver does), publishes
bearing frames of a seeded landmark world over UDP (`drivers.bearing_udp`) at
``bearing_rate``, records the bus with python-can's own writers (``--record-can
FILE.log|.asc|.blf``; every frame stamped when the node received or sent it, so the log
is in time order), writes ground truth (``--truth-log FILE.csv``), the receive times
of every Set_Input_Vel (``--cmd-log FILE.csv``) and a final JSON summary (``--stats
FILE``, the fields of the ``exit`` event). Its stdout is the event protocol of
`hil_sim.events`: ``ready`` (with the bus port) once it is on the bus, ``status`` (ground
truth: `BaseNode.status`) at ``--status-rate`` Hz, ``exit`` (the same fields, the counters
and the server's statistics). Time runs ``node.time_scale`` times faster than the wall
(`firmware_py.core.clock.ScaledClock`, counting from 0); ``--duration`` and every period
and rate are simulated. SIGTERM/SIGINT: clean exit; SIGUSR1: heartbeats off/on (to test the
controller's heartbeat timeout). A lost stdout (the harness gone) does not stop it: it
serves ``--orphan-timeout`` more seconds, so the axes' watchdog stops the wheels, and
hands the harness's directory over at exit (`hil_sim.handoff`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import signal
import sys
import time
from collections import Counter
from pathlib import Path

import can
import numpy as np
from pydantic import BaseModel, Field, ValidationError

from drivers import cansimple as cs
from drivers.bearing_udp import BearingUdpSender
from drivers.can_bus import make_bus
from drivers.config import CanTransportConfig
from firmware_py.core.clock import MAX_TIME_SCALE, ScaledClock, TimeScale
from firmware_py.core.config import REFERENCE_FRAMES
from firmware_py.core.kinematics import body_velocity
from firmware_py.core.robot import RobotConfig
from firmware_py.core.schema import STRICT, ConfigError, read_yaml
from firmware_py.core.views import average_frames
from firmware_py.vision.target_view import save_target_view
from hil_sim.cli_args import count, key_file, loopback_address, parse_pose, positive
from hil_sim.config import ROOM_SCENE, PlantConfig, SensorConfig, WorldConfig
from hil_sim.events import emit, truth_fields
from hil_sim.handoff import Orphan, run_simulator
from hil_sim.handoff import add_arguments as add_harness_arguments
from hil_sim.odrive_axis import AxisConfig, OdriveAxis, firmware_model
from hil_sim.plant import Unicycle
from hil_sim.sensor import BearingSensor
from hil_sim.socketcand_server import SocketcandServer
from hil_sim.truth_udp import TruthPoseSender
from hil_sim.world import LandmarkWorld

#: Frames taken from the bus per loop turn at most (time keeps advancing under a flood).
MAX_RX_PER_TURN = 1000


class CanNodeConfig(BaseModel):
    """The simulated base node (YAML section ``node``).

    heartbeat_period: s between heartbeats of each axis (ODrive: 100 ms).
    encoder_period:   s between encoder estimates of each axis (10 ms).
    max_substep:      s, longest physics step (substeps between events).
    bearing_rate:     Hz of published bearing frames (0: none).
    bearing_host, bearing_port: where bearing frames go (UDP, None: not published).
    truth_period:     s between ground-truth log rows.
    initial:          initial pose (x m, z m, phi rad).
    seed:             seed of the world, the sensor and the encoder noise.
    time_scale:       simulated seconds per wall second (`check_time_scale`).
    """

    model_config = STRICT

    heartbeat_period: float = Field(default=0.1, gt=0.0, le=10.0)
    encoder_period: float = Field(default=0.01, gt=0.0, le=10.0)
    max_substep: float = Field(default=0.002, gt=0.0, le=0.1)
    bearing_rate: float = Field(default=50.0, ge=0.0, le=1000.0)
    bearing_host: str = "127.0.0.1"
    bearing_port: int | None = Field(default=None, ge=1, le=65535)
    truth_period: float = Field(default=0.02, gt=0.0)
    initial: tuple[float, float, float] = (0.5, -1.4, 0.0)
    seed: int = Field(default=1, ge=0)
    time_scale: TimeScale = 1.0
    axis: AxisConfig = AxisConfig()


class NodeFileConfig(BaseModel):
    """A node YAML file: sections ``can``, ``robot``, ``node``, ``plant``, ``world``, ``sensor``."""

    model_config = STRICT

    can: CanTransportConfig = CanTransportConfig()
    robot: RobotConfig = RobotConfig()
    node: CanNodeConfig = CanNodeConfig()
    plant: PlantConfig = PlantConfig()
    world: WorldConfig = ROOM_SCENE
    sensor: SensorConfig = SensorConfig()


class BaseNode:
    """Two axes + the plant; pure: time only moves through `advance(now)`.

    Speaks the CANSimple of ``can_config.firmware`` (`drivers.cansimple.protocol`) and
    behaves as that firmware where a client can tell (`hil_sim.odrive_axis.FirmwareModel`).
    Requests (remote or zero-length frames of Get_Encoder_Estimates, and of Get_Error on
    0.6) are answered: the replies come first in the next `advance` (or `take_replies`).
    """

    def __init__(self, can_config: CanTransportConfig, robot: RobotConfig,
                 config: CanNodeConfig | None = None, plant_config: PlantConfig | None = None,
                 rng: np.random.Generator | None = None, t0: float = 0.0):
        self.config = config or CanNodeConfig()
        self.robot = robot
        self.rng = rng if rng is not None else np.random.default_rng(self.config.seed)
        self.t = float(t0)
        self.proto = cs.protocol(can_config.firmware)
        self.firmware = firmware_model(can_config.firmware)
        self.node_ids = (can_config.left_node_id, can_config.right_node_id)
        self.directions = (robot.left_wheel_direction, robot.right_wheel_direction)
        self.axes = {nid: OdriveAxis(self.config.axis, t0, self.firmware)
                     for nid in self.node_ids}
        self.plant = Unicycle(self.config.initial, plant_config)
        self.counters: Counter = Counter()
        self.heartbeats_enabled = True
        self._next_hb = self.t
        self._next_enc = self.t
        self._replies: list[can.Message] = []
        self.body = (0.0, 0.0)

    def axis(self, side: str) -> OdriveAxis:
        return self.axes[self.node_ids[0 if side == "left" else 1]]

    # bus in ---------------------------------------------------------------------------

    def handle(self, msg: can.Message) -> cs.CanSimpleMessage | None:
        """Apply one received frame at the current time; returns it decoded (None: ignored).

        Every standard frame with one of our node ids feeds that axis' watchdog, even a
        malformed one (the firmware feeds before it looks at the command)."""
        if msg.is_error_frame or msg.is_extended_id:
            self.counters["foreign"] += 1
            return None
        node_id, _ = cs.split_id(msg.arbitration_id)
        if node_id not in self.axes:
            self.counters["foreign"] += 1
            return None
        axis = self.axes[node_id]
        axis.feed_watchdog()
        try:
            decoded = self.proto.decode(msg)
        except cs.CanSimpleError as exc:
            self.counters["garbage"] += 1
            self.counters[f"garbage_{exc.reason}"] += 1
            return None
        name = cs.MESSAGE_NAMES[decoded.cmd]
        if decoded.request:
            return decoded if self._answer(node_id, decoded.cmd) else None
        sig = decoded.signals
        self.counters[f"rx_{name}"] += 1
        if decoded.cmd == cs.Cmd.SET_INPUT_VEL:
            axis.set_input_vel(sig["Input_Vel"], sig["Input_Torque_FF"])
        elif decoded.cmd == cs.Cmd.SET_AXIS_STATE:
            if not axis.request_state(sig["Axis_Requested_State"]):
                self.counters["refused_state_requests"] += 1
        elif decoded.cmd == cs.Cmd.SET_CONTROLLER_MODE:
            axis.set_controller_mode(sig["Control_Mode"], sig["Input_Mode"])
        elif decoded.cmd == cs.Cmd.CLEAR_ERRORS:
            for a in (self.axes.values() if self.firmware.clear_errors_whole_board
                      else (axis,)):
                a.clear_errors()
        elif decoded.cmd == cs.Cmd.ESTOP:
            axis.estop()
        else:  # a heartbeat / estimate / error report claiming to be one of our axes
            self.counters["conflicting_status"] += 1
            return None
        return decoded

    def _answer(self, node_id: int, cmd: cs.Cmd) -> bool:
        axis = self.axes[node_id]
        if cmd == cs.Cmd.GET_ENCODER_ESTIMATES:
            reply = self.proto.encoder_estimates(node_id, *axis.estimates(self.rng))
        elif cmd == cs.Cmd.GET_ERROR:
            reply = self.proto.get_error(node_id, axis.error, axis.error)
        else:  # the heartbeat is cyclic only
            self.counters["unanswered_requests"] += 1
            return False
        self._replies.append(reply)
        self.counters[f"answered_{cs.MESSAGE_NAMES[cmd]}"] += 1
        return True

    def take_replies(self) -> list[can.Message]:
        """The answers to requests handled since the last call (or `advance`)."""
        out, self._replies = self._replies, []
        return out

    # time -----------------------------------------------------------------------------

    def _step_physics(self, dt: float) -> None:
        mean = [self.axes[n].step(dt) / dt * d
                for n, d in zip(self.node_ids, self.directions, strict=True)]
        r = self.robot
        v, w = body_velocity(mean[0], mean[1], r.wheel_radius, r.wheel_separation, r.gear_ratio)
        self.body = (v, w)
        self.plant.step(v, w, dt)

    def advance(self, now: float) -> list[can.Message]:
        """Step everything to time now (s); returns pending replies, then the frames due
        meanwhile, in order."""
        out = self.take_replies()
        if not math.isfinite(now):
            raise ValueError(f"now must be finite, got {now}")
        while self.t < now:
            next_event = min(self._next_hb, self._next_enc, now)
            dt = min(next_event - self.t, self.config.max_substep)
            if dt > 1e-9:
                self._step_physics(dt)
                self.t += dt
            if self.t >= self._next_hb - 1e-9:
                self._emit_heartbeats(out)
            if self.t >= self._next_enc - 1e-9:
                self._emit_estimates(out)
            if dt <= 1e-9 and next_event >= now:
                break
        return out

    def _emit_heartbeats(self, out: list[can.Message]) -> None:
        period = self.config.heartbeat_period
        self._next_hb = max(self._next_hb + period, self.t + 0.5 * period)
        if not self.heartbeats_enabled:
            return
        for n in self.node_ids:
            a = self.axes[n]
            out.append(self.proto.heartbeat(n, a.error, int(a.state)))
            self.counters["tx_heartbeat"] += 1

    def _emit_estimates(self, out: list[can.Message]) -> None:
        period = self.config.encoder_period
        self._next_enc = max(self._next_enc + period, self.t + 0.5 * period)
        for n in self.node_ids:
            pos, vel = self.axes[n].estimates(self.rng)
            out.append(self.proto.encoder_estimates(n, pos, vel))
            self.counters["tx_encoder"] += 1

    def snapshot(self) -> dict:
        """Ground truth now, flat (a row of the ``--truth-log`` CSV): t, x, z, phi, body
        velocity, wheel velocities, axis states and errors."""
        x, z, phi = self.plant.pose
        return {"t": self.t, "x": x, "z": z, "phi": phi, **self._axes_truth()}

    def status(self) -> dict:
        """Ground truth now as the ``status`` / ``exit`` event fields: ``t``, ``pose``
        [x, z, phi] (`hil_sim.events.truth_fields`), body velocity, wheel velocities,
        axis states and errors."""
        return {**truth_fields(self.t, self.plant.pose), **self._axes_truth()}

    def _axes_truth(self) -> dict:
        left, right = (self.axes[n] for n in self.node_ids)
        return {"v": self.body[0], "w": self.body[1],
                "left_vel": left.vel, "right_vel": right.vel,
                "left_state": int(left.state), "right_state": int(right.state),
                "left_error": left.error, "right_error": right.error}


# ------------------------------------------------------------------------------ process
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hil_sim.can_node",
                                description="Simulated ODrive base on a CAN bus.")
    p.add_argument("--config", type=Path,
                   help="YAML with sections can/robot/node/plant/world/sensor")
    p.add_argument("--interface", help="python-can interface (default from config: socketcand)")
    p.add_argument("--channel")
    p.add_argument("--host")
    p.add_argument("--port", type=int, help="socketcand port (0 with --serve: ephemeral)")
    p.add_argument("--serve", dest="serve", action="store_true", default=None,
                   help="serve the socketcand bus in this process (default for socketcand)")
    p.add_argument("--no-serve", dest="serve", action="store_false")
    p.add_argument("--initial", type=parse_pose, help="x,z,phi_deg")
    p.add_argument("--seed", type=int)
    p.add_argument("--landmarks", type=int)
    p.add_argument("--noise-deg", type=float)
    p.add_argument("--outlier-ratio", type=float)
    p.add_argument("--bearing-udp", help="HOST:PORT to publish bearing frames to")
    p.add_argument("--bearing-rate", type=float, help="Hz")
    p.add_argument("--bearing-key-file", dest="bearing_key", type=key_file, metavar="PATH",
                   help="tag bearing frames with the HMAC-SHA256 key in this file")
    p.add_argument("--truth-udp", metavar="HOST:PORT", type=loopback_address,
                   help="simulator only: stream the true pose (hil_sim.truth_udp) for the "
                        "rendered camera of `tt1d hil --camera rendered`")
    p.add_argument("--truth-rate", type=positive, default=100.0,
                   help="Hz (simulated) of the --truth-udp stream")
    p.add_argument("--time-scale", type=float,
                   help=f"simulated seconds per wall second, at most {MAX_TIME_SCALE:g} "
                        "(node.time_scale)")
    p.add_argument("--record-can", type=Path, help=".log/.asc/.blf (python-can writers)")
    p.add_argument("--truth-log", type=Path, help="ground truth CSV")
    p.add_argument("--cmd-log", type=Path, help="CSV of Set_Input_Vel receive times")
    p.add_argument("--stats", type=Path, help="final JSON summary (the exit event's fields)")
    p.add_argument("--duration", type=positive, help="exit after this many simulated seconds")
    p.add_argument("--status-rate", type=float, default=0.0,
                   help="print 'status' events (ground truth) at this many Hz (simulated; "
                        "0: off)")
    p.add_argument("--target-view", type=Path,
                   help="write the target view (measured at the origin, heading 0; no "
                        "outliers) as a firmware_py.app.config target view JSON file")
    p.add_argument("--teach-frames", type=count, default=REFERENCE_FRAMES, metavar="N",
                   help="frames of the still camera averaged into the --target-view "
                        "(firmware_py.core.views.average_frames; default 10)")
    add_harness_arguments(p)
    return p


def load_config(args: argparse.Namespace) -> NodeFileConfig:
    """File config (if any) with the command-line overrides applied; raises ValueError."""
    raw = {}
    if args.config is not None:
        try:
            raw = read_yaml(args.config)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
    try:
        cfg = NodeFileConfig.model_validate(raw)
        d = cfg.model_dump()
        for key, section, field in (("interface", "can", "interface"),
                                    ("channel", "can", "channel"),
                                    ("host", "can", "host"), ("port", "can", "port"),
                                    ("seed", "node", "seed"), ("landmarks", "world", "landmarks"),
                                    ("noise_deg", "sensor", "noise_deg"),
                                    ("outlier_ratio", "sensor", "outlier_ratio"),
                                    ("bearing_rate", "node", "bearing_rate"),
                                    ("time_scale", "node", "time_scale"),
                                    ("initial", "node", "initial")):
            value = getattr(args, key)
            if value is not None:
                d[section][field] = value
        if args.bearing_udp:
            host, _, port = args.bearing_udp.rpartition(":")
            d["node"]["bearing_host"], d["node"]["bearing_port"] = host or "127.0.0.1", int(port)
        serving = args.serve if args.serve is not None else d["can"]["interface"] == "socketcand"
        if serving and d["can"]["port"] == 0:
            d["can"]["port"] = 1  # placeholder; replaced by the bound port
        return NodeFileConfig.model_validate(d)
    except (ValidationError, ValueError) as exc:
        raise ValueError(str(exc)) from None


class _Recorder:
    """Bus traffic to a python-can writer (None: disabled), in time order: every frame is
    stamped when this process receives or sends it, on one monotonic clock (wall time at
    start + elapsed), so the log is the bus as the node sees it. A received frame's
    socketcand stamp (the server's receive time) is not used: frames cross in flight, so
    those stamps interleave with the node's own."""

    def __init__(self, path: Path | None):
        self.logger = can.Logger(str(path)) if path is not None else None
        self._offset = time.time() - time.monotonic()

    def __call__(self, msg: can.Message, received: bool) -> None:
        if self.logger is not None:
            msg.timestamp = time.monotonic() + self._offset
            msg.is_rx = received
            self.logger(msg)

    def stop(self) -> None:
        if self.logger is not None:
            self.logger.stop()


def _fail(error: str, event: str = "fault") -> None:
    """Report a reason to stop: one stderr line and one protocol event."""
    print(f"can_node: {error}", file=sys.stderr)
    emit(event, error=error)


def main(argv: list[str] | None = None) -> int:
    return run_simulator(build_parser(), _main, argv)


def _main(args: argparse.Namespace, orphan: Orphan) -> int:
    try:
        cfg = load_config(args)
    except (OSError, ValueError) as exc:
        _fail(f"bad configuration: {exc}", "bad_config")
        return 2
    serving = args.serve if args.serve is not None else cfg.can.interface == "socketcand"
    with contextlib.ExitStack() as stack:
        server = None
        can_cfg = cfg.can
        if serving:
            port = 0 if args.port == 0 else cfg.can.port
            server = SocketcandServer(cfg.can.host, port)
            try:
                server.start()
            except OSError as exc:
                _fail(f"cannot serve socketcand on {cfg.can.host}:{port}: {exc}")
                return 2
            stack.callback(server.stop)
            can_cfg = cfg.can.model_copy(update={"port": server.port})
        try:
            bus = make_bus(can_cfg)
        except Exception as exc:  # noqa: BLE001 - any failure to join the bus ends the process
            _fail(f"cannot open the bus: {type(exc).__name__}: {exc}")
            return 1
        stack.callback(_shutdown, bus)
        truth = (csv.writer(stack.enter_context(open(args.truth_log, "w", newline="")))
                 if args.truth_log else None)
        cmds = (csv.writer(stack.enter_context(open(args.cmd_log, "w", newline="")))
                if args.cmd_log else None)
        return _serve(args, cfg, can_cfg, bus, server, stack, truth=truth, cmds=cmds,
                      orphan=orphan)


def _shutdown(bus: can.BusABC) -> None:
    with contextlib.suppress(Exception):
        bus.shutdown()


def _serve(args: argparse.Namespace, cfg: NodeFileConfig, can_cfg: CanTransportConfig,
           bus: can.BusABC, server, stack: contextlib.ExitStack, *, truth, cmds,
           orphan: Orphan) -> int:
    """Run the node on ``bus`` until SIGTERM/SIGINT, ``--duration`` (simulated s), the
    orphan timeout after stdout was lost (``orphan``) or a bus error; the ``exit`` event
    is printed in every case. ``truth`` / ``cmds``: CSV writers
    of the ground-truth and command logs (None: off); outputs close with ``stack``.
    Returns the exit code."""
    ncfg = cfg.node
    world_rng, sensor_rng, enc_rng = np.random.default_rng(ncfg.seed).spawn(3)
    node = BaseNode(can_cfg, cfg.robot, ncfg, cfg.plant, rng=enc_rng)
    x0, z0, _ = ncfg.initial
    world = LandmarkWorld.random(world_rng, cfg.world, path=[(x0, z0), (0.0, 0.0)])
    sensor = BearingSensor(world, cfg.sensor, rng=sensor_rng)
    if args.target_view is not None:
        burst = sensor.measure_still((0.0, 0.0, 0.0), args.teach_frames, outliers=False)
        save_target_view(args.target_view, average_frames(burst))
    sender = None
    if ncfg.bearing_port is not None and ncfg.bearing_rate > 0:
        sender = BearingUdpSender(ncfg.bearing_host, ncfg.bearing_port, key=args.bearing_key)
        stack.callback(sender.close)
    truth_out = None
    if args.truth_udp:
        truth_out = TruthPoseSender(*args.truth_udp)
        stack.callback(truth_out.close)
    try:
        record = _Recorder(args.record_can)
    except (OSError, ValueError) as exc:   # python-can: unknown suffix, unwritable path
        _fail(f"cannot record the bus to {args.record_can}: {exc}", "bad_config")
        return 2
    stack.callback(record.stop)
    if truth:
        truth.writerow(list(node.snapshot().keys()))
    if cmds:
        cmds.writerow(["rx_wall", "bus_stamp", "arb_id", "data"])

    running = [True]

    def _term(signum, frame):
        running[0] = False

    def _toggle(signum, frame):
        node.heartbeats_enabled = not node.heartbeats_enabled

    signal.signal(signal.SIGTERM, _term)
    signal.signal(signal.SIGINT, _term)
    signal.signal(signal.SIGUSR1, _toggle)

    clock = ScaledClock(ncfg.time_scale)
    bearing_period = 1.0 / ncfg.bearing_rate if ncfg.bearing_rate > 0 else math.inf
    truth_period = 1.0 / args.truth_rate
    status_period = 1.0 / args.status_rate if args.status_rate > 0 else math.inf
    next_bearing = next_truth = next_truth_udp = 0.0
    next_status = 0.0 if args.status_rate > 0 else math.inf
    duration = math.inf if args.duration is None else args.duration
    exit_code = 0
    emit("ready", port=can_cfg.port, interface=can_cfg.interface, channel=can_cfg.channel,
         landmarks=len(world), time_scale=ncfg.time_scale)

    def send(frames: list[can.Message]) -> None:
        for m in frames:
            bus.send(m)
            record(m, received=False)

    try:
        while running[0]:
            now = clock.now()
            if now > duration or orphan.expired(now):
                break
            wait = min(node._next_enc, node._next_hb, next_bearing) - now
            received = []  # (frame, wall receive time, bus stamp)
            msg = bus.recv(timeout=min(clock.wall_seconds(max(0.0, wait)), 0.01))
            while msg is not None:
                received.append((msg, time.time(), msg.timestamp))
                record(msg, received=True)
                if len(received) >= MAX_RX_PER_TURN:
                    break
                msg = bus.recv(timeout=0.0)
            now = clock.now()
            send(node.advance(now))
            for msg, rx_wall, bus_stamp in received:
                decoded = node.handle(msg)
                if cmds and decoded is not None and decoded.cmd == cs.Cmd.SET_INPUT_VEL:
                    cmds.writerow([f"{rx_wall:.6f}", f"{bus_stamp:.6f}",
                                   f"{msg.arbitration_id:03x}", msg.data.hex()])
            send(node.take_replies())
            if sender is not None and now >= next_bearing:
                next_bearing = max(next_bearing + bearing_period, now - bearing_period)
                frame = sensor.measure(node.plant.pose, stamp=now)
                sender.send(frame, age=0.0)
                node.counters["tx_bearing_frames"] += 1
            if truth_out is not None and now >= next_truth_udp:
                next_truth_udp = max(next_truth_udp + truth_period, now - truth_period)
                truth_out.send(now, node.plant.pose)
            if now >= next_status:
                next_status = now + status_period
                emit("status", **node.status())
            if truth and now >= next_truth:
                next_truth = max(next_truth + ncfg.truth_period, now)
                truth.writerow(list(node.snapshot().values()))
    except (OSError, can.CanError) as exc:
        _fail(f"bus lost: {type(exc).__name__}: {exc}")
        exit_code = 1
    finally:
        stats = {**node.status(), "counters": dict(node.counters),
                 "server": dict(server.stats) if server else None}
        emit("exit", **stats)
        if args.stats:
            args.stats.write_text(json.dumps(stats))
    return exit_code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
