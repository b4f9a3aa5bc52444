"""The initial view (view 1) of a run: ``count`` consecutive fresh frames of the robot
standing still (the base ready and commanded zero), each sharing at least
``min_triplets`` features with the target view, averaged by `views.average_frames`.

A stale frame, one sharing too few features (a malformed one shares none), an average
that does, or a base no longer ready (`InitialViewCollector.restart`) restarts the
collection: counted in `InitialViewCollector.restarts` and told to ``on_restart``.
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_py.core.frames import BearingFrame
from firmware_py.core.views import average_frames, form_triplets

#: on_restart(now s, message, frames dropped)
OnRestart = Callable[[float, str, int], None]


class InitialViewCollector:
    """Collects the initial view against ``target`` (a `BearingFrame` with at least
    ``min_triplets`` features: TypeError, ValueError); ``max_frame_age`` (s): a frame
    older is stale."""

    def __init__(self, target: BearingFrame, *, count: int, min_triplets: int,
                 max_frame_age: float, on_restart: OnRestart):
        if not isinstance(target, BearingFrame):
            raise TypeError("target must be a firmware_py.core.frames.BearingFrame")
        if len(target) < min_triplets:
            raise ValueError(f"target view has {len(target)} features, fewer than "
                             f"min_triplets={min_triplets}")
        self.target = target
        self.count = int(count)
        self.min_triplets = int(min_triplets)
        self.max_frame_age = float(max_frame_age)
        self.on_restart = on_restart
        self.frames: list[BearingFrame] = []
        self.restarts = 0    # collections dropped after at least one frame

    def shared(self, frame: BearingFrame) -> int:
        """Features of ``frame`` shared with the target view (0 for a malformed frame)."""
        try:
            checked = BearingFrame.create(frame.ids, frame.bearings, frame.stamp, frame.seq)
            return len(form_triplets(checked, checked, self.target))
        except (ValueError, TypeError, AttributeError):
            return 0

    def add(self, now: float, frame: BearingFrame | None, age: float | None,
            new: bool) -> tuple[BearingFrame, str] | None:
        """Take this cycle's newest ``frame`` (``age`` s old; ``new``: not seen before);
        (the initial view, what it is) once ``count`` are in, else None."""
        if frame is None or age is None or age > self.max_frame_age:
            self.restart(now, "stale frame")
            return None
        if not new or (self.frames and frame is self.frames[-1]):
            return None
        n = self.shared(frame)
        if n < self.min_triplets:
            self.restart(now, f"frame seq {frame.seq} shares {n} features with the target "
                              f"(min_triplets {self.min_triplets})")
            return None
        self.frames.append(frame)
        if len(self.frames) < self.count:
            return None
        try:
            view = average_frames(self.frames)
        except ValueError as exc:
            self.restart(now, f"cannot average the frames: {exc}")
            return None
        n = self.shared(view)
        if n < self.min_triplets:
            self.restart(now, f"their average shares {n} features with the target")
            return None
        self.frames = []
        frames = (f"seq {view.seq}" if self.count == 1 else
                  f"the average of {self.count} frames to seq {view.seq}")
        return view, f"initial view {frames} with {n} features shared with the target"

    def restart(self, now: float, cause: str) -> None:
        """Drop the frames collected so far (counted and told when there were any)."""
        if not self.frames:
            return
        n = len(self.frames)
        self.frames = []
        self.restarts += 1
        self.on_restart(now, f"initial view collection restarted after {n} frames: {cause}",
                        n)
