"""Clocks for the firmware loop, injected so that the loop is exact in tests.

A clock has two methods and says what its time is:

* ``now() -> float``: monotonic time, s (never goes backwards);
* ``sleep_until(deadline: float) -> None``: return at (or as soon as possible after)
  the absolute time ``deadline``, s; returns at once if it has passed;
* ``realtime``: True when its time passes with the wall (a deadline can be missed, so
  the loop keeps the garbage collector out of its cycles), False for virtual time.

Three implementations:

* `MonotonicClock`: the real one (``time.monotonic``; ``time.sleep`` until shortly
  before the deadline, then an optional short busy-wait ``spin_s`` to cut wake-up
  jitter).
* `SimClock`: simulated time that only moves when told (``advance``) or when the loop
  sleeps (``sleep_until`` jumps to the deadline at once): tests are exact and fast.
* `ScaledClock`: real time run ``scale`` times faster (or slower) than the wall, for
  faster-than-real-time HIL runs: ``now = start + scale * (monotonic - origin)``. It is
  the one place where simulated and wall durations are converted (`wall_seconds`,
  `sim_seconds`) and it sleeps simulated durations (`sleep`).

A time scale (simulated s per wall s) is accepted in one range everywhere (the loop, the
HIL scenario, both simulator processes): `check_time_scale`, `TimeScale` for pydantic
fields, limit `MAX_TIME_SCALE`.
"""

from __future__ import annotations

import math
import time
from typing import Annotated, Protocol, runtime_checkable

from pydantic import AfterValidator

MAX_TIME_SCALE = 100.0
"""Largest time scale, simulated s per wall s. At 100 a 30 Hz loop cycle is 0.33 ms of
wall time and the base's 0.5 s command watchdog 5 ms: about the cost of one cycle in
Python and the resolution of a sleep, so a larger scale measures scheduling, not the
robot. Fast in-process clock tests use 50; HIL runs use 1 to 5 (docs/hil.md)."""


def check_time_scale(scale) -> float:
    """``scale`` (simulated s per wall s) as a float; ValueError unless it is a finite
    number with 0 < scale <= `MAX_TIME_SCALE`."""
    if isinstance(scale, bool):
        raise ValueError(f"input should be a number, got {scale!r}")
    try:
        s = float(scale)
    except (TypeError, ValueError):
        raise ValueError(f"input should be a number, got {scale!r}") from None
    if not math.isfinite(s):
        raise ValueError("input should be a finite number")
    if s <= 0.0:
        raise ValueError("input should be greater than 0")
    if s > MAX_TIME_SCALE:
        raise ValueError(f"input should be less than or equal to {MAX_TIME_SCALE:g}")
    return s


#: A pydantic field type validated by `check_time_scale`.
TimeScale = Annotated[float, AfterValidator(check_time_scale)]


@runtime_checkable
class Clock(Protocol):
    """What the loop needs from a clock (times in s)."""

    realtime: bool

    def now(self) -> float: ...

    def sleep_until(self, deadline: float) -> None: ...


class MonotonicClock:
    """The real monotonic clock (s). ``spin_s`` (s, >= 0): the last part of every sleep
    is a busy-wait of at most this long, which trades a little CPU for lower jitter."""

    realtime = True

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

    realtime = False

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
    """Real time scaled by ``scale`` (`check_time_scale`): ``now()`` advances ``scale`` s
    per wall second and equals ``start`` (s) at the monotonic instant ``origin`` (s;
    default: construction). ``start == origin`` at scale 1 is ``time.monotonic`` itself."""

    realtime = True

    def __init__(self, scale: float = 1.0, start: float = 0.0, spin_s: float = 0.0,
                 origin: float | None = None):
        try:
            self.scale = check_time_scale(scale)
        except ValueError as exc:
            raise ValueError(f"scale: {exc}") from None
        self._real = MonotonicClock(spin_s)
        self._origin = self._real.now() if origin is None else float(origin)
        self._start = float(start)

    def now(self) -> float:
        return self._start + self.sim_seconds(self._real.now() - self._origin)

    def sleep_until(self, deadline: float) -> None:
        self._real.sleep_until(self._origin + self.wall_seconds(deadline - self._start))

    def sleep(self, dt: float) -> None:
        """Sleep ``dt`` s of this clock (simulated s; at once when ``dt <= 0``)."""
        self.sleep_until(self.now() + dt)

    def wall_seconds(self, dt: float) -> float:
        """The wall seconds that ``dt`` s of this clock (simulated s) take: ``dt / scale``."""
        return dt / self.scale

    def sim_seconds(self, dt_wall: float) -> float:
        """The s of this clock (simulated s) that pass in ``dt_wall`` wall seconds:
        ``dt_wall * scale``."""
        return dt_wall * self.scale
