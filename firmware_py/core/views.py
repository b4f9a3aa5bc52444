"""Views of the homing task and the triplets they form.

The target view (view 3) is taught once; the initial view (view 1) is the first
usable frame of a run; the current view (view 2) is the newest frame. A triplet is a
feature id present in all three, with its three bearings (rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_py.core.frames import BearingFrame


@dataclass(frozen=True)
class Triplets:
    """Bearings (rad) of the features seen in all three views, aligned by `ids`."""

    ids: np.ndarray
    theta1: np.ndarray
    theta2: np.ndarray
    theta3: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.size)


def form_triplets(initial: BearingFrame, current: BearingFrame, target: BearingFrame) -> Triplets:
    """Join the three views on feature id (ids sorted ascending in the result)."""
    common = np.intersect1d(np.intersect1d(initial.ids, current.ids, assume_unique=True),
                            target.ids, assume_unique=True)

    def pick(frame: BearingFrame) -> np.ndarray:
        order = np.argsort(frame.ids)
        pos = np.searchsorted(frame.ids, common, sorter=order)
        return frame.bearings[order[pos]]

    return Triplets(ids=common, theta1=pick(initial), theta2=pick(current), theta3=pick(target))
