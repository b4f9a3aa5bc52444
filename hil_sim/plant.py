"""Unicycle plant of the paper's eq. (2), integrated exactly over a step.

Pose (x, z, phi): m, m, rad; phi measured from the world z axis (NOTES §1), so
    x' = -v sin(phi),   z' = v cos(phi),   phi' = w.
For inputs held constant over a step dt the robot moves on a circular arc; the
chord has length L = v dt sinc(w dt / 2) (sinc(a) = sin(a)/a) and points along
the mid-step heading phi + w dt / 2, which is exact for every w and smooth in the
straight-line limit w -> 0 (no division by w).

The model is pure (no clock, no I/O) and shared by the offline simulator
(`hil_sim.offline`) and the real-time HIL simulators. Optional limits
(`PlantConfig`) saturate the commanded speeds and their rates of change
(zero-order hold of the rate-limited command over each step); an optional history
records every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_py.core.angles import wrap
from firmware_py.core.kinematics import clamp, slew
from hil_sim.config import PlantConfig


def _finite(name: str, value) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} is not a number: {value!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} is not finite: {value!r}")
    return f


def arc_step(pose, v: float, w: float, dt: float) -> tuple[float, float, float]:
    """Exact pose after holding (v m/s, w rad/s) for dt s from pose (x, z, phi).

    phi is not wrapped (it stays continuous, so headings can be compared across a run).
    """
    x, z, phi = pose
    a = w * dt
    half = 0.5 * a
    # sin(h)/h, with its Taylor series near 0 (relative error < 1e-16 for |h| < 1e-4)
    sinc = math.sin(half) / half if abs(half) > 1e-4 else 1.0 - half * half / 6.0
    chord = v * dt * sinc
    mid = phi + half
    return x - chord * math.sin(mid), z + chord * math.cos(mid), phi + a


@dataclass(frozen=True)
class PlantStep:
    """One recorded step: time t (s) at the END of the step, pose after it (m, m, rad) and
    the applied (limited) inputs v (m/s), w (rad/s) held during it."""

    t: float
    x: float
    z: float
    phi: float
    v: float
    w: float


class Unicycle:
    """The paper's unicycle (eq. 2), stepped exactly.

    >>> p = Unicycle((0.0, -10.0, 0.0))
    >>> p.step(1.0, 0.0, 2.0)          # 2 s straight ahead (+z when phi = 0)
    (0.0, -8.0, 0.0)
    """

    def __init__(self, pose=(0.0, 0.0, 0.0), config: PlantConfig | None = None,
                 record: bool = False, t0: float = 0.0):
        self.config = config or PlantConfig()
        self.record = bool(record)
        self.reset(pose, t0)

    # ---------------------------------------------------------------- state
    def reset(self, pose=(0.0, 0.0, 0.0), t0: float = 0.0) -> None:
        """Put the robot at pose (x m, z m, phi rad) at rest at time t0 (s); clears history."""
        try:
            vals = [float(p) for p in pose]
        except (TypeError, ValueError):
            raise ValueError(f"pose must be three numbers (x, z, phi), got {pose!r}") from None
        if len(vals) != 3:
            raise ValueError(f"pose must be three numbers (x, z, phi), got {pose!r}")
        self._pose = tuple(_finite(n, p) for n, p in zip(("x", "z", "phi"), vals, strict=True))
        self.t = _finite("t0", t0)
        self.v = 0.0
        self.w = 0.0
        self._history: list[PlantStep] = []
        if self.record:
            self._history.append(PlantStep(self.t, *self._pose, 0.0, 0.0))

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x m, z m, phi rad); phi is continuous (not wrapped)."""
        return self._pose

    @property
    def pose_wrapped(self) -> tuple[float, float, float]:
        """(x, z, phi) with phi wrapped into (-pi, pi]."""
        x, z, phi = self._pose
        return x, z, wrap(phi)

    # ---------------------------------------------------------------- stepping
    def limit(self, v: float, w: float, dt: float) -> tuple[float, float]:
        """The inputs actually applied for a command (v, w) over the next dt s."""
        c = self.config
        v = slew(clamp(v, c.max_velocity), self.v, c.max_acceleration, dt)
        w = slew(clamp(w, c.max_angular_velocity), self.w, c.max_angular_acceleration, dt)
        return v, w

    def step(self, v: float, w: float, dt: float) -> tuple[float, float, float]:
        """Hold the command (v m/s, w rad/s) for dt s (> 0); returns the new pose.

        Raises ValueError on a non-finite command or a non-positive / non-finite dt: the
        plant never silently invents motion. (Drivers map garbage commands to zero first.)
        """
        v = _finite("v", v)
        w = _finite("w", w)
        dt = _finite("dt", dt)
        if dt <= 0.0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        v, w = self.limit(v, w, dt)
        self._pose = arc_step(self._pose, v, w, dt)
        self.v, self.w = v, w
        self.t += dt
        if self.record:
            self._history.append(PlantStep(self.t, *self._pose, v, w))
        return self._pose

    # ---------------------------------------------------------------- history
    @property
    def history(self) -> list[PlantStep]:
        """Recorded steps (the first is the reset pose at rest); empty when record=False."""
        return list(self._history)

    def history_array(self) -> np.ndarray:
        """History as an (n, 6) array of columns t, x, z, phi, v, w."""
        if not self._history:
            return np.zeros((0, 6))
        return np.array([(h.t, h.x, h.z, h.phi, h.v, h.w) for h in self._history])
