"""Pure model of one ODrive axis as tt1d uses it (no clock, no I/O, no bus).

State machine: IDLE (1) <-> CLOSED_LOOP_CONTROL (8). A closed-loop request is refused
while an error flag is set (Clear_Errors first). In closed loop with VELOCITY_CONTROL the
velocity set-point follows ``input_vel`` directly (PASSTHROUGH) or through a ramp of
``vel_ramp_rate`` (VEL_RAMP), clamped to ``vel_limit``; any other controller mode holds
zero. The motor velocity follows the set-point with first-order dynamics (time constant
``time_constant``), integrated exactly for a set-point held over a step; in IDLE the
set-point is zero (the wheel coasts to rest with the same time constant).

Watchdog (the firmware's ``config.enable_watchdog`` on, ``watchdog_timeout``): the node
feeds it (`feed_watchdog`) for every frame addressed to the axis, and entering closed
loop feeds it, as firmware 0.5.6 does (``CANSimple::do_command``, ``Axis``). Unfed for
``watchdog_timeout`` in closed loop, it sets WATCHDOG_TIMER_EXPIRED and drops to IDLE;
0.5.6 also sets the flag in any other state (`FirmwareModel.watchdog_in_every_state`).
Estop sets ESTOP_REQUESTED and drops to IDLE. The flag values are the firmware
version's (`drivers.cansimple`).

Encoder estimates carry Gaussian noise from a seeded `numpy.random.Generator`.
Units: motor rev, rev/s, rev/s^2, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field

from drivers.cansimple import AxisState, ControlMode, InputMode, protocol
from firmware_py.core.schema import STRICT


@dataclass(frozen=True)
class FirmwareModel:
    """What the emulated firmware versions do differently, as a client can tell.

    watchdog_error, estop_error: the flags they set.
    watchdog_in_every_state:     the watchdog runs in IDLE too (0.5.6: every control
                                 cycle, in every state).
    clear_errors_whole_board:    Clear_Errors clears every axis of the board (0.5.6:
                                 ``odrv.clear_errors()``; a v3.x board has both axes;
                                 0.6 boards have one).
    """

    version: str
    watchdog_error: int
    estop_error: int
    watchdog_in_every_state: bool
    clear_errors_whole_board: bool


def firmware_model(version: str) -> FirmwareModel:
    errors = protocol(version).errors
    return FirmwareModel(version=version, watchdog_error=int(errors.WATCHDOG_TIMER_EXPIRED),
                         estop_error=int(errors.ESTOP_REQUESTED),
                         watchdog_in_every_state=version == "0.5",
                         clear_errors_whole_board=version == "0.5")


class AxisConfig(BaseModel):
    """One simulated ODrive axis.

    vel_ramp_rate:    rev/s^2, slope of the VEL_RAMP input mode.
    vel_limit:        rev/s, |set-point| limit.
    time_constant:    s, first-order motor/wheel velocity response.
    watchdog_timeout: s, unfed this long -> error + idle.
    pos_noise:        rev, standard deviation of the position estimate noise.
    vel_noise:        rev/s, standard deviation of the velocity estimate noise.
    """

    model_config = STRICT

    vel_ramp_rate: float = Field(default=20.0, gt=0.0)
    vel_limit: float = Field(default=30.0, gt=0.0)
    time_constant: float = Field(default=0.03, gt=0.0, le=10.0)
    watchdog_timeout: float = Field(default=0.5, gt=0.0)
    pos_noise: float = Field(default=1e-4, ge=0.0)
    vel_noise: float = Field(default=2e-3, ge=0.0)


class OdriveAxis:
    """One axis; `t` is the model time, s (advanced by `step`); ``firmware``: the
    emulated version's `FirmwareModel` (default 0.6)."""

    def __init__(self, config: AxisConfig | None = None, t0: float = 0.0,
                 firmware: FirmwareModel | None = None):
        self.config = config or AxisConfig()
        self.firmware = firmware or firmware_model("0.6")
        self.t = float(t0)
        self.state = AxisState.IDLE
        self.error = 0
        self.control_mode = int(ControlMode.POSITION_CONTROL)  # the firmware's default
        self.input_mode = int(InputMode.PASSTHROUGH)
        self.input_vel = 0.0
        self.setpoint = 0.0
        self.vel = 0.0
        self.pos = 0.0
        self.last_fed = self.t  # the firmware feeds the watchdog at boot

    # commands ------------------------------------------------------------------------

    def feed_watchdog(self) -> None:
        self.last_fed = self.t

    def request_state(self, state: int) -> bool:
        """Set_Axis_State; returns whether the request was accepted."""
        if state == AxisState.IDLE:
            self._to_idle()
            return True
        if state == AxisState.CLOSED_LOOP_CONTROL:
            if self.error:
                return False
            if self.state != AxisState.CLOSED_LOOP_CONTROL:
                self.state = AxisState.CLOSED_LOOP_CONTROL
                self.input_vel = 0.0
                self.setpoint = self.vel
                self.feed_watchdog()
            return True
        return False  # calibration states etc. are not modelled

    def set_controller_mode(self, control_mode: int, input_mode: int) -> None:
        self.control_mode = int(control_mode)
        self.input_mode = int(input_mode)

    def set_input_vel(self, vel: float, torque_ff: float = 0.0) -> None:
        """Set_Input_Vel (rev/s). Non-finite values are refused."""
        if not math.isfinite(vel) or not math.isfinite(torque_ff):
            raise ValueError("Set_Input_Vel with a non-finite value")
        self.input_vel = float(vel)

    def clear_errors(self) -> None:
        self.error = 0

    def estop(self) -> None:
        self.error |= self.firmware.estop_error
        self._to_idle()

    def _to_idle(self) -> None:
        self.state = AxisState.IDLE
        self.input_vel = 0.0

    # time ----------------------------------------------------------------------------

    def step(self, dt: float) -> float:
        """Advance the model by dt s (>= 0): watchdog, ramp, dynamics, position.

        Returns the motor displacement over the step, rev (exact for the held set-point).
        """
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        if dt == 0.0:
            return 0.0
        c = self.config
        self.t += dt
        closed = self.state == AxisState.CLOSED_LOOP_CONTROL
        if ((closed or self.firmware.watchdog_in_every_state)
                and self.t - self.last_fed > c.watchdog_timeout):
            self.error |= self.firmware.watchdog_error
            self._to_idle()
        target = 0.0
        if (self.state == AxisState.CLOSED_LOOP_CONTROL
                and self.control_mode == ControlMode.VELOCITY_CONTROL):
            target = min(max(self.input_vel, -c.vel_limit), c.vel_limit)
            if self.input_mode == InputMode.VEL_RAMP:
                step = c.vel_ramp_rate * dt
                target = min(max(target, self.setpoint - step), self.setpoint + step)
            elif self.input_mode != InputMode.PASSTHROUGH:
                target = 0.0
        self.setpoint = target
        # exact response of v' = (sp - v) / tc with sp held over dt
        one_minus_decay = -math.expm1(-dt / c.time_constant)
        v0 = self.vel
        self.vel = target + (v0 - target) * (1.0 - one_minus_decay)
        displacement = target * dt + (v0 - target) * c.time_constant * one_minus_decay
        self.pos += displacement
        return displacement

    # measurements --------------------------------------------------------------------

    def estimates(self, rng: np.random.Generator) -> tuple[float, float]:
        """(pos rev, vel rev/s) as the encoder reports them, with noise from rng."""
        c = self.config
        pos = self.pos + (rng.normal(0.0, c.pos_noise) if c.pos_noise else 0.0)
        vel = self.vel + (rng.normal(0.0, c.vel_noise) if c.vel_noise else 0.0)
        return float(pos), float(vel)
