"""In-memory drivers for tests, benchmarks and the in-process simulator.

* `FakeBase`: a `BaseDriver` that records every command and whose behaviour is
  scriptable: arming takes ``arm_polls`` polls, ``error`` sets a base error (cleared by
  `arm` unless ``clear_error_on_arm`` is False),
  ``feedback_lost`` stops its messages (``last_rx`` freezes), ``fail_on`` makes a method
  raise. With a ``plant`` (anything with ``step(v, w, dt)``, e.g. `hil_sim.plant.Unicycle`)
  it integrates the commanded velocity between polls (zero-order hold; `advance`), which
  makes it the base of the in-process simulator.
* `QueueBearingSource`: frames pushed by a test (or another thread) come out of `poll`,
  newest first, older ones dropped, like a real asynchronous source.
* `SensorBearingSource`: frames measured by a sensor (``measure(pose, stamp)``, e.g.
  `hil_sim.sensor.BearingSensor`) at the pose of a plant, at a fixed frame rate of the
  loop clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import BaseDriver, BaseFeedback, BearingSource, DriverError


class FakeBase(BaseDriver):
    """Scriptable in-memory base. ``commands`` holds (now, v, w) of every send."""

    def __init__(self, arm_polls: int = 1, plant=None):
        self.arm_polls = int(arm_polls)
        self.plant = plant
        self.commands: list[tuple[float, float, float]] = []
        self.opened = False
        self.stops = 0
        self.closed = False
        self.error: str | None = None
        self.feedback_lost = False
        self.clear_error_on_arm = True  # like the clear-errors step of a real arming sequence
        self.fail_on: dict[str, Exception] = {}
        self._arm_calls = 0
        self._armed = False
        self._last_rx: float | None = None
        self._v = 0.0
        self._w = 0.0
        self._last_t: float | None = None

    def _maybe_fail(self, method: str) -> None:
        exc = self.fail_on.get(method)
        if exc is not None:
            raise exc

    # BaseDriver
    def open(self) -> None:
        self._maybe_fail("open")
        self.opened = True

    def arm(self, now: float) -> None:
        self._maybe_fail("arm")
        if not self.opened:
            raise DriverError("arm before open")
        self._arm_calls += 1
        if self.clear_error_on_arm:
            self.error = None

    def send_velocity(self, v: float, w: float, now: float) -> None:
        self._maybe_fail("send_velocity")
        v = float(v) if math.isfinite(v) else 0.0
        w = float(w) if math.isfinite(w) else 0.0
        if not self._armed:
            v = w = 0.0
        self.commands.append((float(now), v, w))
        self._v, self._w = v, w

    def advance(self, now: float):
        """Move the plant (if any) to loop time ``now`` (s) under the command in force
        (zero-order hold) and return its pose; idempotent for one ``now``, so a sensor
        can measure the pose of the instant it stamps a frame with."""
        if self._last_t is None or now > self._last_t:
            if self.plant is not None and self._last_t is not None:
                self.plant.step(self._v, self._w, now - self._last_t)
            self._last_t = float(now)
        return None if self.plant is None else self.plant.pose

    def poll(self, now: float) -> BaseFeedback:
        self._maybe_fail("poll")
        self.advance(now)
        if self._arm_calls >= self.arm_polls and self.opened and self.error is None:
            self._armed = True
        if not self.feedback_lost:
            self._last_rx = float(now)
        return BaseFeedback(ready=self._armed, error=self.error, last_rx=self._last_rx,
                            v=self._v, w=self._w)

    def stop(self) -> None:
        self.stops += 1
        self._v = self._w = 0.0
        self._armed = False
        self._arm_calls = 0

    def close(self) -> None:
        self.closed = True


class SensorBearingSource(BearingSource):
    """Frames of ``sensor.measure(pose(), stamp)`` at ``rate_hz`` on ``clock``; a frame is
    stamped with the time it was taken and handed out ``latency`` s later. Frames are due
    on the grid ``t0 + n / rate_hz`` (t0: the first poll), so a loop polling at the same
    rate gets one every cycle (a due time within 1 ns counts as reached)."""

    def __init__(self, sensor, pose: Callable[[], tuple[float, float, float]], clock,
                 rate_hz: float = 30.0, latency: float = 0.0):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if not (math.isfinite(latency) and latency >= 0):
            raise ValueError(f"latency must be >= 0 s, got {latency!r}")
        self.sensor = sensor
        self.pose = pose
        self.clock = clock
        self.period = 1.0 / rate_hz
        self.latency = float(latency)
        self._t0: float | None = None
        self._n = 0                                  # frames due so far
        self._pending: BearingFrame | None = None

    def poll(self) -> BearingFrame | None:
        now = self.clock.now()
        if self._t0 is None:
            self._t0 = now
        out = None
        if self._pending is not None and now >= self._pending.stamp + self.latency - 1e-9:
            out, self._pending = self._pending, None
        if now >= self._t0 + self._n * self.period - 1e-9:
            frame = self.sensor.measure(self.pose(), stamp=now)
            self._n = math.floor((now - self._t0) / self.period + 1e-6) + 1
            if self.latency == 0.0:
                out = frame
            else:
                self._pending = frame
        return out
