"""Clocks for the firmware loop, injected so that the loop is exact in tests.

A clock has two methods:

* ``now() -> float``: monotonic time, s (never goes backwards);
* ``sleep_until(deadline: float) -> None``: return at (or as soon as possible after)
  the absolute time ``deadline``, s; returns at once if it has passed.

Three implementations:

* `MonotonicClock`: the real one (``time.monotonic``; ``time.sleep`` until shortly
  before the deadline, then an optional short busy-wait ``spin_s`` to cut wake-up
  jitter).
* `SimClock`: simulated time that only moves when told (``advance``) or when the loop
  sleeps (``sleep_until`` jumps to the deadline at once): tests are exact and fast.
* `ScaledClock`: real time run ``scale`` times faster (or slower) than the wall, for
  faster-than-real-time HIL runs: ``now = scale * (monotonic - start)``.
"""

from __future__ import annotations

import math
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """What the loop needs from a clock (times in s)."""

    def now(self) -> float: ...

    def sleep_until(self, deadline: float) -> None: ...


class MonotonicClock:
    """The real monotonic clock (s). ``spin_s`` (s, >= 0): the last part of every sleep
    is a busy-wait of at most this long, which trades a little CPU for lower jitter."""

    def __init__(self, spin_s: float = 0.0):
        if not (isinstance(spin_s, (int, float)) and math.isfinite(spin_s) and spin_s >= 0):
            raise ValueError(f"spin_s must be a finite number >= 0, got {spin_s!r}")
        self.spin_s = float(spin_s)
        self._now = time.monotonic

    def now(self) -> float:
        return self._now()

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - self._now()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while self._now() < deadline:
            pass


class SimClock:
    """Simulated time, s. ``sleep_until`` jumps to the deadline (never backwards);
    ``advance(dt)`` models time spent computing (e.g. a slow cycle in a test)."""

    def __init__(self, start: float = 0.0):
        if not math.isfinite(start):
            raise ValueError(f"start must be finite, got {start!r}")
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> None:
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be finite and >= 0 s, got {dt!r}")
        self._t += float(dt)

    def sleep_until(self, deadline: float) -> None:
        if deadline > self._t:
            self._t = float(deadline)


class ScaledClock:
    """Real time scaled by ``scale`` (> 0): ``now()`` advances ``scale`` s per wall second,
    starting at ``start``. Used for faster-than-real-time simulation (scale > 1)."""

    def __init__(self, scale: float = 1.0, start: float = 0.0, spin_s: float = 0.0):
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a finite number > 0, got {scale!r}")
        self.scale = float(scale)
        self._real = MonotonicClock(spin_s)
        self._origin = self._real.now()
        self._start = float(start)

    def now(self) -> float:
        return self._start + self.scale * (self._real.now() - self._origin)

    def sleep_until(self, deadline: float) -> None:
        self._real.sleep_until(self._origin + (deadline - self._start) / self.scale)
