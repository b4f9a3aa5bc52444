"""The end of the aligned strategy's position step: measure, turn, drive, until the target
is where the average of many still frames says it is (docs/control.md, "Final approach").

Near the target one frame's estimate of the target's position is as noisy as the goal
(about 1 cm per axis at 20 m with 0.2 deg noise), and a unicycle cannot remove a lateral
offset by driving: the bounded law's turn direction follows the sign of the depth, which
the noise flips. So, once the position step's reference has reached zero:

1. **measure**: stand still (v = w = 0) for `window` cycles and average the target's
   position in the camera frame (tx, tz) and the heading; if every component's mean is
   within max(settle, its standard error) the approach is over;
2. **turn** in place until the averaged target lies straight ahead or behind (the smaller
   turn; the target's bearing follows the heading estimate, which one frame gives to a
   few hundredths of a degree);
3. **drive** along that heading (held by w) with the low-gain law v = sat(scale * tz / T)
   until the window's mean depth is within tolerance, then measure again.

At most `iterations` rounds, then the approach ends where it stands. Units: positions in
the tensor's normalised units (|t1| = 1), rad, s; ``scale`` (m) converts them to metres
for the speed law (the controller's metric_normaliser).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from firmware_py.core.angles import wrap

__all__ = ["STATE_CODES", "FinalApproach", "FinalCommand"]

#: Numeric code of each state, as reported in ``diagnostics["final_state"]``.
STATE_CODES = {"measure": 0.0, "turn": 1.0, "drive": 2.0}

#: Cycles of a measure state skipped before averaging (the base comes to rest).
STILL_CYCLES = 2


@dataclass
class FinalCommand:
    """One cycle of the final approach: v m/s, w rad/s, state ("measure", "turn",
    "drive"), done (the approach is over), diagnostics (with the state's code,
    `STATE_CODES`, as ``final_state``)."""

    v: float
    w: float
    state: str
    done: bool
    diagnostics: dict[str, float]

    def __post_init__(self) -> None:
        self.diagnostics["final_state"] = STATE_CODES[self.state]


class FinalApproach:
    """The measure-turn-drive loop of the module docstring. Pure: fed once per cycle."""

    def __init__(self, *, window: int, settle: float, scale: float, time_constant: float,
                 max_speed: float, turn_gain: float, max_turn_rate: float,
                 turn_tolerance: float, iterations: int):
        self.window = int(window)
        self.settle = float(settle)
        self.scale = float(scale)
        self.time_constant = float(time_constant)
        self.max_speed = float(max_speed)
        self.turn_gain = float(turn_gain)
        self.max_turn_rate = float(max_turn_rate)
        self.turn_tolerance = float(turn_tolerance)
        self.iterations = int(iterations)
        self.reset()

    def reset(self) -> None:
        """Start over with a measure state."""
        self.state = "measure"
        self.round = 0
        self._skip = STILL_CYCLES
        self._samples: deque[tuple[float, float, float]] = deque(maxlen=self.window)
        self._depths: deque[float] = deque(maxlen=self.window)
        self._bearing = 0.0       # averaged target bearing at the heading _heading0, rad
        self._heading0 = 0.0
        self._sense = 1.0         # +1 drive forward, -1 backward
        self._hold = 0.0          # heading held while driving, rad
        self._beta_prev: float | None = None

    def step(self, tx: float, tz: float, heading: float) -> FinalCommand:
        """One cycle: the target at (tx, tz) in the current camera frame (normalised
        units) and the heading relative to the target view (rad)."""
        if self.state == "measure":
            return self._measure(tx, tz, heading)
        if self.state == "turn":
            return self._turn(heading)
        return self._drive(tz, heading)

    def _within(self, a: np.ndarray) -> np.ndarray:
        """Per column: |mean| <= max(settle, standard error of the mean)."""
        stderr = a.std(axis=0) / math.sqrt(a.shape[0])
        return np.abs(a.mean(axis=0)) <= np.maximum(self.settle, stderr)

    def _measure(self, tx: float, tz: float, heading: float) -> FinalCommand:
        if self._skip > 0:
            self._skip -= 1
            return FinalCommand(0.0, 0.0, "measure", False, {"final_round": float(self.round)})
        self._samples.append((tx, tz, heading))
        if len(self._samples) < self.window:
            return FinalCommand(0.0, 0.0, "measure", False, {"final_round": float(self.round)})
        a = np.array(self._samples, dtype=float)
        h0 = float(a[0, 2])
        a[:, 2] = h0 + np.array([wrap(h - h0) for h in a[:, 2].tolist()])
        mtx, mtz, mh = (float(m) for m in a.mean(axis=0))
        diag = {"final_round": float(self.round), "final_tx": mtx, "final_tz": mtz}
        if bool(np.all(self._within(a[:, :2]))) or self.round >= self.iterations:
            return FinalCommand(0.0, 0.0, "measure", True, diag)
        self.round += 1
        beta = math.atan2(mtx, mtz)
        self._sense = 1.0 if abs(beta) <= 0.5 * math.pi else -1.0
        self._bearing = beta if self._sense > 0.0 else wrap(beta - math.pi)
        self._heading0 = wrap(mh)
        self._beta_prev = None
        self.state = "turn"
        return self._turn(heading)

    def _turn(self, heading: float) -> FinalCommand:
        # the target's bearing grows with the heading (docs/control.md, align)
        beta = wrap(self._bearing + wrap(heading - self._heading0))
        crossed = self._beta_prev is not None and beta * self._beta_prev < 0.0
        self._beta_prev = beta
        diag = {"final_round": float(self.round), "final_bearing": beta}
        if abs(beta) <= self.turn_tolerance or crossed:
            self.state, self._hold = "drive", wrap(heading - beta)
            self._depths.clear()
            return self._drive_command(0.0, heading, diag)
        w = -max(-self.max_turn_rate, min(self.max_turn_rate, self.turn_gain * beta))
        return FinalCommand(0.0, w, "turn", False, diag)

    def _drive(self, tz: float, heading: float) -> FinalCommand:
        self._depths.append(tz)
        diag = {"final_round": float(self.round), "final_depth": tz}
        if len(self._depths) == self.window and bool(
                self._within(np.array(self._depths, dtype=float)[:, None])[0]):
            self.state, self._skip = "measure", STILL_CYCLES
            self._samples.clear()
            return FinalCommand(0.0, 0.0, "measure", False, diag)
        return self._drive_command(tz, heading, diag)

    def _drive_command(self, tz: float, heading: float, diag: dict) -> FinalCommand:
        v = max(-self.max_speed, min(self.max_speed, self.scale * tz / self.time_constant))
        err = wrap(heading - self._hold)
        w = -max(-self.max_turn_rate, min(self.max_turn_rate, self.turn_gain * err))
        return FinalCommand(v, w, "drive", False, diag)
