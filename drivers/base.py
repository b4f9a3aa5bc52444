"""Small, typed interfaces between the firmware loop and the outside world.

Two kinds of driver plug into the loop (`firmware_py.loop`):

* a `BearingSource` hands the loop the newest `BearingFrame` (bearings of
  identified scene features in the current view, with a capture time stamp);
* a `BaseDriver` takes body velocity commands (v in m/s, w in rad/s; the paper's
  frame: v along the body forward axis, w positive counter-clockwise seen from
  above, i.e. phi increases) and reports `BaseFeedback`.

Every method is non-blocking: the loop calls them once per cycle and must never
wait on I/O. Transport details (CAN, MAVLink, UDP, camera) live in one module per
transport beside this one.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field

import numpy as np

from firmware_py.angles import wrap_array


class DriverError(RuntimeError):
    """A driver cannot do what it was asked (bus down, peer refused, bad config)."""


class BadFrameError(ValueError):
    """Outside data (a bearing frame, a bus message) is malformed."""


@dataclass(frozen=True)
class BearingFrame:
    """Bearings of identified features in one view.

    ids:      feature identities (int64), unique within the frame; the same id in
              the target view, the initial view and the current view is the same
              scene feature (a landmark id, or a target-keypoint index).
    bearings: rad, measured from the camera's forward axis toward body +x
              (NOTES §1: theta = atan2(x_c, z_c)), wrapped into (-pi, pi].
    stamp:    capture time, s, on the clock of the loop that consumes the frame.
    seq:      source sequence number (monotonic per source).
    """

    ids: np.ndarray
    bearings: np.ndarray
    stamp: float
    seq: int = 0

    @staticmethod
    def create(ids, bearings, stamp: float, seq: int = 0) -> "BearingFrame":
        """Validate outside data and build a frame; raises `BadFrameError`.

        Features with a non-finite bearing are dropped (a dropout), duplicate ids
        and mismatched lengths are errors, bearings are wrapped into (-pi, pi].
        """
        try:
            ids_arr = np.asarray(ids, dtype=np.int64).reshape(-1)
            brg = np.asarray(bearings, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise BadFrameError(f"bearing frame is not numeric: {exc}") from None
        if ids_arr.shape != brg.shape:
            raise BadFrameError(
                f"bearing frame has {ids_arr.size} ids but {brg.size} bearings"
            )
        if not isinstance(stamp, (int, float)) or not math.isfinite(stamp):
            raise BadFrameError(f"bearing frame stamp is not a finite time: {stamp!r}")
        if np.unique(ids_arr).size != ids_arr.size:
            raise BadFrameError("bearing frame has duplicate feature ids")
        keep = np.isfinite(brg)
        ids_arr, brg = ids_arr[keep], brg[keep]
        brg = wrap_array(brg)
        ids_arr.setflags(write=False)
        brg.setflags(write=False)
        return BearingFrame(ids=ids_arr, bearings=brg, stamp=float(stamp), seq=int(seq))

    def __len__(self) -> int:
        return int(self.ids.size)


class BearingSource(abc.ABC):
    """Produces bearing frames asynchronously; the loop polls for the newest one."""

    @abc.abstractmethod
    def poll(self) -> BearingFrame | None:
        """Return the newest frame received since the last call, or None. Never blocks."""

    def close(self) -> None:  # noqa: B027 - optional hook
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

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the transport (after `stop`)."""
