"""A MAVLink vehicle that behaves like ArduPilot Rover where tt1d depends on it.

Two layers:

* `RoverModel` — pure and clock-free (every method takes `now`, s): flight mode, armed
  state, COMMAND_LONG handling with MAV_RESULT codes, GUIDED velocity / yaw-rate
  targets and the GUIDED timeout (GUID_TIMEOUT, 3 s by default: when targets stop
  arriving the rover stops), integrating the shared plant `hil_sim.plant.Unicycle`.
* `MavlinkVehicle` — the endpoint: a pymavlink connection (MAVLink 2, optional
  signing) that heartbeats as MAV_TYPE_GROUND_ROVER / MAV_AUTOPILOT_ARDUPILOTMEGA,
  answers commands with COMMAND_ACK, streams ATTITUDE and LOCAL_POSITION_NED, can
  record a .tlog and can publish simulated bearing frames. `main()` runs it as a
  process (`python -m hil_sim.mavlink_vehicle --help`).

Rover semantics copied (ArduPilot Rover GCS_Mavlink.cpp / mode_guided.cpp):
* SET_POSITION_TARGET_LOCAL_NED is obeyed only in GUIDED and armed, and only when the
  acceleration fields are ignored; with velocity and yaw rate given, speed =
  |(vx, vy)| with the sign of vx, turn rate = yaw_rate (rad/s, positive clockwise
  seen from above, NED). Other type masks (position, heading) are ignored here.
* Arming is refused in modes that forbid it (configurable; INITIALISING by default)
  and can be made to fail for tests (`refuse_arm`, like a failed pre-arm check).

Frames: the plant is in the paper's frame (x, z, phi); the vehicle reports NED with
north = z, east = x, yaw = -phi (drivers.mavlink_protocol.pose_to_ned).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import select
import signal
import sys
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from drivers.bearing_udp import BearingUdpSender
from drivers.config import MavlinkTransportConfig
from drivers.mavlink_protocol import (
    ROVER_MODE_NAMES,
    ROVER_MODES,
    drain,
    ensure_mavlink2,
    mode_name,
    pose_to_ned,
)
from drivers.mavlink_tlog import TlogWriter
from firmware_py.core.clock import MAX_TIME_SCALE, ScaledClock, check_time_scale
from firmware_py.vision.target_view import save_target_view
from hil_sim.cli_args import loopback_address, positive
from hil_sim.config import PAPER_SCENE, PlantConfig, SensorConfig
from hil_sim.events import emit, truth_fields
from hil_sim.plant import Unicycle
from hil_sim.scenario import Scenario, load_scenario
from hil_sim.sensor import BearingSensor
from hil_sim.truth_udp import TruthPoseSender
from hil_sim.world import LandmarkWorld

mavlink = ensure_mavlink2()
from pymavlink import mavutil  # noqa: E402

_ACC_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
               | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
               | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
_POS_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
               | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
               | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_VEL_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
               | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE)
_YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_YAW_RATE_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
_BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
_LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED)


class MavlinkVehicleConfig(BaseModel):
    """The simulated ArduPilot Rover.

    connection:          pymavlink connection string (the vehicle side; udpout to the
                         controller's udpin port by default, like SITL's GCS output).
    system_id, component_id: the vehicle's MAVLink ids.
    signing_key:         MAVLink 2 signing secret, 64 hex digits; None: unsigned. With a key,
                         unsigned or wrongly signed messages are dropped (not obeyed).
    initial_mode:        custom mode at start (Rover INITIAL_MODE; 0 = MANUAL).
    arm_forbidden_modes: modes in which arming is DENIED (default: INITIALISING).
    refuse_modes:        modes whose DO_SET_MODE is DENIED (tests).
    refuse_arm:          every arm request FAILS, like a failed pre-arm check (tests).
    guided_timeout:      s without a new GUIDED target before the rover stops (GUID_TIMEOUT).
    heartbeat_rate, attitude_rate, position_rate: stream rates, Hz (0: off).
    physics_rate:        maximum plant step rate, Hz.
    initial_pose:        (x m, z m, phi rad) in the paper's frame (target at the origin).
    plant:               limits of the base (speed, turn rate, accelerations).
    """

    model_config = ConfigDict(extra="forbid")

    connection: str = "udpout:127.0.0.1:14550"
    system_id: int = Field(default=1, ge=1, le=255)
    component_id: int = Field(default=1, ge=1, le=255)
    signing_key: str | None = None
    initial_mode: int = Field(default=ROVER_MODES["MANUAL"], ge=0, le=255)
    arm_forbidden_modes: list[int] = Field(default_factory=lambda: [ROVER_MODES["INITIALISING"]])
    refuse_modes: list[int] = Field(default_factory=list)
    refuse_arm: bool = False
    guided_timeout: float = Field(default=3.0, gt=0.0, le=600.0)
    heartbeat_rate: float = Field(default=1.0, ge=0.0, le=50.0)
    attitude_rate: float = Field(default=10.0, ge=0.0, le=400.0)
    position_rate: float = Field(default=10.0, ge=0.0, le=400.0)
    physics_rate: float = Field(default=200.0, gt=0.0, le=10_000.0)
    initial_pose: tuple[float, float, float] = (0.0, -2.0, 0.0)
    plant: PlantConfig = Field(default_factory=lambda: PlantConfig(
        max_velocity=2.0, max_angular_velocity=math.radians(120.0)))

    @field_validator("connection")
    @classmethod
    def _connection(cls, value: str) -> str:
        return MavlinkTransportConfig(connection=value).connection

    @field_validator("signing_key")
    @classmethod
    def _key(cls, value: str | None) -> str | None:
        return MavlinkTransportConfig(signing_key=value).signing_key

    @field_validator("initial_pose")
    @classmethod
    def _pose(cls, value):
        if not all(math.isfinite(p) for p in value):
            raise ValueError("initial_pose must be finite")
        return value


class RoverModel:
    """ArduPilot-Rover-like state machine around a `Unicycle` (pure; times in s)."""

    def __init__(self, config: MavlinkVehicleConfig | None = None, t0: float = 0.0):
        self.config = config or MavlinkVehicleConfig()
        self.plant = Unicycle(self.config.initial_pose, self.config.plant, t0=t0)
        self.t = float(t0)
        self.mode = int(self.config.initial_mode)
        self.armed = False
        self.speed = 0.0            # target forward speed, m/s
        self.turn_rate = 0.0        # target yaw rate, rad/s, NED (clockwise from above)
        self.last_target: float | None = None
        self.targets_accepted = 0
        self.targets_ignored = 0

    # ------------------------------------------------------------------ commands
    def command_long(self, command: int, params, now: float) -> int:
        """Handle a COMMAND_LONG; returns the MAV_RESULT for its COMMAND_ACK."""
        self.advance(now)
        p = [float(x) if math.isfinite(float(x)) else 0.0 for x in params]
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_UNSUPPORTED
            return self.set_mode(int(p[1]), now)
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                return self.arm(now)
            if p[0] == 0.0:
                return self.disarm(now)
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def set_mode(self, mode: int, now: float) -> int:
        self.advance(now)
        if mode not in ROVER_MODE_NAMES or mode == ROVER_MODES["INITIALISING"]:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if mode in self.config.refuse_modes:
            return mavlink.MAV_RESULT_DENIED
        if mode != self.mode:
            self.mode = mode
            self._clear_target()
        return mavlink.MAV_RESULT_ACCEPTED

    def arm(self, now: float) -> int:
        self.advance(now)
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.mode in self.config.arm_forbidden_modes:
            return mavlink.MAV_RESULT_DENIED
        if self.config.refuse_arm:
            return mavlink.MAV_RESULT_FAILED
        self.armed = True
        self._clear_target()
        return mavlink.MAV_RESULT_ACCEPTED

    def disarm(self, now: float) -> int:
        self.advance(now)
        self.armed = False
        self._clear_target()
        return mavlink.MAV_RESULT_ACCEPTED

    def set_position_target(self, frame: int, type_mask: int, vx: float, vy: float,
                            yaw_rate: float, now: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED; True when it became the GUIDED target."""
        self.advance(now)
        usable = (self.mode == ROVER_MODES["GUIDED"] and self.armed
                  and frame in _BODY_FRAMES + _LOCAL_FRAMES
                  and type_mask & _ACC_IGNORE == _ACC_IGNORE
                  and type_mask & _POS_IGNORE == _POS_IGNORE
                  and not type_mask & _VEL_IGNORE
                  and type_mask & _YAW_IGNORE
                  and not type_mask & _YAW_RATE_IGNORE
                  and all(math.isfinite(x) for x in (vx, vy, yaw_rate)))
        if not usable:
            self.targets_ignored += 1
            return False
        self.speed = math.hypot(vx, vy) * (-1.0 if vx < 0 else 1.0)
        self.turn_rate = float(yaw_rate)
        self.last_target = now
        self.targets_accepted += 1
        return True

    def _clear_target(self) -> None:
        self.speed = 0.0
        self.turn_rate = 0.0
        self.last_target = None

    # ------------------------------------------------------------------ physics
    def _target_until(self) -> float:
        """Time until which the current target holds (-inf: none)."""
        if (self.last_target is None or self.mode != ROVER_MODES["GUIDED"]
                or not self.armed):
            return -math.inf
        return self.last_target + self.config.guided_timeout

    def commanded(self, now: float) -> tuple[float, float]:
        """(v m/s, w rad/s) in the paper's frame that the rover applies at time now."""
        if now >= self._target_until():
            return 0.0, 0.0
        return self.speed, -self.turn_rate

    def advance(self, now: float) -> None:
        """Integrate the plant up to `now` (s) in steps of at most 1/physics_rate, split
        exactly at the GUIDED timeout; time never goes backwards."""
        if not math.isfinite(now) or now <= self.t:
            return
        max_dt = 1.0 / self.config.physics_rate
        until = self._target_until()
        while self.t < now:
            end = min(now, self.t + max_dt)
            active = self.t < until
            if active and until < end:
                end = until
            v, w = (self.speed, -self.turn_rate) if active else (0.0, 0.0)
            self.plant.step(v, w, end - self.t)
            self.t = end

    # ------------------------------------------------------------------ reports
    @property
    def guided_active(self) -> bool:
        """A GUIDED target is being obeyed (not timed out) at the model time."""
        return self.t < self._target_until()

    def heartbeat_fields(self) -> tuple[int, int, int]:
        """(base_mode, custom_mode, system_status) for HEARTBEAT."""
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode == ROVER_MODES["GUIDED"]:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return base, self.mode, status

    def attitude(self) -> tuple[float, float]:
        """(yaw rad, yaw speed rad/s), NED."""
        x, z, phi = self.plant.pose
        return pose_to_ned(x, z, phi)[2], -self.plant.w

    def local_position(self) -> tuple[float, float, float, float]:
        """(north m, east m, v_north m/s, v_east m/s)."""
        x, z, phi = self.plant.pose
        north, east, yaw = pose_to_ned(x, z, phi)
        v = self.plant.v
        return north, east, v * math.cos(yaw), v * math.sin(yaw)

    def status(self) -> dict:
        """The ``status`` / ``exit`` event fields: ``t``, ``pose`` [x, z, phi]
        (`hil_sim.events.truth_fields`), mode, armed, velocities, targets."""
        return {**truth_fields(self.t, self.plant.pose), "mode": mode_name(self.mode),
                "armed": self.armed, "v": self.plant.v, "w": self.plant.w,
                "guided_active": self.guided_active,
                "targets_accepted": self.targets_accepted,
                "targets_ignored": self.targets_ignored}


class MavlinkVehicle:
    """The MAVLink endpoint around a `RoverModel`.

    clock:          the vehicle's time (model time, stream schedule): a `ScaledClock`,
                    whose `ScaledClock.wall_seconds` converts the waits of `run` (default:
                    scale 1 on the system monotonic clock, `process_clock`); in-process
                    tests may give a function of a fake time, s, instead (they drive
                    `spin_once` themselves; `run` would wait as at scale 1).
    wall_clock():   s since the epoch (tlog stamps).
    events(dict):   called for each notable event (acks, statustext, ignored messages).
    sensor, bearing_out: a `hil_sim.sensor.BearingSensor` and an object with
                    `send(frame, age)` (`drivers.bearing_udp.BearingUdpSender`): bearing
                    frames of the true pose at `bearing_rate` Hz.
    truth_out:      simulator only: an object with `send(t, pose)`
                    (`hil_sim.truth_udp.TruthPoseSender`) getting the true pose at
                    `truth_rate` Hz (the rendered camera of `tt1d hil --camera rendered`).
    """

    def __init__(self, config: MavlinkVehicleConfig | None = None, *,
                 clock: ScaledClock | Callable[[], float] | None = None,
                 wall_clock: Callable[[], float] = time.time,
                 tlog_path: str | None = None,
                 events: Callable[[dict], None] | None = None,
                 sensor=None, bearing_out=None, bearing_rate: float = 50.0,
                 truth_out=None, truth_rate: float = 100.0):
        self.config = config or MavlinkVehicleConfig()
        self.clock = clock if clock is not None else process_clock(1.0)
        if isinstance(self.clock, ScaledClock):
            self.now: Callable[[], float] = self.clock.now
            self._wall_seconds: Callable[[float], float] = self.clock.wall_seconds
        else:  # a function of a fake time (in-process tests)
            self.now, self._wall_seconds = self.clock, lambda dt: dt   # waits as at scale 1
        self.model = RoverModel(self.config, t0=self.now())
        self._wall = wall_clock
        self._tlog_path = tlog_path
        self._tlog: TlogWriter | None = None
        self._events = events or (lambda e: None)
        self.sensor = sensor
        self.bearing_out = bearing_out
        self.bearing_rate = float(bearing_rate)
        self.truth_out = truth_out
        self.truth_rate = float(truth_rate)
        self.conn = None
        self._t_boot = self.model.t
        self._next = {"heartbeat": -math.inf, "attitude": -math.inf, "position": -math.inf,
                      "bearing": -math.inf, "truth": -math.inf}
        self.setpoint_log: list[tuple[float, int, int]] | None = None
        self.counters = {"bad_data": 0, "ignored_foreign": 0, "commands": 0,
                         "setpoints": 0}

    def open(self) -> None:
        cfg = MavlinkTransportConfig(connection=self.config.connection,
                                     source_system=self.config.system_id,
                                     source_component=self.config.component_id,
                                     signing_key=self.config.signing_key, signing_link_id=0)
        ensure_mavlink2()
        self.conn = mavutil.mavlink_connection(cfg.connection, source_system=cfg.source_system,
                                               source_component=cfg.source_component)
        self.conn.first_byte = False
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        if cfg.signing_secret is not None:
            self.conn.setup_signing(cfg.signing_secret, sign_outgoing=True,
                                    allow_unsigned_callback=None, link_id=0)
        if self._tlog_path:
            self._tlog = TlogWriter(self._tlog_path, self._wall)
        self.conn.mav.set_send_callback(
            lambda m: self._tlog.write(m.get_msgbuf()) if self._tlog else None)

    def close(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    # ------------------------------------------------------------------ one cycle
    def spin_once(self, now: float | None = None) -> None:
        """Handle every pending message, advance the model to `now` and send due streams."""
        now = self.now() if now is None else now
        drain(self.conn, lambda m: self._handle(m, now))
        self.model.advance(now)
        self._send_streams(now)

    def _boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self._t_boot) * 1000.0) & 0xFFFFFFFF

    def _for_me(self, msg) -> bool:
        return (msg.target_system in (0, self.config.system_id)
                and msg.target_component in (0, self.config.component_id))

    def _handle(self, msg, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["bad_data"] += 1
            return
        if self._tlog is not None:
            self._tlog.write(msg.get_msgbuf())
        if mtype == "COMMAND_LONG":
            if not self._for_me(msg):
                self.counters["ignored_foreign"] += 1
                return
            self.counters["commands"] += 1
            result = self.model.command_long(
                msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                              msg.param6, msg.param7), now)
            self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                           msg.get_srcComponent())
            self._events({"event": "ack", "command": int(msg.command), "result": int(result),
                          "mode": mode_name(self.model.mode), "armed": self.model.armed})
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            if not self._for_me(msg):
                self.counters["ignored_foreign"] += 1
                return
            self.counters["setpoints"] += 1
            if self.setpoint_log is not None:
                # the time it is read, not the cycle's `now` (taken before the read)
                self.setpoint_log.append((self.now(), msg.get_seq(), msg.get_srcSystem()))
            self.model.set_position_target(msg.coordinate_frame, msg.type_mask, msg.vx,
                                           msg.vy, msg.yaw_rate, now)
        elif mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode("ascii", "replace")
            self._events({"event": "statustext", "text": text, "severity": int(msg.severity),
                          "src": [msg.get_srcSystem(), msg.get_srcComponent()]})

    def _send_heartbeat(self, now: float) -> None:
        base, custom, status = self.model.heartbeat_fields()
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GROUND_ROVER,
                                     mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, custom, status)

    def _due(self, name: str, rate: float, now: float) -> bool:
        if rate <= 0.0 or now < self._next[name]:
            return False
        # keep the schedule (no drift) but never burst after a stall
        self._next[name] = max(self._next[name] + 1.0 / rate, now - 0.5 / rate) \
            if math.isfinite(self._next[name]) else now + 1.0 / rate
        return True

    def _send_streams(self, now: float) -> None:
        c = self.config
        if self._due("heartbeat", c.heartbeat_rate, now):
            self._send_heartbeat(now)
            if self._tlog is not None:
                self._tlog.flush()
        if self._due("attitude", c.attitude_rate, now):
            yaw, yaw_rate = self.model.attitude()
            self.conn.mav.attitude_send(self._boot_ms(now), 0.0, 0.0, yaw, 0.0, 0.0, yaw_rate)
        if self._due("position", c.position_rate, now):
            n, e, vn, ve = self.model.local_position()
            self.conn.mav.local_position_ned_send(self._boot_ms(now), n, e, 0.0, vn, ve, 0.0)
        if (self.bearing_out is not None and self.sensor is not None
                and self._due("bearing", self.bearing_rate, now)):
            frame = self.sensor.measure(self.model.plant.pose, stamp=now)
            self.bearing_out.send(frame, age=max(0.0, self.now() - now))
        if self.truth_out is not None and self._due("truth", self.truth_rate, now):
            self.truth_out.send(now, self.model.plant.pose)

    def next_deadline(self) -> float:
        """Earliest time an active stream is due (s; inf when none is). Streams that are
        off (rate 0, no output) do not count: their -inf would make `run` spin."""
        c = self.config
        rates = {"heartbeat": c.heartbeat_rate, "attitude": c.attitude_rate,
                 "position": c.position_rate,
                 "bearing": self.bearing_rate if (self.bearing_out is not None
                                                  and self.sensor is not None) else 0.0,
                 "truth": self.truth_rate if self.truth_out is not None else 0.0}
        due = [self._next[k] for k, rate in rates.items() if rate > 0.0]
        return min(due) if due else math.inf

    def run(self, duration: float, status_rate: float = 0.0,
            status: Callable[[dict], None] | None = None,
            should_stop: Callable[[], bool] = lambda: False) -> None:
        """Serve for `duration` s of the clock (bounded); wakes on every received packet."""
        start = self.now()
        next_status = start
        fd = getattr(self.conn, "fd", None)
        max_wait = 1.0 / self.config.physics_rate
        while not should_stop():
            now = self.now()
            if now - start >= duration:
                break
            self.spin_once(now)
            if status is not None and status_rate > 0 and now >= next_status:
                next_status = now + 1.0 / status_rate
                status(self.model.status())
            wait = self._wall_seconds(max(0.0, min(max_wait, self.next_deadline() - self.now())))
            if fd is not None:
                try:
                    select.select([fd], [], [], wait)
                except (OSError, ValueError):
                    time.sleep(wait)
            else:
                time.sleep(wait)


# --------------------------------------------------------------------- process
def simulated_scene(seed: int, noise_deg: float = 0.0, *, world_config=None,
                    sensor_config=None, path=None):
    """(sensor, target view) of the HIL scene: a `LandmarkWorld` drawn from `seed` (at the
    paper's scale unless `world_config` is given; landmarks kept `clearance` away from
    `path`, vertices (x, z) m) and a `BearingSensor` (Gaussian noise `noise_deg`, or
    `sensor_config` with outliers/dropouts); the target view is the noise-free frame at
    the origin, heading 0. The controller side of the bench calls this with the same
    seed to get the taught target view (`tt1d hil` reads ``--target-view`` instead)."""
    world_ss, noise_ss = np.random.SeedSequence(int(seed)).spawn(2)
    world = LandmarkWorld.random(np.random.default_rng(world_ss), world_config or PAPER_SCENE,
                                 path=path)
    target = BearingSensor(world).measure((0.0, 0.0, 0.0), stamp=0.0)
    sensor = BearingSensor(world, sensor_config or SensorConfig(noise_deg=noise_deg),
                           rng=np.random.default_rng(noise_ss))
    return sensor, target


def process_clock(time_scale: float) -> ScaledClock:
    """The vehicle process's clock at ``time_scale`` (`check_time_scale`). At scale 1 it
    is the system monotonic clock itself, so that its stamps (``status`` ``t``, the
    ``--setpoint-log``) compare with other processes' (bench/mavlink_path.py,
    tests/test_mavlink_hil.py); at any other scale it counts simulated s from 0, like the
    CAN node's."""
    t0 = time.monotonic()
    return ScaledClock(time_scale, start=t0 if time_scale == 1.0 else 0.0, origin=t0)


class _LoggingSender:
    """drivers.bearing_udp sender that also logs (send time, seq) of each frame (bench)."""

    def __init__(self, sender, clock, log: list | None):
        self.sender, self.clock, self.log = sender, clock, log

    def send(self, frame, age: float = 0.0) -> bool:
        ok = self.sender.send(frame, age)
        if self.log is not None:
            self.log.append((self.clock(), int(frame.seq)))
        return ok

    def close(self) -> None:
        self.sender.close()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m hil_sim.mavlink_vehicle",
                                 description=main.__doc__)
    ap.add_argument("--connection", default=MavlinkVehicleConfig().connection)
    ap.add_argument("--system-id", type=int, default=1)
    ap.add_argument("--signing-key", default=None)
    ap.add_argument("--initial-mode", default="MANUAL", help="Rover mode name or number")
    ap.add_argument("--refuse-mode", action="append", default=[], metavar="MODE",
                    help="DENY DO_SET_MODE to this mode (repeatable)")
    ap.add_argument("--forbid-arm-in", action="append", default=None, metavar="MODE",
                    help="DENY arming in this mode (repeatable; default INITIALISING)")
    ap.add_argument("--refuse-arm", action="store_true", help="every arm request FAILS")
    ap.add_argument("--guided-timeout", type=float, default=3.0, help="s (GUID_TIMEOUT)")
    ap.add_argument("--heartbeat-rate", type=float, default=1.0)
    ap.add_argument("--attitude-rate", type=float, default=10.0)
    ap.add_argument("--position-rate", type=float, default=10.0)
    ap.add_argument("--pose", type=float, nargs=3, default=(0.0, -2.0, 0.0),
                    metavar=("X", "Z", "PHI_DEG"), help="initial pose, m m deg")
    ap.add_argument("--record-mavlink", default=None, metavar="FILE", help=".tlog to write")
    ap.add_argument("--status-rate", type=float, default=0.0,
                    help="status events, Hz (simulated)")
    ap.add_argument("--setpoint-log", default=None, metavar="FILE",
                    help="at exit, write 'setpoint RX_TIME SEQ SRC' per SET_POSITION_TARGET and "
                         "'bearing TX_TIME SEQ' per bearing frame (monotonic s; bench)")
    ap.add_argument("--bearings-out", default=None, metavar="HOST:PORT")
    ap.add_argument("--bearing-rate", type=float, default=50.0)
    ap.add_argument("--bearing-noise-deg", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=positive, default=600.0,
                    help="s (simulated) before exiting")
    ap.add_argument("--time-scale", type=float, default=None,
                    help=f"simulated seconds per wall second, at most {MAX_TIME_SCALE:g} "
                         "(default 1; or the scenario's)")
    ap.add_argument("--scenario", default=None, metavar="FILE",
                    help="hil_sim.scenario YAML: replaces --pose, --seed, --bearing-rate, "
                         "--bearing-noise-deg and --guided-timeout, sets the landmark world, "
                         "the sensor (outliers), the plant limits, the time scale and the "
                         "refusals of its inject section")
    ap.add_argument("--truth-udp", default=None, metavar="HOST:PORT", type=loopback_address,
                    help="simulator only: stream the true pose (hil_sim.truth_udp) for the "
                         "rendered camera of `tt1d hil --camera rendered`")
    ap.add_argument("--truth-rate", type=positive, default=100.0,
                    help="Hz (simulated) of the --truth-udp stream")
    ap.add_argument("--target-view", default=None, metavar="FILE",
                    help="write the target view of the scene (noise-free, at the origin, "
                         "heading 0) as a tt1d target view JSON file (the teach step)")
    return ap


def _mode(text: str) -> int:
    """A Rover mode by name or number."""
    t = str(text).upper()
    return ROVER_MODES[t] if t in ROVER_MODES else int(t)


@dataclass
class VehicleSetup:
    """The process's arguments resolved (the scenario over the flags).

    config:       the vehicle's configuration.
    time_scale:   simulated s per wall s (`check_time_scale`).
    scenario:     the `hil_sim.scenario.Scenario` of ``--scenario`` (None: flags only).
    seed:         seed of the landmark world and the sensor noise.
    bearing_rate: Hz (simulated) of the published bearing frames.
    """

    config: MavlinkVehicleConfig
    time_scale: float
    scenario: Scenario | None
    seed: int
    bearing_rate: float


def load_setup(args: argparse.Namespace) -> VehicleSetup:
    """The vehicle's configuration of the command line ``args`` (``--scenario`` replaces
    the flags it names); raises ValueError (ScenarioError and pydantic's ValidationError
    included)."""
    scenario = load_scenario(args.scenario) if args.scenario else None
    refuse_modes = [_mode(m) for m in args.refuse_mode]
    refuse_arm = args.refuse_arm
    pose = (args.pose[0], args.pose[1], math.radians(args.pose[2]))
    seed, bearing_rate, guided_timeout = args.seed, args.bearing_rate, args.guided_timeout
    time_scale = 1.0
    extra = {}
    if scenario is not None:
        pose, seed = scenario.initial_rad, scenario.seed
        bearing_rate, guided_timeout = scenario.bearing_rate, scenario.guided_timeout
        time_scale = scenario.time_scale
        if scenario.inject.refuse_mode:
            refuse_modes.append(ROVER_MODES["GUIDED"])
        refuse_arm = refuse_arm or scenario.inject.refuse_arm
        if scenario.plant is not None:
            extra["plant"] = scenario.plant
    if args.time_scale is not None:
        try:
            time_scale = check_time_scale(args.time_scale)
        except ValueError as exc:
            raise ValueError(f"--time-scale: {exc} (got {args.time_scale:g})") from None
    forbid = ([_mode(m) for m in args.forbid_arm_in] if args.forbid_arm_in is not None
              else [ROVER_MODES["INITIALISING"]])
    config = MavlinkVehicleConfig(
        connection=args.connection, system_id=args.system_id, signing_key=args.signing_key,
        initial_mode=_mode(args.initial_mode),
        refuse_modes=refuse_modes, arm_forbidden_modes=forbid,
        refuse_arm=refuse_arm, guided_timeout=guided_timeout,
        heartbeat_rate=args.heartbeat_rate, attitude_rate=args.attitude_rate,
        position_rate=args.position_rate, initial_pose=pose, **extra)
    return VehicleSetup(config, time_scale, scenario, seed, bearing_rate)


def _scene_outputs(args: argparse.Namespace, setup: VehicleSetup, clock: ScaledClock,
                   stack: contextlib.ExitStack, bearing_log: list | None):
    """The teach step (``--target-view``) and the vehicle's simulator outputs: (bearing
    sensor or None, bearing frame sender or None, true-pose sender or None); the senders
    close with ``stack``."""
    sensor = sender = truth_out = None
    if args.bearings_out or args.target_view:
        sc = setup.scenario
        if sc is not None:
            sensor, target = simulated_scene(
                setup.seed, world_config=sc.world, sensor_config=sc.sensor,
                path=[setup.config.initial_pose[:2], (0.0, 0.0)])
        else:
            sensor, target = simulated_scene(setup.seed, args.bearing_noise_deg)
        if args.target_view:
            save_target_view(args.target_view, target)
    if args.bearings_out:
        host, port = args.bearings_out.rsplit(":", 1)
        sender = _LoggingSender(BearingUdpSender(host, int(port)), clock.now, bearing_log)
        stack.callback(sender.close)
    if args.truth_udp:
        truth_out = TruthPoseSender(*args.truth_udp)
        stack.callback(truth_out.close)
    return sensor, sender, truth_out


def main(argv=None) -> int:
    """Run the simulated ArduPilot Rover as a process. Prints the event protocol of
    hil_sim.events on stdout (ready, status at --status-rate Hz, ack, statustext, exit);
    exits after --duration s or on SIGTERM/SIGINT. Time runs --time-scale times faster
    than the wall (every duration and rate is simulated); at scale 1 it is the system
    monotonic clock."""
    args = build_parser().parse_args(argv)
    try:
        setup = load_setup(args)
    except ValueError as exc:  # ScenarioError and pydantic's ValidationError included
        emit("bad_config", error=str(exc))
        return 2
    clock = process_clock(setup.time_scale)
    bearing_log = [] if args.setpoint_log else None
    with contextlib.ExitStack() as stack:
        sensor, sender, truth_out = _scene_outputs(args, setup, clock, stack, bearing_log)
        vehicle = MavlinkVehicle(setup.config, clock=clock, tlog_path=args.record_mavlink,
                                 events=lambda record: emit(**record),
                                 sensor=sensor, bearing_out=sender,
                                 bearing_rate=setup.bearing_rate, truth_out=truth_out,
                                 truth_rate=args.truth_rate)
        stack.callback(vehicle.close)
        should_stop = _stop_on_signals()
        try:
            vehicle.open()
        except Exception as exc:  # noqa: BLE001 - any failure to open the link ends the process
            emit("fault", error=f"cannot open {setup.config.connection}: {exc}")
            return 1
        return _serve(args, vehicle, setup.time_scale, bearing_log, should_stop)


def _stop_on_signals() -> Callable[[], bool]:
    """SIGTERM and SIGINT ask the process to stop; returns whether one came."""
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return lambda: stop["flag"]


def _serve(args: argparse.Namespace, vehicle: MavlinkVehicle, time_scale: float,
           bearing_log: list | None, should_stop: Callable[[], bool]) -> int:
    """Serve until ``should_stop()`` or ``--duration`` (simulated s); the ``exit`` event
    (and the ``--setpoint-log``) in every case. Returns the exit code."""
    if args.setpoint_log:
        vehicle.setpoint_log = []
    emit("ready", connection=vehicle.config.connection, time_scale=time_scale)
    try:
        vehicle.run(args.duration, status_rate=args.status_rate,
                    status=lambda status: emit("status", **status), should_stop=should_stop)
    finally:
        emit("exit", **vehicle.model.status(), **vehicle.counters)
        if args.setpoint_log:
            _write_setpoint_log(args.setpoint_log, vehicle.setpoint_log, bearing_log)
    return 0


def _write_setpoint_log(path: str, setpoints, bearings) -> None:
    """The bench's log: ``setpoint RX_TIME SEQ SRC`` and ``bearing TX_TIME SEQ`` lines."""
    with open(path, "w") as fh:
        for t, seq, src in setpoints or []:
            fh.write(f"setpoint {t:.9f} {seq} {src}\n")
        for t, seq in bearings or []:
            fh.write(f"bearing {t:.9f} {seq}\n")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
