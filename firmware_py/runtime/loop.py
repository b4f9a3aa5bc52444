"""The fixed-rate firmware loop: one homing run, one cycle per period, each recorded.

Cycles are due on absolute deadlines ``t0 + k / rate_hz`` of the injected clock
(`timing.run_on_deadlines`; after an overrun the skipped deadlines are counted as
``missed_deadlines``). `run_cycle(now, deadline)` runs one cycle (tests and simulations
step it on a `SimClock`); `run` calls it on each deadline until the run is finished.

A cycle is one pass, each step once (docs/runtime.md): inputs (`inputs`) -> verdict (a
stop request, else `Supervisor.assess`) -> control (arming and the initial view,
`initial_view`; a hold; or the controller, `control_step`, whose phase drives the phase
machine) -> command (`Supervisor.command`) -> send (every cycle after arming, zeros
included: they feed the base's watchdog) -> record (row and `CycleSnapshot`,
`cycle_record`; the observer; counters, `accounting`). Holds, faults and rejected frames
carry typed reasons (`firmware_py.core.reasons`) to the counters, record and `summary`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

from firmware_py.core.clock import Clock
from firmware_py.core.control import Controller, ControlResult
from firmware_py.core.estimator import Estimator
from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import NOTIFY_SEVERITY_ERROR, BaseDriver, BaseFeedback, BearingSource
from firmware_py.core.reasons import FaultReason, HoldReason
from firmware_py.core.tensor import TensorEstimate
from firmware_py.runtime import summary
from firmware_py.runtime.accounting import Accounting
from firmware_py.runtime.config import LoopConfig
from firmware_py.runtime.control_step import ControlStep, phase_cause, target_phase
from firmware_py.runtime.cycle_record import CycleRecorder, CycleResult
from firmware_py.runtime.initial_view import InitialViewCollector
from firmware_py.runtime.inputs import Estop, Inputs, error_text
from firmware_py.runtime.phases import Phase, PhaseError, PhaseMachine, Transition
from firmware_py.runtime.records import RunRecord
from firmware_py.runtime.summary import LoopResult
from firmware_py.runtime.supervisor import RUN, Command, Supervisor, Verdict
from firmware_py.runtime.timing import TimingStats, run_on_deadlines

log = logging.getLogger("tt1d.loop")


class FirmwareLoop:
    """One homing run. Inject everything: config, supervisor, controller, driver, bearing
    source, the taught target view, clock, estimator, an optional `RunRecord`, e-stop
    inputs (callables returning None or a cause) and an optional ``observer`` called with
    every `CycleResult` (a simulation's trace; it only reads)."""

    def __init__(self, *, config: LoopConfig, supervisor: Supervisor, controller: Controller,
                 driver: BaseDriver, source: BearingSource, target: BearingFrame, clock: Clock,
                 estimator: Estimator, record: RunRecord | None = None,
                 estops: Sequence[Estop] = (),
                 observer: Callable[[CycleResult], None] | None = None):
        self.initial_view = InitialViewCollector(   # checks the target view
            target, count=config.initial_frames, min_triplets=config.min_triplets,
            max_frame_age=config.max_frame_age, on_restart=lambda t, text, n: self._event(
                t, "initial_view_restart", text, frames=n))
        self.config, self.period = config, 1.0 / config.rate_hz
        self.supervisor, self.controller, self.estimator = supervisor, controller, estimator
        self.driver, self.source, self.target = driver, source, target
        self.clock, self.record, self.observer = clock, record, observer
        self.phases = PhaseMachine(self._on_transition)
        self.inputs = Inputs(config.max_frame_age, estops)
        self.control, self.accounts, self.recorder = ControlStep(), Accounting(), CycleRecorder()
        self.jitter, self.compute = TimingStats(), TimingStats()
        self.cycles = self.overruns = self.missed_deadlines = 0
        self.initial: BearingFrame | None = None   # view 1
        self.stop_cause: str | None = None
        self.t_start: float | None = None          # loop time of the start, s
        self.finished = self._stopped_base = False

    @property
    def frame(self) -> BearingFrame | None:
        return self.inputs.frame

    @property
    def estimate(self) -> TensorEstimate | None:
        return self.inputs.estimate

    @property
    def feedback(self) -> BaseFeedback | None:
        return self.inputs.feedback

    @property
    def bad_frames(self) -> int:
        """Rejected by the loop, and by the source (as of the last counter sample)."""
        return self.accounts.bad_frames

    @property
    def initial_restarts(self) -> int:
        return self.initial_view.restarts

    def request_stop(self, cause: str) -> None:
        """Ask for a clean stop (signal-handler safe): the next cycle zeroes, ends the run."""
        if self.stop_cause is None:
            self.stop_cause = str(cause)

    def trigger_estop(self, cause: str = "software e-stop") -> None:
        """Latch an e-stop (fault at the next cycle)."""
        self.inputs.manual_estop = str(cause)

    def reset(self, now: float) -> None:
        """Clear a latched fault: back to idle (call `start` to run again)."""
        self.inputs.manual_estop = None
        self.supervisor.reset()
        if self.phases.phase is Phase.FAULT:
            self.phases.go(Phase.IDLE, now, "fault reset")
        self.finished = self._stopped_base = False
        self.initial = self.inputs.estimate = None
        self.initial_view.frames = []

    def _event(self, t: float, kind: str, message: str, **fields) -> None:
        if self.record is not None:
            try:
                self.record.event(t, kind, message, **fields)
            except Exception:  # a full disk must not stop the robot unsafely
                log.exception("cannot write the event log")

    def _on_transition(self, tr: Transition) -> None:
        """Each phase change to the record and the operator (`BaseDriver.notify`)."""
        self._event(tr.t, "phase", f"{tr.source} -> {tr.target}: {tr.cause}",
                    source=str(tr.source), target=str(tr.target), cause=tr.cause,
                    reason=None if tr.reason is None else tr.reason.value)
        error = {"severity": NOTIFY_SEVERITY_ERROR} if tr.target is Phase.FAULT else {}
        try:
            self.driver.notify(f"tt1d: phase {tr.target} ({tr.cause})", **error)
        except Exception:  # a broken notification must not stop the robot
            log.exception("driver notify failed")

    def _fault(self, now: float, reason: FaultReason | None = None, cause: str = "") -> str:
        """Latch ``reason`` (None: latched already), enter the fault phase; the fault's text."""
        if reason is not None:
            self.supervisor.trip(reason, cause)
        fault = self.supervisor.fault or "fault"
        if self.phases.phase is not Phase.FAULT and self.phases.phase is not Phase.DONE:
            self.phases.go(Phase.FAULT, now, fault, self.supervisor.fault_reason)
        return fault

    def start(self, now: float) -> None:
        """Open the driver and begin arming (idle -> arming); faults if it cannot open."""
        self.t_start = self.phases.origin = float(now)
        self.supervisor.begin(now)
        if self.record is not None:
            self.record.begin(self.t_start)
        try:
            self.driver.open()
        except Exception as exc:  # noqa: BLE001
            self._fault(now, FaultReason.DRIVER_FAILED, f"driver open failed: {error_text(exc)}")
            self.finished = True
            return
        self.phases.go(Phase.ARMING, now, "start")

    def run_cycle(self, now: float, deadline: float | None = None) -> CycleResult:
        """Run one cycle at loop time ``now`` (s); ``deadline`` (s) is when it was due
        (None: on time). Never raises for outside failures: they become faults."""
        if self.phases.phase is Phase.IDLE and self.t_start is None:
            self.start(now)
        bad, fault, estop = self.inputs.poll(now, self.source, self.driver, self.record)
        if bad is not None:   # counted, never a fault
            self.accounts.reject(bad.reason)
            self._event(now, "bad_frame", str(bad))
        if fault:
            self._fault(now, *fault)
        phase = self.phases.phase
        verdict = self._verdict(now, phase, estop)
        output, zero_cause = self._act(now, phase, verdict)
        cmd = (None if output is None and zero_cause is None
               else self.supervisor.command(now, output, zero_cause))
        if self.phases.phase in (Phase.FAULT, Phase.DONE):
            self.finished = True
        sent = cmd is not None and phase is not Phase.IDLE and self._send(now, cmd)
        if self.phases.phase is Phase.FAULT and not self._stopped_base:
            self._stop_base()
        return self._end_cycle(now, deadline, cmd, sent, output, verdict)

    def _verdict(self, now: float, phase: Phase, estop: str | None) -> Verdict:
        """A stop request; the supervisor's verdict (on this cycle's estimate) in arming,
        hold and the active phases; else run."""
        if self.stop_cause is not None and phase is not Phase.FAULT:
            return Verdict("stop", self.stop_cause, HoldReason.STOP)
        if phase in (Phase.IDLE, Phase.DONE, Phase.FAULT):
            return RUN
        inp = self.inputs
        if phase is not Phase.ARMING:
            failed = inp.update_estimate(self.initial, self.target, self.estimator)
            if failed is not None:
                self._event(now, "estimate_failed", failed, triplets=inp.n_triplets)
        return self.supervisor.assess(
            now, phase, frame_age=inp.frame_age(now), estimate=inp.estimate,
            feedback=inp.feedback, estop=estop, output_valid=self.control.output_valid,
            resume_phase=self.phases.resume_phase)

    def _act(self, now: float, phase: Phase,
             verdict: Verdict) -> tuple[ControlResult | None, str | None]:
        """The phase machine's step for ``verdict``: (the controller's output, why the
        command is zero: None to send the output); (None, None): no command."""
        if verdict.action == "stop":
            cause = f"stop requested: {self.stop_cause}"
            if phase not in (Phase.DONE, Phase.HOLD, Phase.IDLE):
                self.accounts.hold(HoldReason.STOP)
                self.phases.go(Phase.HOLD, now, cause, HoldReason.STOP)
            self.finished = True
            return None, cause
        if verdict.action == "fault" or phase is Phase.FAULT:
            return None, self._fault(now)
        if phase is Phase.ARMING:
            return None, self._arm(now)
        if phase in (Phase.DONE, Phase.IDLE):
            return None, str(phase)
        if verdict.action == "hold":
            if phase is not Phase.HOLD:
                self.accounts.hold(verdict.reason)
                self.phases.go(Phase.HOLD, now, self.accounts.hold_cause(
                    now, verdict, self.source, self.control.invalid_reason, self.t_start),
                    verdict.reason)
            self.control.pause()
            return None, verdict.cause
        if phase is Phase.HOLD:
            self.phases.go(self.phases.resume_phase, now, "resumed: frames fresh, estimate usable")
        return self._control(now)

    def _arm(self, now: float) -> str | None:
        """``driver.arm`` until the base is ready, the initial view, bootstrap: the zero's cause
        (None: no command while the base is not ready)."""
        inp = self.inputs
        if inp.feedback is None or not inp.feedback.ready:
            self.initial_view.restart(now, "base not ready")
            try:
                self.driver.arm(now)
            except Exception as exc:  # noqa: BLE001
                return self._fault(now, FaultReason.DRIVER_FAILED,
                                   f"driver arm failed: {error_text(exc)}")
            return None
        collected = self.initial_view.add(now, inp.frame, inp.frame_age(now), inp.new_frame)
        if collected is None:
            return "collecting the initial view"
        self.initial, inp.estimate = collected[0], None
        try:
            self.controller.reset()
            self.estimator.reset()   # a new initial view: a new run
        except Exception as exc:  # noqa: BLE001
            return self._fault(now, FaultReason.RESET_FAILED,
                               f"controller/estimator reset failed: {error_text(exc)}")
        self.control.restart()
        self.phases.go(Phase.BOOTSTRAP, now, f"base ready; {collected[1]}")
        return "bootstrap starts next cycle"

    def _control(self, now: float) -> tuple[ControlResult | None, str | None]:
        """The controller's step, whose phase drives the phase machine (as `_act`)."""
        out = self.control.step(now, self.supervisor, self.controller, self.inputs.estimate)
        if out is None:  # the controller raised: the supervisor latched the fault
            return None, self._fault(now)
        try:
            target = target_phase(out)
            if target is not self.phases.phase:
                self.phases.go(target, now, phase_cause(out, target))
        except PhaseError as exc:
            self._fault(now, FaultReason.CONTROLLER_PHASE, f"controller: {exc}")
            return out, str(exc)
        self.control.judge(out)
        if out.fault:
            self._fault(now, FaultReason.CONTROLLER_FAULT, f"controller: {out.fault}")
            return out, out.fault
        return out, ("done" if self.phases.phase is Phase.DONE else None)

    def _send(self, now: float, cmd: Command) -> bool:
        try:
            self.driver.send_velocity(cmd.v, cmd.w, now)
            return True
        except Exception as exc:  # noqa: BLE001
            self._fault(now, FaultReason.DRIVER_FAILED, f"driver send failed: {error_text(exc)}")
            self.finished = True
            return False

    def _stop_base(self) -> None:
        self._stopped_base = True
        try:
            self.driver.stop()
        except Exception:  # stop must never raise; log if it does
            log.exception("driver stop raised")

    def _zero_and_stop(self, now: float, what: str, zero: bool = True) -> None:
        """Send zero (unless not ``zero``), stop the base; never raises (logged)."""
        if zero:
            try:
                self.driver.send_velocity(0.0, 0.0, now)
            except Exception:
                log.exception("%s zero failed", what)
        self._stop_base()

    def _end_cycle(self, now: float, deadline: float | None, cmd: Command | None, sent: bool,
                   output: ControlResult | None, verdict: Verdict) -> CycleResult:
        """Timing, the record, the observer and (when due) the counters of the cycle."""
        jitter = 0.0 if deadline is None else max(0.0, now - deadline)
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
                          estimate=self.inputs.estimate, output=output, verdict=verdict.action,
                          cause=verdict.cause, reason=verdict.reason)
        self._record(res)
        if self.observer is not None:
            self.observer(res)
        if now >= self.accounts.next_sample:
            self._sample_counters(now)
        return res

    def _record(self, res: CycleResult) -> None:
        """The cycle's telemetry row and `CycleSnapshot` to the record (never raises)."""
        if self.record is None:
            return
        try:
            row = self.recorder.row(res, self.inputs, self.t_start)
            self.record.cycle(row, self.recorder.snapshot(
                res, self.inputs, self.source, initial=self.initial, target=self.target,
                fault=self.supervisor.fault, stop_cause=self.stop_cause,
                bad_frames=self.bad_frames, overruns=self.overruns,
                missed_deadlines=self.missed_deadlines))
        except Exception:  # a full disk must not stop the robot unsafely
            log.exception("cannot record the cycle")

    def own_counters(self) -> dict[str, int]:
        """The loop's counters (``loop.*``, `Accounting.own`)."""
        return self.accounts.own(cycles=self.cycles, overruns=self.overruns,
                                 missed_deadlines=self.missed_deadlines,
                                 initial_view_restarts=self.initial_view.restarts)

    def counter_totals(self) -> dict[str, int]:
        """Every counter so far by origin: ``bearing.*``, ``base.*``, ``record.*``,
        ``loop.*`` (`accounting`; copies a few dicts: about once per second)."""
        parts = (("bearing", self.source), ("base", self.driver), ("record", self.record))
        return self.accounts.totals(parts, self.own_counters())

    def _sample_counters(self, now: float) -> dict[str, int]:
        totals = self.counter_totals()
        self.accounts.sample(now, self.source, totals, self.record, self.t_start)
        return totals

    def run(self, max_cycles: int | None = None) -> LoopResult:
        """Cycles on absolute deadlines until finished (or ``max_cycles`` more), then `finish`.
        An exception in a cycle zeroes, stops the base: "error" (KeyboardInterrupt re-raised)."""
        t0 = self.clock.now()
        if self.t_start is None:
            self.start(t0)
        limit = None if max_cycles is None else self.cycles + int(max_cycles)
        try:
            run_on_deadlines(self.clock, t0, self.period,
                             lambda now, deadline: self.run_cycle(now, deadline).overrun,
                             lambda: not self.finished and (limit is None or self.cycles < limit),
                             self._late)
        except BaseException as exc:
            log.exception("loop failed")
            self._zero_and_stop(self.clock.now(), "emergency")
            self.supervisor.trip(FaultReason.INTERNAL_ERROR, f"internal error: {error_text(exc)}")
            result = self.finish("error")
            if not isinstance(exc, Exception):
                raise
            return result
        return self.finish()

    def _late(self, counted: bool, missed: int) -> None:
        """A cycle ended after the next deadline: an overrun (unless counted already)."""
        if not counted:
            self.overruns += 1
        self.missed_deadlines += missed

    def finish(self, result: str | None = None) -> LoopResult:
        """Zero and stop the base (once), close the record, and summarise the run."""
        now = self.clock.now()
        if not self._stopped_base:
            self._zero_and_stop(now, "final", zero=self.phases.phase is not Phase.IDLE)
        result = result or summary.run_result(self.phases.phase, self.supervisor.fault)
        timing = summary.timing_summary(self.jitter, self.compute, overruns=self.overruns,
                                        missed_deadlines=self.missed_deadlines,
                                        rate_hz=self.config.rate_hz)
        res = LoopResult(result=result, final_phase=self.phases.phase,
                         fault=self.supervisor.fault, stop_cause=self.stop_cause,
                         cycles=self.cycles, overruns=self.overruns,
                         missed_deadlines=self.missed_deadlines,
                         transitions=list(self.phases.history), timing=timing,
                         counters=self._sample_counters(now), bad_frames=self.bad_frames,
                         fault_reason=self.supervisor.fault_reason)
        if self.record is not None and not self.record.closed:
            self._event(now, "end", f"run ended: {result}", result=result)
            summary.close_record(self.record, res, summary.summary_json(
                res, origin=self.t_start, now=now, jitter=self.jitter, compute=self.compute,
                bad_frames_by_reason=self.accounts.bad_frames_by_reason()))
        return res
