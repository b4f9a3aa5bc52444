"""The fixed-rate firmware loop: bearing frame -> estimate -> controller -> supervisor ->
base driver, one cycle per period, each cycle recorded.

Timing: cycles are due on absolute deadlines ``t0 + k / rate_hz`` of the injected clock
(`firmware_py.core.clock`), so the schedule never drifts. Per cycle the loop measures the
wake-up jitter (wake time - deadline), the compute time (end - wake) and whether the
cycle overran (it ended after the next deadline). After an overrun the loop skips to
the next deadline still in the future: the grid does not slip; the skipped deadlines
are counted (``missed_deadlines``) and the overrun is logged as an event.

Deterministic stepping: `FirmwareLoop.run_cycle(now, deadline)` runs exactly one cycle
at time ``now`` (tests drive it with a `SimClock`); `FirmwareLoop.run` sleeps until each
deadline and calls it until the run is finished (done, fault or stop request).

Per cycle (see docs/runtime.md):
1. poll the bearing source (newest frame), the base driver (feedback) and the e-stop
   inputs; a stop request (SIGINT/SIGTERM) turns into hold + zero and ends the run;
2. arming: ``driver.arm(now)`` until the base is ready; then, the base commanded zero,
   ``initial_frames`` consecutive fresh frames, each with at least ``min_triplets``
   features shared with the target view, are averaged (`views.average_frames`) into the
   initial view (view 1) and the run enters bootstrap (a stale frame, one with too few
   shared features or a base no longer ready restarts the collection);
3. on every new frame: triplets (initial, current, target) -> the estimator
   (`firmware_py.core.estimator.OnlineEstimator`: tensor, then resection);
4. `Supervisor.assess` -> run / hold / fault; when running, the controller steps
   (through `Supervisor.step_controller`) and its phase drives the phase machine;
5. `Supervisor.filter` limits the command; it goes to ``driver.send_velocity`` every
   cycle after arming (zeros included: they feed the base's command watchdog);
6. the cycle is recorded (`firmware_py.runtime.records`).
Every phase change is also sent to ``driver.notify(text)`` (MAVLink: STATUSTEXT for the
ground station; a fault with ``severity=NOTIFY_SEVERITY_ERROR``; other drivers ignore it).
The controller's time ``t`` (s) starts at 0 when bootstrap begins and does not advance
while the run holds (its references of eq. 17 wait for the robot).

Counters (`FirmwareLoop.counter_totals`): the bearing source's and the base driver's
(``counter_snapshot``), the record's and the loop's own, named ``bearing.*``, ``base.*``,
``record.*``, ``loop.*``; sampled every `COUNTER_PERIOD_S` (never per cycle) into the
record (/tt1d/counters) and, final, into summary.json and `LoopResult.counters`. A hold
names what the inputs did: the bearing source's account, the bad frames of the last
`BAD_FRAME_WINDOW_S` or more by reason (`BearingSource.bad_frame_counts`, the loop's own
by `BadFrameError.reason`), the controller's `invalid_reason` for an invalid output.
A lost run record (`RunRecord.lost`, with ``stop_on_loss``) is a fault.
"""

from __future__ import annotations

import gc
import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, Field

from firmware_py.core.clock import Clock, TimeScale
from firmware_py.core.control import Controller, ControlResult
from firmware_py.core.estimator import Estimator
from firmware_py.core.frames import BadFrameError, BearingFrame
from firmware_py.core.ports import NOTIFY_SEVERITY_ERROR, BaseDriver, BaseFeedback, BearingSource
from firmware_py.core.reasons import BadFrameReason
from firmware_py.core.schema import STRICT
from firmware_py.core.tensor import TensorEstimate
from firmware_py.core.views import REFERENCE_FRAMES, average_frames, form_triplets
from firmware_py.runtime.phases import Phase, PhaseError, PhaseMachine, Transition, controller_phase
from firmware_py.runtime.records import (
    RunRecord,
    control_columns,
    estimate_columns,
    finite_or_nan,
)
from firmware_py.runtime.supervisor import Command, Supervisor

log = logging.getLogger("tt1d.loop")

COUNTER_PERIOD_S = 1.0     # loop-clock s between counter samples
BAD_FRAME_WINDOW_S = 1.0   # a hold reports the bad frames of at least the last this many s

#: hold causes of the supervisor (`Supervisor.assess`) by their start -> counter name
HOLD_KINDS = (("stale frames", "stale_frames"), ("no estimate", "no_estimate"),
              ("estimate untrustworthy", "untrustworthy"),
              ("controller output invalid", "output_invalid"), ("stop requested", "stop"))


def hold_kind(cause: str) -> str:
    """The counter name of a hold cause (``loop.holds_<kind>``)."""
    for start, kind in HOLD_KINDS:
        if cause.startswith(start):
            return kind
    head = cause.split(" ", 2)
    if len(head) > 1 and head[0].isdigit() and head[1] == "inliers":
        return "few_inliers"
    return "other"


class LoopConfig(BaseModel):
    """The fixed-rate loop.

    rate_hz:           cycle rate, Hz.
    max_frame_age:     a bearing frame older than this is stale (hold), s.
    min_triplets:      the initial view needs this many features shared with the target.
    initial_frames:    consecutive fresh frames of the still robot averaged into the
                       initial view (`views.average_frames`; 1: the first usable frame).
    spin_s:            busy-wait at the end of each sleep to cut wake-up jitter, s.
    time_scale:        simulated seconds per wall second (sim transport, or a HIL simulator
                       peer with ``transport.hil``; 1 = real time; `check_time_scale`).
    realtime_priority: SCHED_FIFO priority to request (1-99; None: normal scheduling).
    """

    model_config = STRICT

    rate_hz: float = Field(default=30.0, gt=0.0, le=1000.0)
    max_frame_age: float = Field(default=0.5, gt=0.0)
    min_triplets: int = Field(default=8, ge=5)
    initial_frames: int = Field(default=REFERENCE_FRAMES, ge=1, le=1000)
    spin_s: float = Field(default=0.002, ge=0.0, le=0.01)
    time_scale: TimeScale = 1.0
    realtime_priority: int | None = Field(default=None, ge=1, le=99)


# ----------------------------------------------------------------------------- timing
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


# ----------------------------------------------------------------------------- results
@dataclass
class CycleResult:
    """What one cycle did (times in s)."""

    t: float
    cycle: int
    phase: Phase
    command: Command | None
    sent: bool
    jitter: float
    compute: float
    overrun: bool
    estimate: TensorEstimate | None = None
    output: ControlResult | None = None
    verdict: str = "run"
    cause: str = ""


@dataclass
class LoopResult:
    """result: "done", "fault", "stopped" or "error"."""

    result: str
    final_phase: Phase
    fault: str | None
    stop_cause: str | None
    cycles: int
    overruns: int
    missed_deadlines: int
    transitions: list[Transition] = field(default_factory=list)
    timing: dict = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)   # final `counter_totals`
    bad_frames: int = 0   # rejected by the loop and by the bearing source

    @property
    def exit_code(self) -> int:
        return 0 if self.result in ("done", "stopped") else 1


# ----------------------------------------------------------------------------- the loop
class FirmwareLoop:
    """One homing run. Inject everything: config, supervisor, controller (a
    `firmware_py.core.control.Controller`), driver, bearing source, the taught target
    view, clock, estimator (a `firmware_py.core.estimator.Estimator`), an optional
    `RunRecord`, e-stop inputs (callables returning None or a cause) and an optional
    ``observer`` called with every `CycleResult` (a simulation's trace; it only reads)."""

    def __init__(self, *, config: LoopConfig, supervisor: Supervisor, controller: Controller,
                 driver: BaseDriver, source: BearingSource, target: BearingFrame, clock: Clock,
                 estimator: Estimator, record: RunRecord | None = None,
                 estops: Sequence[Callable[[], str | None]] = (),
                 observer: Callable[[CycleResult], None] | None = None):
        if not isinstance(target, BearingFrame):
            raise TypeError("target must be a firmware_py.core.frames.BearingFrame")
        if len(target) < config.min_triplets:
            raise ValueError(f"target view has {len(target)} features, fewer than "
                             f"min_triplets={config.min_triplets}")
        self.config = config
        self.period = 1.0 / config.rate_hz
        self.supervisor = supervisor
        self.controller = controller
        self.driver = driver
        self.source = source
        self.target = target
        self.clock = clock
        self.estimator = estimator
        self.record = record
        self.estops = list(estops)
        self.observer = observer
        self.phases = PhaseMachine(self._on_transition)
        self.jitter = TimingStats()
        self.compute = TimingStats()
        self.cycles = 0
        self.overruns = 0
        self.missed_deadlines = 0
        self.holds: Counter = Counter()          # by `hold_kind`
        self._loop_bad: Counter = Counter()      # frames the loop rejected, by reason
        self._loop_bad_total = 0
        self._source_bad = 0                     # the source's, as of the last sample
        self._samples: deque = deque(maxlen=8)   # (t, bad frames by reason)
        self._next_sample = -math.inf
        self._counter_failures: set[str] = set()
        self._invalid_reason: str | None = None   # the last invalid output's, its value
        self.initial: BearingFrame | None = None
        self._initial_frames: list[BearingFrame] = []   # collected for the initial view
        self.initial_restarts = 0                # collections of the initial view restarted
        self._base_ready = False                 # in arming: the base reported ready
        self.frame: BearingFrame | None = None
        self.estimate: TensorEstimate | None = None
        self.feedback: BaseFeedback | None = None
        self.stop_cause: str | None = None
        self.finished = False
        self.t_start: float | None = None
        self._manual_estop: str | None = None
        self._mission_t = 0.0
        self._mission_last: float | None = None
        self._new_frame = False
        self._output_valid = True
        self._stopped_base = False
        self._rec_prev = None  # previous recorded normalised tensor (sign continuity)

    @property
    def bad_frames(self) -> int:
        """Bad bearing frames so far: rejected by the loop, and by the source (as of the
        last counter sample)."""
        return self._loop_bad_total + self._source_bad

    # ------------------------------------------------------------------ inputs from outside
    def request_stop(self, cause: str) -> None:
        """Ask for a clean stop (e.g. from a SIGTERM handler): the next cycle sends zero
        and ends the run. Safe to call from a signal handler."""
        if self.stop_cause is None:
            self.stop_cause = str(cause)

    def trigger_estop(self, cause: str = "software e-stop") -> None:
        """Latch an e-stop (fault at the next cycle)."""
        self._manual_estop = str(cause)

    def reset(self, now: float) -> None:
        """Clear a latched fault: back to idle (call `start` to run again)."""
        self._manual_estop = None
        self.supervisor.reset()
        if self.phases.phase is Phase.FAULT:
            self.phases.go(Phase.IDLE, now, "fault reset")
        self.finished = False
        self._stopped_base = False
        self.initial = None
        self._initial_frames = []
        self.estimate = None

    # ------------------------------------------------------------------ events
    def _event(self, t: float, kind: str, message: str, **fields) -> None:
        if self.record is not None:
            try:
                self.record.event(t, kind, message, **fields)
            except Exception:  # a full disk must not stop the robot unsafely
                log.exception("cannot write the event log")

    def _on_transition(self, tr: Transition) -> None:
        self._event(tr.t, "phase", f"{tr.source} -> {tr.target}: {tr.cause}",
                    source=str(tr.source), target=str(tr.target), cause=tr.cause)
        self._notify(f"tt1d: phase {tr.target} ({tr.cause})", fault=tr.target is Phase.FAULT)

    def _hold_cause(self, now: float, cause: str) -> str:
        """The hold cause, plus the bearing source's own account when it has one that is
        not "ok" (a camera source: "black image", "unreadable camera", ...), the
        controller's reason for an invalid output, and the bad frames of the last
        `BAD_FRAME_WINDOW_S` (or more) by reason."""
        status, reason = self.source.status, self.source.reason
        if status is not None and status != "ok" and reason:
            cause = f"{cause} (source {status}: {reason})"
        if hold_kind(cause) == "output_invalid" and self._invalid_reason:
            cause = f"{cause} (controller: {self._invalid_reason})"
        note = self._bad_frame_note(now)
        return f"{cause}; {note}" if note else cause

    def _bad_frame_note(self, now: float) -> str:
        """"N bad bearing frames in the last T s (reason n, ...)" since the newest
        counter sample at least `BAD_FRAME_WINDOW_S` old, else the oldest ("" when
        there were none)."""
        current = self._bad_counts(self._source_bad_frames())
        since, before = (self.t_start if self.t_start is not None else now), {}
        for i, (t, counts) in enumerate(self._samples):
            if i == 0 or t <= now - BAD_FRAME_WINDOW_S:
                since, before = t, counts
        delta = {r: n - before.get(r, 0) for r, n in current.items() if n > before.get(r, 0)}
        if not delta:
            return ""
        reasons = ", ".join(f"{r} {n}" for r, n in sorted(delta.items(), key=lambda kv: -kv[1]))
        return (f"{sum(delta.values())} bad bearing frames in the last {now - since:.1f} s "
                f"({reasons})")

    def _source_bad_frames(self) -> dict[str, int]:
        """The source's rejected frames by reason (`BearingSource.bad_frame_counts`); {}
        (logged once) if it fails."""
        try:
            return {r.value: n for r, n in self.source.bad_frame_counts().items()}
        except Exception as exc:  # noqa: BLE001 - counters must not stop the robot
            if "bearing" not in self._counter_failures:
                self._counter_failures.add("bearing")
                log.warning("cannot read the bearing counters: %s: %s",
                            type(exc).__name__, exc)
            return {}

    def _bad_counts(self, source_counts: dict[str, int]) -> dict[str, int]:
        """Bad frames by reason so far: the source's and the loop's."""
        out = dict(source_counts)
        for reason, n in self._loop_bad.items():
            out[reason] = out.get(reason, 0) + n
        return out

    def _notify(self, text: str, fault: bool = False) -> None:
        """Tell the operator through the driver (`BaseDriver.notify`: MAVLink STATUSTEXT to
        the ground station, nothing for other drivers); never raises."""
        try:
            if fault:
                self.driver.notify(text, severity=NOTIFY_SEVERITY_ERROR)
            else:
                self.driver.notify(text)
        except Exception:  # a broken notification must not stop the robot
            log.exception("driver notify failed")

    def _fault(self, now: float, cause: str) -> None:
        self.supervisor.trip(cause)
        if self.phases.phase is not Phase.FAULT and self.phases.phase is not Phase.DONE:
            self.phases.go(Phase.FAULT, now, self.supervisor.fault or cause)

    # ------------------------------------------------------------------ start
    def start(self, now: float) -> None:
        """Open the driver and begin arming (idle -> arming); faults if it cannot open."""
        self.t_start = float(now)
        self.phases.origin = self.t_start
        self.supervisor.begin(now)
        try:
            self.driver.open()
        except Exception as exc:  # noqa: BLE001
            self._fault(now, f"driver open failed: {type(exc).__name__}: {exc}")
            self.finished = True
            return
        self.phases.go(Phase.ARMING, now, "start")

    # ------------------------------------------------------------------ one cycle
    def _poll_inputs(self, now: float) -> str | None:
        """Frame, feedback, e-stop. Returns a fault cause (driver/source broken) or None."""
        fault = None
        self._new_frame = False
        try:
            frame = self.source.poll()
            if frame is not None:
                if not isinstance(frame, BearingFrame):
                    raise BadFrameError.because(BadFrameReason.TYPE, f"bearing source "
                                                f"returned {type(frame).__name__}")
                if frame.stamp > now + self.config.max_frame_age:
                    raise BadFrameError.because(BadFrameReason.FUTURE, f"frame stamp "
                                                f"{frame.stamp:.3f} s is in the future "
                                                f"(now {now:.3f} s)")
                if self.frame is None or frame.stamp >= self.frame.stamp:
                    self.frame = frame
                    self._new_frame = True
        except BadFrameError as exc:
            self._loop_bad[exc.reason.value] += 1
            self._loop_bad_total += 1
            self._event(now, "bad_frame", str(exc))
        except Exception as exc:  # noqa: BLE001
            fault = f"bearing source failed: {type(exc).__name__}: {exc}"
        try:
            fb = self.driver.poll(now)
            self.feedback = fb if isinstance(fb, BaseFeedback) else None
        except Exception as exc:  # noqa: BLE001
            fault = fault or f"driver poll failed: {type(exc).__name__}: {exc}"
        rec = self.record
        if rec is not None and rec.lost is not None and rec.stop_on_loss:
            fault = fault or rec.lost
        return fault

    def _estop(self) -> str | None:
        if self._manual_estop:
            return self._manual_estop
        for fn in self.estops:
            try:
                cause = fn()
            except Exception as exc:  # noqa: BLE001 - a broken e-stop input is an e-stop
                return f"e-stop input failed: {type(exc).__name__}: {exc}"
            if cause:
                return str(cause)
        return None

    def _estimate(self, now: float) -> None:
        if not (self._new_frame and self.initial is not None and self.frame is not None):
            return
        tri = form_triplets(self.initial, self.frame, self.target)
        self._n_triplets = len(tri)
        if len(tri) < 5:
            self.estimate = None
            return
        try:
            self.estimate = self.estimator(tri.theta1, tri.theta2, tri.theta3)
        except Exception as exc:  # noqa: BLE001 - TensorError or worse: no estimate this frame
            self.estimate = None
            self._event(now, "estimate_failed", f"{type(exc).__name__}: {exc}",
                        triplets=len(tri))

    def run_cycle(self, now: float, deadline: float | None = None) -> CycleResult:
        """Run one cycle at loop time ``now`` (s); ``deadline`` (s) is when it was due
        (None: on time). Never raises for outside failures: they become faults."""
        if self.phases.phase is Phase.IDLE and self.t_start is None:
            self.start(now)
        jitter = 0.0 if deadline is None else max(0.0, now - deadline)
        self._n_triplets = 0
        fault = self._poll_inputs(now)
        estop = self._estop()
        if fault:
            self._fault(now, fault)
        phase = self.phases.phase
        output = None
        verdict_action, cause = "run", ""
        cmd: Command | None = None
        send = phase not in (Phase.IDLE, Phase.ARMING)

        if self.stop_cause is not None and phase is not Phase.FAULT:
            if phase not in (Phase.DONE, Phase.HOLD, Phase.IDLE):
                self.holds[hold_kind("stop requested")] += 1
                self.phases.go(Phase.HOLD, now, f"stop requested: {self.stop_cause}")
            verdict_action, cause = "stop", self.stop_cause
            cmd = self.supervisor.zero(now, f"stop requested: {self.stop_cause}")
            send = phase is not Phase.IDLE
            self.finished = True
        elif phase is Phase.ARMING:
            self._arming(now, estop)
            if self.phases.phase is Phase.FAULT:
                cmd = self.supervisor.zero(now, self.supervisor.fault or "fault")
                send = True
            elif self.phases.phase is Phase.BOOTSTRAP:
                cmd = self.supervisor.zero(now, "bootstrap starts next cycle")
                send = True
            elif self._base_ready:
                cmd = self.supervisor.zero(now, "collecting the initial view")
                send = True
        elif phase in (Phase.DONE, Phase.IDLE):
            cmd = self.supervisor.zero(now, str(phase))
        elif phase is Phase.FAULT:
            cmd = self.supervisor.zero(now, self.supervisor.fault or "fault")
        else:
            self._estimate(now)
            verdict = self.supervisor.assess(
                now, phase, frame_age=self._frame_age(now), estimate=self.estimate,
                feedback=self.feedback, estop=estop, output_valid=self._output_valid,
                resume_phase=self.phases.resume_phase)
            verdict_action, cause = verdict.action, verdict.cause
            if verdict.action == "fault":
                self._fault(now, verdict.cause)
                cmd = self.supervisor.zero(now, verdict.cause)
            elif verdict.action == "hold":
                if phase is not Phase.HOLD:
                    self.holds[hold_kind(verdict.cause)] += 1
                    self.phases.go(Phase.HOLD, now, self._hold_cause(now, verdict.cause))
                self._mission_last = None
                cmd = self.supervisor.zero(now, verdict.cause)
            else:
                if phase is Phase.HOLD:
                    resume = self.phases.resume_phase
                    self.phases.go(resume, now, "resumed: frames fresh, estimate usable")
                output, cmd = self._control(now)

        if self.phases.phase in (Phase.FAULT, Phase.DONE):
            self.finished = True
        sent = False
        if send and cmd is not None:
            sent = self._send(now, cmd)
        if self.phases.phase is Phase.FAULT and not self._stopped_base:
            self._stop_base()
        compute = max(0.0, self.clock.now() - now)
        overrun = deadline is not None and (now + compute) > deadline + self.period
        self.cycles += 1
        self.jitter.add(jitter)
        self.compute.add(compute)
        if overrun:
            self.overruns += 1
            self._event(now, "overrun", f"cycle {self.cycles - 1} took {1e3 * compute:.2f} ms "
                        f"after {1e3 * jitter:.2f} ms jitter (period {1e3 * self.period:.2f} ms)",
                        compute_ms=1e3 * compute, jitter_ms=1e3 * jitter)
        res = CycleResult(t=now, cycle=self.cycles - 1, phase=self.phases.phase, command=cmd,
                          sent=sent, jitter=jitter, compute=compute, overrun=overrun,
                          estimate=self.estimate, output=output, verdict=verdict_action,
                          cause=cause)
        self._record(res)
        if self.observer is not None:
            self.observer(res)
        if now >= self._next_sample:
            self._sample_counters(now)
        return res

    def _frame_age(self, now: float) -> float | None:
        return None if self.frame is None else max(0.0, now - self.frame.stamp)

    def _arming(self, now: float, estop: str | None) -> None:
        verdict = self.supervisor.assess(now, Phase.ARMING, frame_age=self._frame_age(now),
                                         feedback=self.feedback, estop=estop)
        if verdict.action == "fault":
            self._fault(now, verdict.cause)
            return
        fb = self.feedback
        self._base_ready = fb is not None and bool(fb.ready)
        if not self._base_ready:
            self._restart_initial(now, "base not ready")
            try:
                self.driver.arm(now)
            except Exception as exc:  # noqa: BLE001
                self._fault(now, f"driver arm failed: {type(exc).__name__}: {exc}")
            return
        collected = self._collect_initial(now)
        if collected is None:
            return
        view, n = collected
        self.initial = view
        self.estimate = None
        try:
            self.controller.reset()
            self.estimator.reset()   # a new initial view: a new run
        except Exception as exc:  # noqa: BLE001
            self._fault(now, f"controller/estimator reset failed: {type(exc).__name__}: {exc}")
            return
        self._mission_t = 0.0
        self._mission_last = None
        self._output_valid = True
        k = self.config.initial_frames
        frames = f"seq {view.seq}" if k == 1 else f"the average of {k} frames to seq {view.seq}"
        self.phases.go(Phase.BOOTSTRAP, now, f"base ready; initial view {frames} "
                       f"with {n} features shared with the target")

    def _shared(self, frame: BearingFrame) -> int:
        """Features of frame shared with the target view (0 for a malformed frame)."""
        try:
            checked = BearingFrame.create(frame.ids, frame.bearings, frame.stamp, frame.seq)
            return len(form_triplets(checked, checked, self.target))
        except (ValueError, TypeError, AttributeError):
            return 0

    def _collect_initial(self, now: float) -> tuple[BearingFrame, int] | None:
        """Add this cycle's frame to the initial view's collection; (the initial view,
        features it shares with the target) once ``initial_frames`` are in, else None.
        A stale frame, one sharing fewer than ``min_triplets`` features (a malformed one
        shares none) or an average that does restarts it."""
        age = self._frame_age(now)
        if self.frame is None or age is None or age > self.config.max_frame_age:
            self._restart_initial(now, "stale frame")
            return None
        frame = self.frame
        if not self._new_frame or (self._initial_frames and frame is self._initial_frames[-1]):
            return None
        n = self._shared(frame)
        if n < self.config.min_triplets:
            self._restart_initial(now, f"frame seq {frame.seq} shares {n} features with "
                                  f"the target (min_triplets {self.config.min_triplets})")
            return None
        self._initial_frames.append(frame)
        if len(self._initial_frames) < self.config.initial_frames:
            return None
        try:
            view = average_frames(self._initial_frames)
        except ValueError as exc:
            self._restart_initial(now, f"cannot average the frames: {exc}")
            return None
        n = self._shared(view)
        if n < self.config.min_triplets:
            self._restart_initial(now, f"their average shares {n} features with the target")
            return None
        self._initial_frames = []
        return view, n

    def _restart_initial(self, now: float, cause: str) -> None:
        """Drop the frames collected for the initial view (counted and logged when there
        were any)."""
        if not self._initial_frames:
            return
        self._event(now, "initial_view_restart", f"initial view collection restarted after "
                    f"{len(self._initial_frames)} frames: {cause}",
                    frames=len(self._initial_frames))
        self._initial_frames = []
        self.initial_restarts += 1

    def _control(self, now: float) -> tuple[ControlResult | None, Command]:
        if self._mission_last is not None:
            self._mission_t += max(0.0, now - self._mission_last)
        self._mission_last = now
        out = self.supervisor.step_controller(self.controller, self._mission_t, self.estimate)
        if out is None:  # the controller raised: the supervisor latched the fault
            self._fault(now, self.supervisor.fault or "controller exception")
            self._output_valid = False
            return None, self.supervisor.zero(now, self.supervisor.fault or "fault")
        try:
            target = controller_phase(out.phase)
            if out.done:
                target = Phase.DONE
            if target is not self.phases.phase:
                self.phases.go(target, now, self._phase_cause(out, target))
        except PhaseError as exc:
            self._fault(now, f"controller: {exc}")
            return out, self.supervisor.zero(now, str(exc))
        self._output_valid = bool(out.valid)
        if not self._output_valid:
            reason = out.invalid_reason
            self._invalid_reason = None if reason is None else reason.value
        if out.fault:
            self._fault(now, f"controller: {out.fault}")
            return out, self.supervisor.zero(now, out.fault)
        if self.phases.phase is Phase.DONE:
            return out, self.supervisor.zero(now, "done")
        return out, self.supervisor.filter(now, out)

    @staticmethod
    def _phase_cause(out: ControlResult, target: Phase) -> str:
        reason = out.diagnostics.get("reason")
        if isinstance(reason, str) and reason:
            return f"controller: {reason}"
        return f"controller entered {target}"

    def _send(self, now: float, cmd: Command) -> bool:
        try:
            self.driver.send_velocity(cmd.v, cmd.w, now)
            return True
        except Exception as exc:  # noqa: BLE001
            self._fault(now, f"driver send failed: {type(exc).__name__}: {exc}")
            self.finished = True
            return False

    def _stop_base(self) -> None:
        self._stopped_base = True
        try:
            self.driver.stop()
        except Exception:  # stop must never raise; log if it does
            log.exception("driver stop raised")

    def _record(self, res: CycleResult) -> None:
        if self.record is None:
            return
        est, out, fb, cmd = res.estimate, res.output, self.feedback, res.command
        row = {"t": res.t - (self.t_start or 0.0), "cycle": res.cycle, "phase": str(res.phase),
               "frame_seq": None if self.frame is None else self.frame.seq,
               "frame_age": self._frame_age(res.t), "n_triplets": self._n_triplets or None,
               "jitter_ms": 1e3 * res.jitter, "compute_ms": 1e3 * res.compute,
               "overrun": res.overrun}
        if est is not None:
            columns, self._rec_prev = estimate_columns(est, self._rec_prev)
            row.update(columns)
        if out is not None:
            row.update(control_columns(out.diagnostics))
        if cmd is not None:
            row.update(v_cmd=cmd.v_cmd, w_cmd=cmd.w_cmd, v=cmd.v, w=cmd.w)
        if fb is not None:
            row.update(fb_v=finite_or_nan(fb.v), fb_w=finite_or_nan(fb.w))
        try:
            self.record.cycle(row)
        except Exception:
            log.exception("cannot record the cycle")

    # ------------------------------------------------------------------ counters
    def _snapshot(self, origin: str, obj) -> dict[str, int]:
        """``obj.counter_snapshot()``; {} (logged once per origin) if it fails."""
        try:
            return obj.counter_snapshot()
        except Exception as exc:  # noqa: BLE001 - counters must not stop the robot
            if origin not in self._counter_failures:
                self._counter_failures.add(origin)
                log.warning("cannot read the %s counters: %s: %s", origin,
                            type(exc).__name__, exc)
            return {}

    def own_counters(self) -> dict[str, int]:
        """The loop's counters: cycles, overruns, missed deadlines, frames it rejected
        (``bad_frames``, ``bad_frames_<reason>``), holds (``holds``, ``holds_<kind>``),
        restarted collections of the initial view (``initial_view_restarts``)."""
        out = {"cycles": self.cycles, "overruns": self.overruns,
               "missed_deadlines": self.missed_deadlines, "bad_frames": self._loop_bad_total,
               "holds": sum(self.holds.values()),
               "initial_view_restarts": self.initial_restarts}
        out.update({f"bad_frames_{r}": n for r, n in self._loop_bad.items()})
        out.update({f"holds_{k}": n for k, n in self.holds.items()})
        return out

    def counter_totals(self) -> dict[str, int]:
        """Every counter so far, named by origin: ``bearing.*`` (the source), ``base.*``
        (the driver), ``record.*`` (the run record), ``loop.*`` (`own_counters`). Copies
        a few dicts: about once per second, not per cycle."""
        out: dict[str, int] = {}
        parts = (("bearing", self.source), ("base", self.driver), ("record", self.record))
        for origin, obj in parts:
            if obj is not None:
                out.update({f"{origin}.{k}": v for k, v in self._snapshot(origin, obj).items()})
        out.update({f"loop.{k}": v for k, v in self.own_counters().items()})
        return out

    def _sample_counters(self, now: float) -> dict[str, int]:
        """Sample the counters: the source's bad frames (`bad_frames`, hold causes) and a
        /tt1d/counters message of the record. Returns `counter_totals`."""
        self._next_sample = now + COUNTER_PERIOD_S - 1e-9
        totals = self.counter_totals()
        source = self._source_bad_frames()
        self._source_bad = sum(source.values())
        self._samples.append((now, self._bad_counts(source)))
        if self.record is not None:
            try:
                self.record.counter_sample(now - (self.t_start or 0.0), totals)
            except Exception:  # as in _record
                log.exception("cannot record the counters")
        return totals

    # ------------------------------------------------------------------ real time
    def run(self, max_cycles: int | None = None) -> LoopResult:
        """Run cycles on absolute deadlines until finished (or ``max_cycles`` more), then stop
        the base. Any exception from a cycle sends zero, stops the base and ends the run
        with result "error" (KeyboardInterrupt/SystemExit are re-raised after that)."""
        gc.collect()
        gc.freeze()
        t0 = self.clock.now()
        if self.t_start is None:
            self.start(t0)
        k = 0
        result = None
        limit = None if max_cycles is None else self.cycles + int(max_cycles)
        try:
            while not self.finished and (limit is None or self.cycles < limit):
                deadline = t0 + k * self.period
                self.clock.sleep_until(deadline)
                res = self.run_cycle(self.clock.now(), deadline)
                end = self.clock.now()
                nxt = k + 1
                if end > t0 + nxt * self.period:
                    if not res.overrun:  # late only after its compute was measured
                        self.overruns += 1
                    nxt = int(math.ceil((end - t0) / self.period - 1e-9))
                    nxt = max(nxt, k + 1)
                    self.missed_deadlines += nxt - (k + 1)
                k = nxt
        except BaseException as exc:
            now = self.clock.now()
            log.exception("loop failed")
            self._emergency_zero(now)
            self.supervisor.trip(f"internal error: {type(exc).__name__}: {exc}")
            result = "error"
            if not isinstance(exc, Exception):
                self.finish(result)
                raise
        finally:
            gc.unfreeze()
        return self.finish(result)

    def _emergency_zero(self, now: float) -> None:
        try:
            self.driver.send_velocity(0.0, 0.0, now)
        except Exception:
            log.exception("emergency zero failed")
        self._stop_base()

    def finish(self, result: str | None = None) -> LoopResult:
        """Zero and stop the base (once), close the record, and summarise the run."""
        now = self.clock.now()
        if not self._stopped_base:
            if self.phases.phase not in (Phase.IDLE,):
                try:
                    self.driver.send_velocity(0.0, 0.0, now)
                except Exception:
                    log.exception("final zero failed")
            self._stop_base()
        if result is None:
            if self.phases.phase is Phase.DONE:
                result = "done"
            elif self.supervisor.fault is not None or self.phases.phase is Phase.FAULT:
                result = "fault"
            else:
                result = "stopped"
        timing = {"jitter": self.jitter.summary_ms(), "compute": self.compute.summary_ms(),
                  "overruns": self.overruns, "missed_deadlines": self.missed_deadlines,
                  "rate_hz": self.config.rate_hz}
        counters = self._sample_counters(now)
        bad_by_reason = self._samples[-1][1]
        res = LoopResult(result=result, final_phase=self.phases.phase,
                         fault=self.supervisor.fault, stop_cause=self.stop_cause,
                         cycles=self.cycles, overruns=self.overruns,
                         missed_deadlines=self.missed_deadlines,
                         transitions=list(self.phases.history), timing=timing,
                         counters=counters, bad_frames=self.bad_frames)
        if self.record is not None and not self.record.closed:
            self._event(now, "end", f"run ended: {result}", result=result)
            summary = {
                "result": result, "exit_code": res.exit_code, "final_phase": str(res.final_phase),
                "fault": res.fault, "stop_cause": res.stop_cause, "cycles": res.cycles,
                "duration_s": now - (self.t_start if self.t_start is not None else now),
                "bad_frames": self.bad_frames, "bad_frames_by_reason": bad_by_reason,
                "counters": counters, "timing": timing,
                "timing_histograms": {"jitter": self.jitter.histogram(),
                                      "compute": self.compute.histogram()},
                "transitions": [{"t": tr.t - (self.t_start or 0.0), "from": str(tr.source),
                                 "to": str(tr.target), "cause": tr.cause}
                                for tr in res.transitions],
                "ended_wall": time.time(),
            }
            try:
                self.record.close(summary)
            except Exception:
                log.exception("cannot close the run record")
            res.counters.update({f"record.{k}": v
                                 for k, v in self.record.counter_snapshot().items()})
        return res
