"""Differential-drive kinematics: body velocity <-> wheel speeds. The single home of
these unit conversions (m/s, rad/s <-> wheel rev/s at the motor, through the gear).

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
