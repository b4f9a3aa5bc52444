"""Views of the homing task and the triplets they form.

The target view (view 3) is taught once; the initial view (view 1) is taken at the start
of a run; both are reference views, each the `average_frames` of several frames of a
still camera (docs/estimation.md, "Reference views from several frames"). The current
view (view 2) is the newest frame. A triplet is a feature id present in all three, with
its three bearings (rad).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from firmware_py.core import triplet_kernels
from firmware_py.core.angles import wrap_array
from firmware_py.core.frames import BearingFrame

#: `average_frames` keeps a feature's bearings within this many robust standard
#: deviations (1.4826 x the median absolute deviation) of its circular median
OUTLIER_SIGMAS = 5.0


@dataclass(frozen=True)
class Triplets:
    """Bearings (rad) of the features seen in all three views, aligned by `ids`."""

    ids: np.ndarray
    theta1: np.ndarray
    theta2: np.ndarray
    theta3: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.size)


def _arrays(frame: BearingFrame) -> tuple[np.ndarray, np.ndarray]:
    return (np.ascontiguousarray(frame.ids, dtype=np.int64),
            np.ascontiguousarray(frame.bearings, dtype=np.float64))


def form_triplets(initial: BearingFrame, current: BearingFrame, target: BearingFrame) -> Triplets:
    """Join the three views on feature id (ids sorted ascending in the result; compiled:
    `firmware_py.core.triplet_kernels.join`)."""
    a, b, c = _arrays(initial), _arrays(current), _arrays(target)
    m = min(a[0].size, b[0].size, c[0].size)
    ids = np.empty(m, dtype=np.int64)
    theta = np.empty((3, m))
    k = triplet_kernels.join(*a, *b, *c, ids, theta)
    return Triplets(ids=ids[:k], theta1=theta[0, :k], theta2=theta[1, :k], theta3=theta[2, :k])


def average_frames(frames: Sequence[BearingFrame], min_fraction: float = 0.5) -> BearingFrame:
    """One reference view from frames of a still camera: per feature id, a robust
    circular centre of its bearings (rad).

    The window is `OUTLIER_SIGMAS` robust standard deviations of the noise, pooled over
    the ids (1.4826 x the median over ids of their median absolute deviation about their
    circular median). An id's centre is its sample with the most others within the
    window (ties: the least sum of angular distances, the circular median); bearings
    farther than the window from it are dropped, the window is taken again from the
    deviations kept (tighter where many frames were wrong) and applied once more, and the
    result is the centre plus the
    mean of the remaining deviations (a circular mean about the centre). Wrong matches
    that change from frame to frame (scattered) do not move it even in more than half of
    an id's frames; one that persists in most frames is the id's bearing (a persistent
    wrong match stays wrong: the estimator's RANSAC has to reject it). Ids seen in fewer than
    ``min_fraction`` of the frames are left out; ids ascend in the result, whose stamp (s)
    and seq are those of the newest frame (largest stamp). One frame gives itself back.

    Raises ValueError for an empty sequence, an item that is not a `BearingFrame`, a
    frame that `BearingFrame.create` would refuse, or ``min_fraction`` outside (0, 1].
    """
    if isinstance(frames, (BearingFrame, str, bytes)) or not isinstance(frames, Sequence):
        raise ValueError(f"frames must be a sequence of BearingFrame, got "
                         f"{type(frames).__name__}")
    if len(frames) == 0:
        raise ValueError("cannot average an empty list of frames")
    try:
        min_fraction = float(min_fraction)
    except (TypeError, ValueError):
        raise ValueError(f"min_fraction must be a number, got {min_fraction!r}") from None
    if not 0.0 < min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be in (0, 1], got {min_fraction!r}")
    checked = []
    for i, f in enumerate(frames):
        if not isinstance(f, BearingFrame):
            raise ValueError(f"frames[{i}] is a {type(f).__name__}, not a BearingFrame")
        try:   # a frame built directly, not through `create`, may be anything
            checked.append(BearingFrame.create(f.ids, f.bearings, f.stamp, f.seq))
        except (ValueError, TypeError) as exc:
            raise ValueError(f"frames[{i}]: {exc}") from None
    newest = max(range(len(checked)), key=lambda i: (checked[i].stamp, i))
    ids = np.unique(np.concatenate([f.ids for f in checked]))
    table = np.full((ids.size, len(checked)), np.nan)       # bearings by (id, frame)
    for j, f in enumerate(checked):
        table[np.searchsorted(ids, f.ids), j] = f.bearings
    seen = np.isfinite(table)
    need = max(1, math.ceil(min_fraction * len(checked) - 1e-9))
    rows = seen.sum(axis=1) >= need
    ids, table, seen = ids[rows], table[rows], seen[rows]
    # circular median: the sample with the least sum of angular distances to the others
    dist = np.abs(wrap_array(table[:, :, None] - table[:, None, :]))     # (n, K, K)
    dist = np.where(seen[:, None, :] & seen[:, :, None], dist, np.inf)
    cost = np.where(np.isfinite(dist), dist, 0.0).sum(axis=2)
    cost[~seen] = np.inf
    rows = np.arange(ids.size)
    if ids.size == 0:
        return BearingFrame.create(ids, np.zeros(0), checked[newest].stamp, checked[newest].seq)
    median = table[rows, np.argmin(cost, axis=1)]
    dev = np.where(seen, wrap_array(table - median[:, None]), np.nan)
    mad = np.nanmedian(np.abs(dev), axis=1)
    # the window: OUTLIER_SIGMAS robust sigmas of the noise, pooled over the ids (the
    # median of their MADs: ids whose median a wrong match moved are a minority); the
    # centre is the sample with the most others inside it (then the least cost), so
    # wrong matches in half or more of an id's frames, scattered, do not move it
    window = OUTLIER_SIGMAS * 1.4826 * float(np.median(mad))
    crowd = (dist <= window).sum(axis=2).astype(float)
    crowd[~seen] = -1.0
    best = crowd == crowd.max(axis=1, keepdims=True)
    centre = table[rows, np.argmin(np.where(best, cost, np.inf), axis=1)]
    dev = np.where(seen, wrap_array(table - centre[:, None]), np.nan)
    keep = seen & (np.abs(np.nan_to_num(dev)) <= window)
    # the window again from the kept deviations only (the first, from every sample, is
    # wide where many frames are wrong)
    kept_mad = np.nanmedian(np.where(keep, np.abs(dev), np.nan), axis=1)
    window = min(window, OUTLIER_SIGMAS * 1.4826 * float(np.median(kept_mad)))
    keep &= np.abs(np.nan_to_num(dev)) <= window      # the centre stays (deviation 0)
    mean_dev = np.where(keep, np.nan_to_num(dev), 0.0).sum(axis=1) / keep.sum(axis=1)
    out = checked[newest]
    return BearingFrame.create(ids, centre + mean_dev, out.stamp, out.seq)


@functools.cache
def warm_up() -> None:
    """Compile (or load from the disk cache) the join, once per process, for frames as
    `BearingFrame.create` makes them (read-only arrays)."""
    frame = BearingFrame.create([3, 1, 2], [0.1, 0.2, 0.3], 0.0)
    form_triplets(frame, frame, frame)
