"""Small, typed interfaces between the firmware loop and the outside world.

The ports of the firmware (here, in the core, so the runtime and vision need no driver
layer): two kinds of driver plug into the loop (`firmware_py.runtime.loop`):

* a `BearingSource` hands the loop the newest `BearingFrame` (bearings of
  identified scene features in the current view, with a capture time stamp);
* a `BaseDriver` takes body velocity commands (v in m/s, w in rad/s; the paper's
  frame: v along the body forward axis, w positive counter-clockwise seen from
  above, i.e. phi increases) and reports `BaseFeedback`.

Every method is non-blocking: the loop calls them once per cycle and must never
wait on I/O. Transport details (CAN, MAVLink, UDP, camera) live in one module per
transport in `drivers/`.

Optional capabilities are declared here with a default, so the loop never has to ask
whether a driver has them: `BearingSource.status` / `BearingSource.reason` (None: the
source does not report its state), `BearingSource.bad_frame_counts` (the frames it
rejected, by `BadFrameReason`; {}), `BaseDriver.notify` (does nothing) and
`counter_snapshot` on both (a copy of the driver's ``counters`` mapping, ints only; {}
without one). The loop reports a source's rejected frames as bad frames.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field

import numpy as np

from firmware_py.core.frames import BearingFrame
from firmware_py.core.reasons import BadFrameReason

#: Severities of `BaseDriver.notify`, on the syslog / MAV_SEVERITY scale (0 emergency .. 7 debug).
NOTIFY_SEVERITY_ERROR = 3
NOTIFY_SEVERITY_INFO = 6


def int_counters(counters) -> dict[str, int]:
    """A copy of a counters mapping (name -> count) with only its integer values."""
    return {str(k): int(v) for k, v in dict(counters or {}).items()
            if isinstance(v, (int, np.integer)) and not isinstance(v, bool)}


class DriverError(RuntimeError):
    """A driver cannot do what it was asked (bus down, peer refused, bad config)."""


class BearingSource(abc.ABC):
    """Produces bearing frames asynchronously; the loop polls for the newest one."""

    @abc.abstractmethod
    def poll(self) -> BearingFrame | None:
        """Return the newest frame received since the last call, or None. Never blocks."""

    @property
    def status(self) -> str | None:
        """What the last `poll` saw, machine-readable ("ok", "black_image", ...).
        Default None: the source does not report a state."""
        return None

    @property
    def reason(self) -> str | None:
        """Human-readable account of `status` ("" or None when there is nothing to say).
        Default None."""
        return None

    def bad_frame_counts(self) -> dict[BadFrameReason, int]:
        """The frames rejected so far, by reason (a copy; only reasons that occurred).
        Default {}: the source rejects nothing or does not say. The loop calls it about
        once per second and when it holds, never per cycle."""
        return {}

    def counter_snapshot(self) -> dict[str, int]:
        """The counters so far (name -> count: bad frames by reason, garbage, drops...): a
        copy of ``self.counters`` when the object keeps one, else {}. Costs a dict copy:
        the loop calls it about once per second, never per cycle."""
        return int_counters(getattr(self, "counters", None))

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release resources."""


@dataclass
class BaseFeedback:
    """What the base reports, as of the last `BaseDriver.poll`.

    ready:        the base accepts velocity commands (axes in closed loop / armed in GUIDED).
    error:        None when healthy, else a short human-readable cause (latched by the driver
                  until `clear` is asked for).
    last_rx:      loop-clock time, s, of the last message received from the base (None: never).
    v, w:         measured body velocity, m/s and rad/s, from wheel odometry (NaN if unknown).
    wheel_pos:    wheel positions (left, right), rev (NaN if unknown).
    extra:        transport-specific details for the run record.
    """

    ready: bool = False
    error: str | None = None
    last_rx: float | None = None
    v: float = math.nan
    w: float = math.nan
    wheel_pos: tuple[float, float] = (math.nan, math.nan)
    extra: dict = field(default_factory=dict)


class BaseDriver(abc.ABC):
    """A differential-drive base that takes (v, w) commands."""

    @abc.abstractmethod
    def open(self) -> None:
        """Connect to the transport; raises `DriverError` on failure."""

    @abc.abstractmethod
    def arm(self, now: float) -> None:
        """Start (or continue) the enabling sequence; progress shows in `poll().ready`."""

    @abc.abstractmethod
    def send_velocity(self, v: float, w: float, now: float) -> None:
        """Command body velocity v (m/s) and w (rad/s). Non-finite values mean zero."""

    @abc.abstractmethod
    def poll(self, now: float) -> BaseFeedback:
        """Process received messages without blocking and return the feedback."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Zero velocity, then disable (idle / hold). Must never raise."""

    def notify(  # noqa: B027 - optional hook, no operator channel by default
            self, text: str, severity: int = NOTIFY_SEVERITY_INFO) -> None:
        """Tell the operator (e.g. STATUSTEXT to a ground station) `text`, with `severity`
        on the syslog scale (`NOTIFY_SEVERITY_ERROR` for a fault). Must not block. Default:
        nothing (a base without an operator channel)."""

    def counter_snapshot(self) -> dict[str, int]:
        """The counters so far (name -> count: bad frames by reason, garbage, drops...): a
        copy of ``self.counters`` when the object keeps one, else {}. Costs a dict copy:
        the loop calls it about once per second, never per cycle."""
        return int_counters(getattr(self, "counters", None))

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release the transport (after `stop`)."""


@dataclass(frozen=True)
class CapturedFrame:
    """A grey image (h, w) uint8, its capture stamp (s, loop clock) and sequence number."""

    image: np.ndarray
    stamp: float
    seq: int


class FrameGrabber(abc.ABC):
    """A camera (device, file, directory, rendered): hands over each new frame once."""

    @abc.abstractmethod
    def grab(self) -> CapturedFrame | None:
        """The newest frame not handed over yet, or None. Never blocks; raises
        `DriverError` when the camera failed."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the camera."""
