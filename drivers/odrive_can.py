"""Base driver for a differential-drive base with two ODrive axes on CAN (CANSimple).

One axis per wheel (node ids configurable). Encodings: `drivers.cansimple`, the
CANSimple of the configured firmware (``firmware``: 0.6 or 0.5; docs/can.md).
Conversions (v, w) <-> wheel rev/s: `firmware_py.core.kinematics`, with the robot geometry
passed in (``wheel_radius``, ``wheel_separation``, ``gear_ratio`` and the per-wheel
direction signs ``left_wheel_direction`` / ``right_wheel_direction``, e.g. a
`firmware_py.core.robot.RobotConfig`).

Non-blocking state machine, advanced only by `arm` and `poll` (times: the loop clock, s):

    idle --arm--> clearing --(both heartbeats: error 0)--> enabling
         --(both heartbeats: CLOSED_LOOP_CONTROL, error 0)--> ready
    arming/ready --(axis error, axis left closed loop, heartbeat timeout, start-up
                    timeout, bus lost)--> faulted (error latched; `arm` starts over)
    any --stop--> idle (zero velocity, then Set_Axis_State IDLE)

clearing sends Clear_Errors to both axes; enabling sends Clear_Errors,
Set_Controller_Mode (VELOCITY_CONTROL, input mode from the config),
Set_Axis_State(CLOSED_LOOP_CONTROL) and Set_Input_Vel(0). Requests are re-sent every
``startup_retry`` s until confirmed by a heartbeat received after the request; no
confirmation within ``startup_timeout`` is a fault.

`send_velocity` sends Set_Input_Vel to both axes on every call (zero unless ready), which
also feeds the axes' watchdogs.

python-can failure modes handled explicitly: a dead socketcand peer makes ``recv``
return None forever (caught by the heartbeat timeout) and ``send`` raise
``BrokenPipeError`` / ``ConnectionResetError`` (``OSError``, not ``CanError``); both
``OSError`` and ``can.CanError`` from ``send``/``recv`` mean "bus lost": the bus is shut
down, the fault latched, and reconnection is attempted every ``reconnect_interval`` s in
a background thread so the loop never blocks (the bus is opened by
`drivers.can_bus.make_bus`, whose socketcand probe makes a refused port fail within
``connect_timeout``).
After a reconnection the driver is idle: `arm` again to drive.

A lost bus is one log line: the fault (``CAN bus lost: CanError: Failed to receive: ...``,
logged by the supervisor), counted in ``bus_lost``. python-can's socketcand client logs
the same failure itself at ERROR, with the whole traceback in the message, before it
raises it; `drivers.can_bus.quiet_python_can` (installed by the driver and `make_bus`)
drops those records.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import can

from drivers import cansimple as cs
from drivers.can_bus import make_bus, quiet_python_can
from drivers.config import CanTransportConfig
from firmware_py.core.kinematics import body_velocity, wheel_speeds
from firmware_py.core.ports import BaseDriver, BaseFeedback, DriverError


class RobotGeometry(Protocol):
    """What the driver needs from the robot description (m, motor rev per wheel rev)."""

    wheel_radius: float
    wheel_separation: float
    gear_ratio: float
    left_wheel_direction: int
    right_wheel_direction: int


@dataclass
class _Axis:
    name: str
    node_id: int
    direction: int
    state: int | None = None
    error: int = 0
    last_hb: float | None = None
    pos: float = math.nan
    vel: float = math.nan
    last_enc: float | None = None
    command: float = 0.0


class OdriveCanDriver(BaseDriver):
    """Two ODrive axes (left, right wheel) over CANSimple; see the module docstring.

    bus_factory: called (possibly in a background thread) to open the bus; default
                 `drivers.can_bus.make_bus(config)`. Tests inject a python-can virtual bus here.
    """

    def __init__(self, config: CanTransportConfig, robot: RobotGeometry, *,
                 bus_factory: Callable[[], can.BusABC] | None = None):
        self.config = config
        self.radius = float(robot.wheel_radius)
        self.separation = float(robot.wheel_separation)
        self.gear_ratio = float(robot.gear_ratio)
        for name in ("radius", "separation", "gear_ratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise DriverError(f"robot {name} must be > 0, got {value}")
        dirs = (int(robot.left_wheel_direction), int(robot.right_wheel_direction))
        if any(d not in (1, -1) for d in dirs):
            raise DriverError(f"wheel directions must be +1 or -1, got {dirs}")
        self.left = _Axis("left", config.left_node_id, dirs[0])
        self.right = _Axis("right", config.right_node_id, dirs[1])
        self._axes = (self.left, self.right)
        self._by_node = {a.node_id: a for a in self._axes}
        self.proto = cs.protocol(config.firmware)
        self._input_mode = (cs.InputMode.VEL_RAMP if config.input_mode == "vel_ramp"
                            else cs.InputMode.PASSTHROUGH)
        self._factory = bus_factory or (lambda: make_bus(config))
        self._bus: can.BusABC | None = None
        self.mode = "idle"  # idle | clearing | enabling | ready | faulted
        self.error: str | None = None
        self.last_rx: float | None = None
        self._arm_start = 0.0
        self._step_sent = 0.0
        self.counters: Counter = Counter()
        self._next_reconnect = 0.0
        self._last_attempt = -math.inf
        self._connecting: threading.Thread | None = None
        self._pending: tuple[can.BusABC | None, BaseException | None] | None = None
        self._lock = threading.Lock()
        self._closed = False
        quiet_python_can()

    # connection ---------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._bus is not None

    def open(self) -> None:
        """Connect now (blocking, bounded by ``connect_timeout`` for socketcand)."""
        if self._bus is not None:
            return
        try:
            self._bus = self._factory()
        except Exception as exc:
            raise DriverError(f"cannot open CAN bus ({self.config.interface} "
                              f"{self.config.channel}): {type(exc).__name__}: {exc}") from exc
        self._closed = False

    def _lost_bus(self, exc: BaseException, now: float) -> None:
        bus, self._bus = self._bus, None
        self.counters["bus_lost"] += 1
        if bus is not None:
            with contextlib.suppress(Exception):   # a dead bus may fail to shut down
                bus.shutdown()
        # python-can's CanError text may embed a whole traceback: keep the message
        text = str(exc).split("Traceback (most recent call last)")[0]
        text = (text.strip().splitlines() or [""])[0].strip()
        self._fault(f"CAN bus lost: {type(exc).__name__}: {text}", now, send_zero=False)
        # next attempt at the next poll, but never sooner than reconnect_interval after the
        # previous attempt (a bus that connects and dies at once is not hammered)
        self._next_reconnect = max(now, self._last_attempt + self.config.reconnect_interval)

    def _reconnect(self, now: float) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is not None:
            self._connecting = None
            bus, exc = pending
            if bus is not None:
                if self._closed:
                    bus.shutdown()
                    return
                self._bus = bus
                self.counters["reconnects"] += 1
                if self.mode != "faulted":
                    self.mode = "idle"
                return
            self.counters["reconnect_failures"] += 1
            self._next_reconnect = now + self.config.reconnect_interval
            return
        if self._connecting is None and now >= self._next_reconnect and not self._closed:
            self._last_attempt = now
            self._next_reconnect = now + self.config.reconnect_interval
            self._connecting = threading.Thread(target=self._connect_worker,
                                                name="odrive-can-reconnect", daemon=True)
            self._connecting.start()

    def _connect_worker(self) -> None:
        try:
            result = (self._factory(), None)
        except Exception as exc:  # noqa: BLE001 - reported through the counters
            result = (None, exc)
        with self._lock:
            self._pending = result

    def _send(self, msg: can.Message, now: float) -> bool:
        if self._bus is None:
            self.counters["tx_dropped"] += 1
            return False
        try:
            self._bus.send(msg)
        except (OSError, can.CanError) as exc:
            self._lost_bus(exc, now)
            return False
        self.counters["tx"] += 1
        return True

    # start-up ------------------------------------------------------------------------

    def arm(self, now: float) -> None:
        """Start the start-up sequence (from idle or after a fault) or advance it."""
        if self.mode in ("idle", "faulted"):
            self.error = None
            self.mode = "clearing"
            self._arm_start = now
            self._send_step(now)
        elif self.mode in ("clearing", "enabling"):
            self._advance_startup(now)

    def _send_step(self, now: float) -> None:
        self._step_sent = now
        self.counters["startup_requests"] += 1
        p = self.proto
        for axis in self._axes:
            self._send(p.clear_errors(axis.node_id), now)
        if self.mode == "enabling":
            for axis in self._axes:
                self._send(p.set_controller_mode(axis.node_id, cs.ControlMode.VELOCITY_CONTROL,
                                                 self._input_mode), now)
                self._send(p.set_axis_state(axis.node_id, cs.AxisState.CLOSED_LOOP_CONTROL), now)
                self._send(p.set_input_vel(axis.node_id, 0.0), now)

    def _fresh(self, axis: _Axis) -> bool:
        return axis.last_hb is not None and axis.last_hb > self._step_sent

    def _advance_startup(self, now: float) -> None:
        if self.mode == "clearing" and all(self._fresh(a) and a.error == 0 for a in self._axes):
            self.mode = "enabling"
            self._send_step(now)
            return
        if self.mode == "enabling" and all(
                self._fresh(a) and a.error == 0 and a.state == cs.AxisState.CLOSED_LOOP_CONTROL
                for a in self._axes):
            self.mode = "ready"
            return
        if now - self._arm_start > self.config.startup_timeout:
            status = ", ".join(self._axis_status(a, now) for a in self._axes)
            self._fault(f"start-up not confirmed within {self.config.startup_timeout:g} s "
                        f"({self.mode}: {status})", now)
            return
        if now - self._step_sent >= self.config.startup_retry:
            self._send_step(now)

    def _axis_status(self, axis: _Axis, now: float) -> str:
        if axis.last_hb is None:
            return f"{axis.name} node {axis.node_id}: no heartbeat"
        state = (cs.AxisState(axis.state).name if axis.state in cs.AxisState._value2member_map_
                 else str(axis.state))
        return (f"{axis.name} node {axis.node_id}: state {state}, error "
                f"{self.proto.describe_error(axis.error)}, heartbeat "
                f"{now - axis.last_hb:.3f} s ago")

    def _fault(self, cause: str, now: float, send_zero: bool = True) -> None:
        if self.error is None:
            self.error = cause
        self.counters["faults"] += 1
        self.mode = "faulted"
        if send_zero:
            for axis in self._axes:
                axis.command = 0.0
                self._send(self.proto.set_input_vel(axis.node_id, 0.0), now)

    # cycle ---------------------------------------------------------------------------

    def send_velocity(self, v: float, w: float, now: float) -> None:
        """Set_Input_Vel for both axes (motor rev/s from v m/s, w rad/s); zero unless ready."""
        if self.mode == "ready" and math.isfinite(v) and math.isfinite(w):
            left, right = wheel_speeds(float(v), float(w), self.radius, self.separation,
                                       self.gear_ratio)
            cmds = (left * self.left.direction, right * self.right.direction)
            if not all(math.isfinite(c) and abs(c) <= cs.FLOAT32_MAX for c in cmds):
                cmds = (0.0, 0.0)
        else:
            if not (math.isfinite(v) and math.isfinite(w)):
                self.counters["non_finite_commands"] += 1
            cmds = (0.0, 0.0)
        for axis, cmd in zip(self._axes, cmds, strict=True):
            axis.command = cmd
            if not self._send(self.proto.set_input_vel(axis.node_id, cmd), now):
                break

    def poll(self, now: float) -> BaseFeedback:
        """Drain received frames (at most ``max_rx_per_poll``), check health, report."""
        if self._bus is None:
            self._reconnect(now)
        if self._bus is not None:
            self._drain(now)
        if self.mode in ("clearing", "enabling"):
            self._advance_startup(now)
        elif self.mode == "ready" and self._bus is not None:
            self._check_ready(now)
        return self.feedback(now)

    def _drain(self, now: float) -> None:
        for _ in range(self.config.max_rx_per_poll):
            try:
                msg = self._bus.recv(timeout=0.0)
            except (OSError, can.CanError) as exc:
                self._lost_bus(exc, now)
                return
            if msg is None:
                return
            self.counters["rx"] += 1
            self._handle(msg, now)

    def _handle(self, msg: can.Message, now: float) -> None:
        if msg.is_error_frame:
            self.counters["error_frames"] += 1
            return
        if msg.is_extended_id or (msg.arbitration_id >> 5) not in self._by_node:
            self.counters["foreign"] += 1
            return
        try:
            decoded = self.proto.decode(msg)
        except cs.CanSimpleError as exc:
            self.counters["garbage"] += 1
            self.counters[f"garbage_{exc.reason}"] += 1
            return
        axis = self._by_node[decoded.node_id]
        if decoded.request:  # another host polling our axes
            self.counters["requests_seen"] += 1
        elif decoded.cmd == cs.Cmd.HEARTBEAT:
            axis.error = int(decoded.signals["Axis_Error"])
            axis.state = int(decoded.signals["Axis_State"])
            axis.last_hb = now
            self.last_rx = now
        elif decoded.cmd == cs.Cmd.GET_ENCODER_ESTIMATES:
            axis.pos = float(decoded.signals["Pos_Estimate"])
            axis.vel = float(decoded.signals["Vel_Estimate"])
            axis.last_enc = now
            self.last_rx = now
        elif decoded.cmd in cs.AXIS_TO_HOST:  # an answer to someone else's request
            self.counters["other_status"] += 1
        else:  # a host command for our axes from someone else on the bus
            self.counters["foreign_commands"] += 1

    def _check_ready(self, now: float) -> None:
        for axis in self._axes:
            if axis.last_hb is None or now - axis.last_hb > self.config.heartbeat_timeout:
                age = "never" if axis.last_hb is None else f"{now - axis.last_hb:.3f} s ago"
                self._fault(f"{axis.name} axis (node {axis.node_id}) heartbeat timeout "
                            f"(last {age}, timeout {self.config.heartbeat_timeout:g} s)", now)
                return
            if axis.error:
                self._fault(f"{axis.name} axis (node {axis.node_id}) error "
                            f"{self.proto.describe_error(axis.error)}", now)
                return
            if axis.state != cs.AxisState.CLOSED_LOOP_CONTROL:
                self._fault(f"{axis.name} axis (node {axis.node_id}) left closed loop "
                            f"({self._axis_status(axis, now)})", now)
                return

    def feedback(self, now: float) -> BaseFeedback:
        """The current `BaseFeedback` (no I/O)."""
        fresh = all(a.last_enc is not None and now - a.last_enc <= self.config.heartbeat_timeout
                    for a in self._axes)
        v = w = math.nan
        pos = (math.nan, math.nan)
        if fresh:
            v, w = body_velocity(self.left.vel * self.left.direction,
                                 self.right.vel * self.right.direction,
                                 self.radius, self.separation, self.gear_ratio)
        if all(a.last_enc is not None for a in self._axes):
            pos = tuple(a.pos * a.direction / self.gear_ratio for a in self._axes)
        extra = {
            "mode": self.mode,
            "connected": self._bus is not None,
            "axis_state": tuple(a.state for a in self._axes),
            "axis_error": tuple(a.error for a in self._axes),
            "wheel_command": tuple(a.command for a in self._axes),
            "counters": dict(self.counters),
        }
        return BaseFeedback(ready=self.mode == "ready", error=self.error, last_rx=self.last_rx,
                            v=v, w=w, wheel_pos=pos, extra=extra)

    # shutdown ------------------------------------------------------------------------

    def stop(self) -> None:
        """Zero velocity, then IDLE on both axes. Never raises."""
        try:
            now = self.last_rx or 0.0
            for axis in self._axes:
                axis.command = 0.0
            for axis in self._axes:
                if not self._send(self.proto.set_input_vel(axis.node_id, 0.0), now):
                    break
            for axis in self._axes:
                if not self._send(self.proto.set_axis_state(axis.node_id, cs.AxisState.IDLE),
                                  now):
                    break
            if self.mode != "faulted":
                self.mode = "idle"
        except Exception:  # noqa: BLE001 - stop must never raise
            self.counters["stop_errors"] += 1

    def close(self) -> None:
        """Shut the bus down (call `stop` first); waits briefly for a reconnect thread."""
        self._closed = True
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):   # the bus is dropped either way
                bus.shutdown()
        thread = self._connecting
        if thread is not None:
            thread.join(timeout=self.config.connect_timeout + 0.5)
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is not None and pending[0] is not None:
            with contextlib.suppress(Exception):   # the bus is dropped either way
                pending[0].shutdown()
