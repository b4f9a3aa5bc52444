"""The simulated ArduPilot Rover's vehicle logic, pure and clock-free (every method takes
`now`, s): `MavlinkVehicleConfig` and `RoverModel` (flight mode, armed state,
COMMAND_LONG results, GUIDED velocity / yaw-rate targets and Rover's 3 s GUIDED timeout,
the STATUSTEXTs Rover sends for them, HEARTBEAT fields), integrating the shared plant
`hil_sim.plant.Unicycle`. The MAVLink endpoint around it is `hil_sim.mavlink_vehicle`;
docs/mavlink.md lists what is copied from Rover 4.6 and what differs.

Frames: the plant is in the paper's frame (x, z, phi); the vehicle reports NED with
north = z, east = x, yaw = -phi (drivers.mavlink_protocol.pose_to_ned).
"""

from __future__ import annotations

import math

from pydantic import BaseModel, Field, field_validator

from drivers.config import MavlinkTransportConfig
from drivers.mavlink_protocol import (
    ROVER_MODE_NAMES,
    ROVER_MODES,
    ROVER_UNARMABLE_MODES,
    ensure_mavlink2,
    mode_name,
    pose_to_ned,
    rover_base_mode,
    rover_system_status,
)
from firmware_py.core.schema import STRICT
from hil_sim.config import HomeConfig, PlantConfig
from hil_sim.events import truth_fields
from hil_sim.plant import Unicycle

mavlink = ensure_mavlink2()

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

#: Rover's text when GUIDED velocity targets stop (mode_guided.cpp), {timeout} in s.
GUIDED_TIMEOUT_TEXT = "target not received last {timeout:g}secs, stopping"


class MavlinkVehicleConfig(BaseModel):
    """The simulated ArduPilot Rover.

    connection:          pymavlink connection string (the vehicle side; udpout to the
                         controller's udpin port by default, like SITL's GCS output).
    gcs_connections:     further links (ground stations: MAVSDK, QGroundControl), each
                         with its own stream rates and intervals, like ArduPilot's
                         MAVLink serial ports; commands are answered on their link.
    system_id, component_id: the vehicle's MAVLink ids.
    signing_key:         MAVLink 2 signing secret, 64 hex digits; None: unsigned. With a key,
                         unsigned or wrongly signed messages are dropped (not obeyed).
    initial_mode:        custom mode at start (Rover INITIAL_MODE; 0 = MANUAL).
    arm_forbidden_modes: modes in which arming FAILS (default: Rover's RTL, SMART_RTL,
                         INITIALISING).
    refuse_modes:        modes whose DO_SET_MODE FAILS (tests).
    refuse_arm:          every arm request FAILS, like a failed pre-arm check (tests).
    guided_timeout:      s without a new GUIDED target before the rover stops (Rover: a
                         fixed 3 s in mode_guided.cpp, no parameter; other values: tests).
    heartbeat_rate:      HEARTBEAT rate, Hz (ArduPilot: 1 Hz; 0: off).
    sr_ext_stat, sr_position, sr_extra1: the link's default stream rates, Hz, like Rover's
                         SRn_EXT_STAT (SYS_STATUS), SRn_POSITION (GLOBAL_POSITION_INT,
                         LOCAL_POSITION_NED) and SRn_EXTRA1 (ATTITUDE); Rover's default 1 Hz.
    home:                WGS-84 position of the local origin (GLOBAL_POSITION_INT, HOME_POSITION).
    battery_voltage, battery_remaining: SYS_STATUS battery, V and % (constant).
    physics_rate:        maximum plant step rate, Hz.
    initial_pose:        (x m, z m, phi rad) in the paper's frame (target at the origin).
    plant:               limits of the base (speed, turn rate, accelerations).
    """

    model_config = STRICT

    connection: str = "udpout:127.0.0.1:14550"
    gcs_connections: list[str] = Field(default_factory=list, max_length=4)
    system_id: int = Field(default=1, ge=1, le=255)
    component_id: int = Field(default=1, ge=1, le=255)
    signing_key: str | None = None
    initial_mode: int = Field(default=ROVER_MODES["MANUAL"], ge=0, le=255)
    arm_forbidden_modes: list[int] = Field(default_factory=lambda: sorted(ROVER_UNARMABLE_MODES))
    refuse_modes: list[int] = Field(default_factory=list)
    refuse_arm: bool = False
    guided_timeout: float = Field(default=3.0, gt=0.0, le=600.0)
    heartbeat_rate: float = Field(default=1.0, ge=0.0, le=50.0)
    sr_ext_stat: float = Field(default=1.0, ge=0.0, le=50.0)
    sr_position: float = Field(default=1.0, ge=0.0, le=50.0)
    sr_extra1: float = Field(default=1.0, ge=0.0, le=50.0)
    home: HomeConfig = HomeConfig()
    battery_voltage: float = Field(default=12.6, ge=0.0, le=65.0)
    battery_remaining: int = Field(default=100, ge=-1, le=100)
    physics_rate: float = Field(default=200.0, gt=0.0, le=10_000.0)
    initial_pose: tuple[float, float, float] = (0.0, -2.0, 0.0)
    plant: PlantConfig = Field(default_factory=lambda: PlantConfig(
        max_velocity=2.0, max_angular_velocity=math.radians(120.0)))

    @field_validator("connection")
    @classmethod
    def _connection(cls, value: str) -> str:
        return MavlinkTransportConfig(connection=value).connection

    @field_validator("gcs_connections")
    @classmethod
    def _gcs_connections(cls, value: list[str]) -> list[str]:
        return [MavlinkTransportConfig(connection=v).connection for v in value]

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
        self.texts: list[tuple[int, str]] = []   # STATUSTEXTs to send: (severity, text)

    def pop_texts(self) -> list[tuple[int, str]]:
        """The STATUSTEXTs the model said since the last call: (MAV_SEVERITY, text)."""
        out, self.texts = self.texts, []
        return out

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
            return mavlink.MAV_RESULT_UNSUPPORTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def set_mode(self, mode: int, now: float) -> int:
        """DO_SET_MODE: FAILED for an unknown mode, INITIALISING and `refuse_modes`."""
        self.advance(now)
        if (mode not in ROVER_MODE_NAMES or mode == ROVER_MODES["INITIALISING"]
                or mode in self.config.refuse_modes):
            return mavlink.MAV_RESULT_FAILED
        if mode != self.mode:
            self.mode = mode
            self._clear_target()
        return mavlink.MAV_RESULT_ACCEPTED

    def arm(self, now: float) -> int:
        self.advance(now)
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.mode in self.config.arm_forbidden_modes:
            self.texts.append((mavlink.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable"))
            return mavlink.MAV_RESULT_FAILED
        if self.config.refuse_arm:
            self.texts.append((mavlink.MAV_SEVERITY_CRITICAL,
                               "Arm: simulated pre-arm failure (refuse_arm)"))
            return mavlink.MAV_RESULT_FAILED
        self.armed = True
        self._clear_target()
        return mavlink.MAV_RESULT_ACCEPTED

    def disarm(self, now: float) -> int:
        """FAILED when already disarmed (AP_Arming::disarm)."""
        self.advance(now)
        if not self.armed:
            return mavlink.MAV_RESULT_FAILED
        self.armed = False
        self._clear_target()
        return mavlink.MAV_RESULT_ACCEPTED

    def set_position_target(self, frame: int, type_mask: int, vx: float, vy: float,
                            yaw_rate: float, now: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED; True when it became the GUIDED target."""
        self.advance(now)
        if (self.mode == ROVER_MODES["GUIDED"] and frame in _BODY_FRAMES + _LOCAL_FRAMES
                and type_mask & _ACC_IGNORE != _ACC_IGNORE):
            self.texts.append((mavlink.MAV_SEVERITY_INFO, "Ignoring "
                               "SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask"))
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
        exactly at the GUIDED timeout (which Rover reports in a STATUSTEXT WARNING); time
        never goes backwards."""
        if not math.isfinite(now) or now <= self.t:
            return
        max_dt = 1.0 / self.config.physics_rate
        until = self._target_until()
        if self.t < until <= now:
            self.texts.append((mavlink.MAV_SEVERITY_WARNING, GUIDED_TIMEOUT_TEXT.format(
                timeout=self.config.guided_timeout)))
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
        """(base_mode, custom_mode, system_status) for HEARTBEAT, as Rover sets them."""
        return rover_base_mode(self.mode, self.armed), self.mode, rover_system_status(self.mode)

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
