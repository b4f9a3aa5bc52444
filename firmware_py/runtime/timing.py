"""Timing of the fixed-rate loop: streaming distributions of durations (s) with bounded
memory, and the absolute-deadline grid (cycle k is due at ``t0 + k * period``, s)."""

from __future__ import annotations

import gc
import math
from collections.abc import Callable

import numpy as np

from firmware_py.core.clock import Clock


class TimingStats:
    """Streaming distribution of a non-negative duration (s) in 1 us bins up to
    ``span`` s (values beyond are kept exactly): bounded memory for long runs."""

    def __init__(self, span: float = 0.1, resolution: float = 1e-6):
        self.resolution = resolution
        self._bins = np.zeros(int(round(span / resolution)), dtype=np.int64)
        self._over: list[float] = []
        self.count = 0
        self.max = 0.0

    def add(self, x: float) -> None:
        x = max(0.0, float(x))
        i = int(x / self.resolution)
        if i < self._bins.size:
            self._bins[i] += 1
        else:
            self._over.append(x)
        self.count += 1
        if x > self.max:
            self.max = x

    def quantile(self, q: float) -> float:
        """q in [0, 1]; NaN when empty (bin centres: error <= resolution / 2)."""
        if self.count == 0:
            return math.nan
        rank = min(self.count - 1, int(math.ceil(q * self.count)) - 1)
        rank = max(rank, 0)
        cum = np.cumsum(self._bins)
        if rank < cum[-1]:
            i = int(np.searchsorted(cum, rank + 1))
            return min((i + 0.5) * self.resolution, self.max)
        return sorted(self._over)[rank - int(cum[-1])]

    def histogram(self) -> dict:
        nz = np.nonzero(self._bins)[0]
        return {"resolution_s": self.resolution, "bins": nz.tolist(),
                "counts": self._bins[nz].tolist(), "over": list(self._over)}

    def summary_ms(self) -> dict:
        return {"p50_ms": 1e3 * self.quantile(0.5), "p99_ms": 1e3 * self.quantile(0.99),
                "max_ms": 1e3 * self.max, "count": self.count}


def next_slot(k: int, end: float, t0: float, period: float) -> tuple[int, bool]:
    """(the next slot, late) after slot ``k`` (due ``t0 + k * period``, s) whose cycle
    ended at ``end`` (s): ``k + 1`` on time; late (``end`` after slot k + 1 was due): the
    first slot still in the future, so the grid never slips (the slots in between are
    missed deadlines)."""
    nxt = k + 1
    if end <= t0 + nxt * period:
        return nxt, False
    return max(int(math.ceil((end - t0) / period - 1e-9)), k + 1), True


def run_on_deadlines(clock: Clock, t0: float, period: float,
                     cycle: Callable[[float, float], bool], more: Callable[[], bool],
                     late: Callable[[bool, int], None]) -> None:
    """While ``more()``: sleep until the next deadline ``t0 + k * period`` (s) and call
    ``cycle(now, deadline)`` (-> whether the cycle counted itself as an overrun). A cycle
    that ended after the next deadline goes to ``late(counted, missed deadlines)``.
    On a real-time clock garbage collection is frozen meanwhile (no collector pauses in
    a cycle); virtual time (`Clock.realtime` False) has no deadline to miss and skips the
    full collection that costs tens of ms per run."""
    if clock.realtime:
        gc.collect()
        gc.freeze()
    try:
        k = 0
        while more():
            deadline = t0 + k * period
            clock.sleep_until(deadline)
            counted = cycle(clock.now(), deadline)
            nxt, was_late = next_slot(k, clock.now(), t0, period)
            if was_late:
                late(counted, nxt - (k + 1))
            k = nxt
    finally:
        if clock.realtime:
            gc.unfreeze()
