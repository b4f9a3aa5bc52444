"""Bearing frames: the bearings of identified scene features in one view.

The one data type that crosses every layer: bearing sources produce it, the estimator
consumes it, the simulator's sensor and the vision front end create it.
Units: rad, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_py.core.angles import wrap_array
from firmware_py.core.reasons import BadFrameReason

_CONTENT = BadFrameReason.CONTENT


class BadFrameError(ValueError):
    """Outside data (a bearing frame, a bus message) is malformed: ``reason`` says why
    (typed, for counting), the message says it to a person."""

    def __init__(self, message: str, reason: BadFrameReason):
        super().__init__(message)
        self.reason = reason

    @classmethod
    def because(cls, reason: BadFrameReason, detail: str) -> BadFrameError:
        """The error ``"<reason>: <detail>"``."""
        return cls(f"{reason.value}: {detail}", reason)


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
        """Validate outside data and build a frame; raises `BadFrameError` (reason
        `BadFrameReason.CONTENT`).

        Features with a non-finite bearing are dropped (a dropout), duplicate ids
        and mismatched lengths are errors, bearings are wrapped into (-pi, pi].
        """
        try:
            ids_arr = np.asarray(ids, dtype=np.int64).reshape(-1)
            brg = np.asarray(bearings, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError, OverflowError) as exc:
            raise BadFrameError(f"bearing frame is not numeric: {exc}", _CONTENT) from None
        if ids_arr.shape != brg.shape:
            raise BadFrameError(
                f"bearing frame has {ids_arr.size} ids but {brg.size} bearings", _CONTENT)
        if not isinstance(stamp, (int, float)) or not math.isfinite(stamp):
            raise BadFrameError(f"bearing frame stamp is not a finite time: {stamp!r}",
                                _CONTENT)
        if np.unique(ids_arr).size != ids_arr.size:
            raise BadFrameError("bearing frame has duplicate feature ids", _CONTENT)
        keep = np.isfinite(brg)
        ids_arr, brg = ids_arr[keep], brg[keep]
        brg = wrap_array(brg)
        ids_arr.setflags(write=False)
        brg.setflags(write=False)
        return BearingFrame(ids=ids_arr, bearings=brg, stamp=float(stamp), seq=int(seq))

    def __len__(self) -> int:
        return int(self.ids.size)
