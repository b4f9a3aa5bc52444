"""The robot description: differential-drive geometry and limits (YAML ``robot``).

Shared by the supervisor (limits), the drivers (wheel geometry) and the simulator
(the same robot section drives the simulated base). Units: m, s, rad, motor rev/s.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from firmware_py.core.schema import STRICT


class AxisLimits(BaseModel):
    """Limits of one body axis (ros2 diff_drive_controller style; None: unlimited).

    max_velocity:     |v| in m/s (linear.x) or |w| in rad/s (angular.z).
    max_acceleration: |dv/dt| in m/s^2 or |dw/dt| in rad/s^2, for normal commands
                      (safety stops to zero are immediate).
    """

    model_config = STRICT

    max_velocity: float | None = Field(default=None, gt=0.0)
    max_acceleration: float | None = Field(default=None, gt=0.0)


class LinearLimits(BaseModel):
    model_config = STRICT
    x: AxisLimits = AxisLimits(max_velocity=0.5, max_acceleration=1.0)


class AngularLimits(BaseModel):
    model_config = STRICT
    z: AxisLimits = AxisLimits(max_velocity=1.5, max_acceleration=3.0)


class RobotConfig(BaseModel):
    """The differential-drive base: geometry (for `firmware_py.core.kinematics`) and limits.

    wheel_radius:           m.
    wheel_separation:       track width, m.
    gear_ratio:             motor revolutions per wheel revolution.
    left_wheel_direction,
    right_wheel_direction:  +1 or -1: sign of the motor speed that drives that wheel
                            forward (for the drivers).
    max_wheel_speed:        motor speed limit, rev/s (None: unlimited).
    linear, angular:        `AxisLimits` for v (linear.x) and w (angular.z).
    """

    model_config = STRICT

    wheel_radius: float = Field(default=0.0825, gt=0.0, le=5.0)
    wheel_separation: float = Field(default=0.38, gt=0.0, le=20.0)
    gear_ratio: float = Field(default=1.0, gt=0.0)
    left_wheel_direction: Literal[1, -1] = 1
    right_wheel_direction: Literal[1, -1] = 1
    max_wheel_speed: float | None = Field(default=None, gt=0.0)
    linear: LinearLimits = LinearLimits()
    angular: AngularLimits = AngularLimits()
