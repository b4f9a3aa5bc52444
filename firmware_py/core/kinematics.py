"""Differential-drive kinematics: body velocity <-> wheel speeds (the single home of
these unit conversions: m/s, rad/s <-> wheel rev/s at the motor, through the gear) and
the velocity and acceleration limits shared by the supervisor and the simulated plant.

Conventions: v along the body forward axis (m/s), w counter-clockwise seen from above
(rad/s, the paper's phi' = w), track = wheel separation (m), radius = wheel radius (m),
gear_ratio = motor revolutions per wheel revolution. Right wheel faster -> w > 0.
"""

from __future__ import annotations

import math


def wheel_speeds(v: float, w: float, radius: float, track: float, gear_ratio: float = 1.0
                 ) -> tuple[float, float]:
    """(left, right) motor speeds in rev/s for body velocity (v m/s, w rad/s)."""
    k = gear_ratio / (2.0 * math.pi * radius)
    return (v - 0.5 * track * w) * k, (v + 0.5 * track * w) * k


def body_velocity(left: float, right: float, radius: float, track: float,
                  gear_ratio: float = 1.0) -> tuple[float, float]:
    """Body velocity (v m/s, w rad/s) from (left, right) motor speeds in rev/s."""
    k = 2.0 * math.pi * radius / gear_ratio
    vl, vr = left * k, right * k
    return 0.5 * (vl + vr), (vr - vl) / track


def clamp(x: float, limit: float | None) -> float:
    """x limited to [-limit, limit] (None: unlimited); a velocity limit."""
    return x if limit is None else min(max(x, -limit), limit)


def slew(x: float, previous: float, max_rate: float | None, dt: float) -> float:
    """x moved at most ``max_rate * dt`` away from ``previous`` (None: unlimited); an
    acceleration limit over dt s."""
    if max_rate is None:
        return x
    step = max_rate * dt
    return min(max(x, previous - step), previous + step)
