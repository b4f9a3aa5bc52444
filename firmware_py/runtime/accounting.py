"""The loop's accounting: holds by `HoldReason`, rejected bearing frames by
`BadFrameReason` (the loop's own and the bearing source's), and every counter of a run.

Counters are named by origin: ``bearing.*`` (the source's ``counter_snapshot``),
``base.*`` (the driver's), ``record.*`` (the run record's) and ``loop.*``
(`Accounting.own`: ``cycles``, ``overruns``, ``missed_deadlines``, ``bad_frames``,
``bad_frames_<reason>``, ``holds``, ``holds_<reason>``, ``initial_view_restarts``). They
are sampled every `COUNTER_PERIOD_S` (never per cycle). A hold's cause names what the
inputs did: the source's account of its state, the controller's `InvalidReason`, and
the bad frames of the last `BAD_FRAME_WINDOW_S` or more by reason.

`Accounting` keeps no reference to the loop or its parts: each call is handed the objects
it reads (a failing ``counter_snapshot`` / ``bad_frame_counts`` reads as {}, logged once
per origin: counters must never stop the robot).
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Callable, Sequence

from firmware_py.core.ports import BearingSource
from firmware_py.core.reasons import BadFrameReason, HoldReason, InvalidReason
from firmware_py.runtime.records import RunRecord
from firmware_py.runtime.supervisor import Verdict

log = logging.getLogger("tt1d.loop")

COUNTER_PERIOD_S = 1.0     # loop-clock s between counter samples
BAD_FRAME_WINDOW_S = 1.0   # a hold reports the bad frames of at least the last this many s

BadFrames = dict[BadFrameReason, int]


class Accounting:
    """Holds entered, frames the loop rejected, the source's rejected frames as of the
    last sample (`sample`), and the last few samples of bad frames by reason (for the
    account of a hold)."""

    def __init__(self) -> None:
        self.holds: Counter[HoldReason] = Counter()
        self.rejected: Counter[BadFrameReason] = Counter()    # by the loop
        self.source_bad = 0                                   # as of the last sample
        self.next_sample = -math.inf                          # loop-clock s
        self._samples: deque[tuple[float, BadFrames]] = deque(maxlen=8)
        self._failures: set[str] = set()

    @property
    def bad_frames(self) -> int:
        """Bad bearing frames so far: rejected by the loop, and by the source (as of the
        last sample)."""
        return sum(self.rejected.values()) + self.source_bad

    def reject(self, reason: BadFrameReason) -> None:
        self.rejected[reason] += 1

    def hold(self, reason: HoldReason) -> None:
        self.holds[reason] += 1

    # ------------------------------------------------------------------ counters
    def own(self, *, cycles: int, overruns: int, missed_deadlines: int,
            initial_view_restarts: int) -> dict[str, int]:
        """The loop's counters (``loop.*`` without the prefix)."""
        out = {"cycles": cycles, "overruns": overruns, "missed_deadlines": missed_deadlines,
               "bad_frames": sum(self.rejected.values()), "holds": sum(self.holds.values()),
               "initial_view_restarts": initial_view_restarts}
        out.update({f"bad_frames_{r.value}": n for r, n in self.rejected.items()})
        out.update({f"holds_{r.value}": n for r, n in self.holds.items()})
        return out

    def totals(self, parts: Sequence[tuple[str, object | None]],
               own: dict[str, int]) -> dict[str, int]:
        """Every counter, ``origin.name``: each ``(origin, obj)`` of ``parts`` (None: left
        out) by its ``counter_snapshot``, then ``loop.*`` = ``own``."""
        out: dict[str, int] = {}
        for origin, obj in parts:
            if obj is not None:
                snap = self._read(origin, obj.counter_snapshot)
                out.update({f"{origin}.{k}": v for k, v in snap.items()})
        out.update({f"loop.{k}": v for k, v in own.items()})
        return out

    def sample(self, now: float, source: BearingSource, totals: dict[str, int],
               record: RunRecord | None, origin: float | None) -> None:
        """A sample at loop time ``now`` (s): the source's rejected frames, and the
        counter ``totals`` to the record (/tt1d/counters, t in s since ``origin``); the
        next one is due `COUNTER_PERIOD_S` later."""
        self.next_sample = now + COUNTER_PERIOD_S - 1e-9
        counts = self._read("bearing", source.bad_frame_counts)
        self.source_bad = sum(counts.values())
        self._samples.append((now, self._with_own(counts)))
        if record is not None:
            try:
                record.counter_sample(now - (origin or 0.0), totals)
            except Exception:  # a full disk must not stop the robot
                log.exception("cannot record the counters")

    def bad_frames_by_reason(self) -> BadFrames:
        """Bad frames by reason as of the last `sample` (the source's and the loop's)."""
        return dict(self._samples[-1][1]) if self._samples else dict(self.rejected)

    def _with_own(self, source_counts: BadFrames) -> BadFrames:
        out = dict(source_counts)
        for reason, n in self.rejected.items():
            out[reason] = out.get(reason, 0) + n
        return out

    def _read(self, origin: str, fn: Callable[[], dict]) -> dict:
        try:
            return fn()
        except Exception as exc:  # noqa: BLE001 - counters must not stop the robot
            if origin not in self._failures:
                self._failures.add(origin)
                log.warning("cannot read the %s counters: %s: %s", origin,
                            type(exc).__name__, exc)
            return {}

    # ------------------------------------------------------------------ holds
    def hold_cause(self, now: float, verdict: Verdict, source: BearingSource,
                   invalid: InvalidReason | None, start: float | None) -> str:
        """The text of a hold for ``verdict``: its cause, plus the source's own account
        when its `status` is not "ok" (a camera: "black image", ...), the controller's
        reason ``invalid`` for an output-invalid hold, and the bad frames of the last
        `BAD_FRAME_WINDOW_S` or more by reason (``start``: loop time of the run start)."""
        cause = verdict.cause
        status, reason = source.status, source.reason
        if status is not None and status != "ok" and reason:
            cause = f"{cause} (source {status}: {reason})"
        if verdict.reason is HoldReason.OUTPUT_INVALID and invalid is not None:
            cause = f"{cause} (controller: {invalid.value})"
        note = self._bad_frame_note(now, source, start)
        return f"{cause}; {note}" if note else cause

    def _bad_frame_note(self, now: float, source: BearingSource, start: float | None) -> str:
        """"N bad bearing frames in the last T s (reason n, ...)" since the newest sample
        at least `BAD_FRAME_WINDOW_S` old, else the oldest ("" when there were none)."""
        current = self._with_own(self._read("bearing", source.bad_frame_counts))
        since, before = (start if start is not None else now), {}
        for i, (t, counts) in enumerate(self._samples):
            if i == 0 or t <= now - BAD_FRAME_WINDOW_S:
                since, before = t, counts
        delta = {r: n - before.get(r, 0) for r, n in current.items() if n > before.get(r, 0)}
        if not delta:
            return ""
        reasons = ", ".join(f"{r.value} {n}"
                            for r, n in sorted(delta.items(), key=lambda kv: -kv[1]))
        return (f"{sum(delta.values())} bad bearing frames in the last {now - since:.1f} s "
                f"({reasons})")
