"""Safety supervisor: the only path from the controller to the base driver.

Per cycle the loop asks the supervisor, once each, in this order:

1. `assess`: given the inputs of the cycle (frame age, estimate, base feedback,
   e-stop, elapsed time) should the robot run, hold (zero command, resumable) or fault
   (zero command, latched until `reset`)? The `Verdict` carries a typed reason
   (`HoldReason`, `FaultReason`) beside its text.
2. `step_controller` (when running): call the controller; any exception becomes a
   latched fault and a zero command, it never propagates.
3. `command`: the command actually sent: zero when the loop stops the robot (hold,
   fault, stop, arming, done), else `filter`: zero when the output is invalid or not
   finite, else clamped to the velocity limits and scaled (keeping the curvature) so
   that no wheel exceeds ``max_wheel_speed``, then rate-limited by the acceleration
   limits (ros2 diff_drive_controller names: ``linear.x.max_velocity``,
   ``linear.x.max_acceleration``, ``angular.z.*``); the acceleration limit comes last so
   that it holds on every cycle.

Faults the loop detects itself (a driver or the bearing source raising, a lost record,
a controller phase going back) are latched with `trip` and a `FaultReason`.

Safety stops (hold, fault, invalid output) are an immediate zero: they bypass the
acceleration limit on purpose (the base's own deceleration applies), so that a zero
command is on its way within the cycle that detected the problem.

Triggers and what they do (times in s, loop clock; reason: the `FaultReason` or
`HoldReason` member):

========================  =====  ======================  =================================
trigger                   kind   reason                  condition
========================  =====  ======================  =================================
e-stop input              fault  ESTOP                   any e-stop input active (or failing)
base error                fault  BASE_ERROR              ``BaseFeedback.error`` set (ignored
                                                         while arming: arming clears errors)
missing feedback          fault  NO_FEEDBACK,            ``now - BaseFeedback.last_rx >
                                 FEEDBACK_LOST           feedback_timeout`` (after arming)
base no longer ready      fault  BASE_NOT_READY          ``BaseFeedback.ready`` false
driver exception          fault  DRIVER_FAILED           the driver raised (the loop trips)
controller exception      fault  CONTROLLER_EXCEPTION    the controller raised
max run time              fault  MAX_RUN_TIME            ``now - start > max_run_time``
arming timeout            fault  ARM_TIMEOUT             base not ready ``arm_timeout``
                                                         after start
hold too long             fault  HOLD_TOO_LONG           hold lasted > ``max_hold_time``
stale frames              hold   STALE_FRAMES            newest frame older than
                                                         ``max_frame_age``
bad estimate              hold   NO_ESTIMATE,            no estimate, fewer than
                                 FEW_INLIERS,            ``min_inliers`` inliers,
                                 UNTRUSTWORTHY,          untrustworthy (outside bootstrap)
                                 OUTPUT_INVALID          or an invalid controller output,
                                                         for longer than ``estimate_timeout``
========================  =====  ======================  =================================

A hold ends (the run resumes) on a usable estimate once, for ``hold_recovery_time``
since a first usable estimate, frames stayed fresh and no unusable stretch lasted longer
than ``estimate_timeout``: the measure that starts a hold also ends it (an estimator
that fails one frame in two runs; one that fails a second on end holds).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

from firmware_py.core.control import Controller, ControlResult
from firmware_py.core.kinematics import clamp, slew, wheel_speeds
from firmware_py.core.ports import BaseFeedback
from firmware_py.core.reasons import FaultReason, HoldReason
from firmware_py.core.robot import RobotConfig
from firmware_py.core.tensor import TensorEstimate
from firmware_py.runtime.config import SupervisorConfig
from firmware_py.runtime.phases import Phase

log = logging.getLogger("tt1d.supervisor")


# ----------------------------------------------------------------------------- config
# ----------------------------------------------------------------------------- verdicts
@dataclass(frozen=True)
class Verdict:
    """action: "run", "hold" or "fault" (the loop adds "stop"); cause: why, for a person
    (empty when running); reason: why, typed (None when running)."""

    action: Literal["run", "hold", "fault", "stop"]
    cause: str = ""
    reason: HoldReason | FaultReason | None = None


RUN = Verdict("run")


@dataclass(frozen=True)
class Command:
    """What goes to the driver: (v m/s, w rad/s) as limited, and what was asked."""

    v: float
    w: float
    v_cmd: float
    w_cmd: float
    limited: bool
    zero_cause: str = ""


def unusable_estimate(estimate: TensorEstimate | None, phase: Phase,
                      min_inliers: int) -> tuple[HoldReason, str] | None:
    """(reason, text) when the estimate is not usable, None when it is. In bootstrap an
    untrustworthy estimate is expected (no baseline yet), so only its presence and
    inlier count matter there. An estimate without triplets (a metric one) has no
    inlier count to judge."""
    if estimate is None:
        return HoldReason.NO_ESTIMATE, "no estimate"
    n = estimate.n_inliers
    if estimate.inliers.size and n < min_inliers:
        return HoldReason.FEW_INLIERS, f"{n} inliers < {min_inliers}"
    if not estimate.trustworthy and phase is not Phase.BOOTSTRAP:
        return HoldReason.UNTRUSTWORTHY, "estimate untrustworthy"
    return None


class Supervisor:
    """See the module docstring. ``max_frame_age`` (s) comes from the loop section."""

    def __init__(self, robot: RobotConfig | None = None, config: SupervisorConfig | None = None,
                 max_frame_age: float = 0.5):
        self.robot = robot or RobotConfig()
        self.config = config or SupervisorConfig()
        if not (math.isfinite(max_frame_age) and max_frame_age > 0):
            raise ValueError(f"max_frame_age must be > 0 s, got {max_frame_age!r}")
        self.max_frame_age = float(max_frame_age)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Clear a latched fault and all timers (the run starts over from idle)."""
        self.fault: str | None = None                   # the latched fault, for a person
        self.fault_reason: FaultReason | None = None    # and its reason
        self.start: float | None = None
        self._bad_since: float | None = None
        self._good_since: float | None = None
        self._hold_since: float | None = None
        self._last_t: float | None = None
        self._v = 0.0
        self._w = 0.0

    def begin(self, now: float) -> None:
        """The run starts (arming begins): run time and arming timeout count from here."""
        self.start = float(now)

    def trip(self, reason: FaultReason, cause: str) -> Verdict:
        """Latch a fault: ``reason`` and its text ``cause`` (the first fault wins)."""
        if self.fault is None:
            self.fault, self.fault_reason = str(cause), FaultReason(reason)
            log.error("fault: %s", cause)
        return self._latched()

    def _latched(self) -> Verdict:
        return Verdict("fault", self.fault or "", self.fault_reason)

    # ------------------------------------------------------------------ assess
    def assess(self, now: float, phase: Phase, *, frame_age: float | None,
               estimate: TensorEstimate | None = None,
               feedback: BaseFeedback | None = None, estop: str | None = None,
               output_valid: bool = True, resume_phase: Phase | None = None) -> Verdict:
        """Decide run / hold / fault for this cycle (see the module table)."""
        cfg = self.config
        if self.fault is not None:
            return self._latched()
        if estop:
            return self.trip(FaultReason.ESTOP, f"e-stop: {estop}")
        if phase in (Phase.IDLE, Phase.DONE):
            return RUN
        start = now if self.start is None else self.start
        if cfg.max_run_time is not None and now - start > cfg.max_run_time:
            return self.trip(FaultReason.MAX_RUN_TIME,
                             f"max run time {cfg.max_run_time:g} s exceeded")
        if phase is Phase.ARMING:
            if (feedback is None or not feedback.ready) and now - start > cfg.arm_timeout:
                why = f" (base error: {feedback.error})" if feedback and feedback.error else ""
                return self.trip(FaultReason.ARM_TIMEOUT, f"base not ready after arm_timeout "
                                                          f"{cfg.arm_timeout:g} s{why}")
            return RUN
        if feedback is None:
            return self.trip(FaultReason.NO_FEEDBACK, "no base feedback")
        if feedback.error:
            return self.trip(FaultReason.BASE_ERROR, f"base error: {feedback.error}")
        if feedback.last_rx is None or now - feedback.last_rx > cfg.feedback_timeout:
            age = "never" if feedback.last_rx is None else f"{now - feedback.last_rx:.3f} s ago"
            return self.trip(FaultReason.FEEDBACK_LOST, f"base feedback lost (last message "
                             f"{age}, feedback_timeout {cfg.feedback_timeout:g} s)")
        if not feedback.ready:
            return self.trip(FaultReason.BASE_NOT_READY, "base no longer ready")

        # hold conditions
        judged = resume_phase if phase is Phase.HOLD and resume_phase else phase
        fresh = frame_age is not None and frame_age <= self.max_frame_age
        problem = unusable_estimate(estimate, judged, cfg.min_inliers)
        if problem is None and not output_valid and phase is not Phase.HOLD:
            problem = HoldReason.OUTPUT_INVALID, "controller output invalid"
        usable = problem is None
        if usable:
            self._bad_since = None
        elif self._bad_since is None:
            self._bad_since = now
        # recovery is judged by the measure that holds: fresh frames and no unusable
        # stretch longer than estimate_timeout (shorter gaps, as while running, do not
        # restart it)
        if not fresh or (not usable and now - self._bad_since > cfg.estimate_timeout):
            self._good_since = None
        elif usable and self._good_since is None:
            self._good_since = now

        if phase is Phase.HOLD:
            if self._hold_since is None:
                self._hold_since = now
            if cfg.max_hold_time is not None and now - self._hold_since > cfg.max_hold_time:
                return self.trip(FaultReason.HOLD_TOO_LONG,
                                 f"hold lasted more than max_hold_time {cfg.max_hold_time:g} s")
            if resume_phase is None:
                return Verdict("hold", "cannot resume", HoldReason.NO_RESUME_PHASE)
            if (usable and self._good_since is not None
                    and now - self._good_since >= cfg.hold_recovery_time):
                self._hold_since = None
                return RUN
            return Verdict("hold", "waiting for fresh frames and a usable estimate",
                           HoldReason.RECOVERING)
        self._hold_since = None
        if not fresh:
            age = "no frame yet" if frame_age is None else f"newest frame {frame_age:.3f} s old"
            return Verdict("hold", f"stale frames ({age} > max_frame_age "
                                   f"{self.max_frame_age:g} s)", HoldReason.STALE_FRAMES)
        if problem is not None and now - self._bad_since > cfg.estimate_timeout:
            reason, why = problem
            return Verdict("hold", f"{why} for {now - self._bad_since:.3f} s "
                                   f"(> estimate_timeout {cfg.estimate_timeout:g} s)", reason)
        return RUN

    # ------------------------------------------------------------------ controller
    def step_controller(self, controller: Controller, t: float,
                        estimate: TensorEstimate | None) -> ControlResult | None:
        """controller.step(t, estimate), or None after latching a fault if it raised."""
        try:
            return controller.step(t, estimate)
        except Exception as exc:  # the point: nothing gets past here
            log.exception("controller raised")
            self.trip(FaultReason.CONTROLLER_EXCEPTION,
                      f"controller exception: {type(exc).__name__}: {exc}")
            return None

    # ------------------------------------------------------------------ command
    def command(self, now: float, output: ControlResult | None,
                zero_cause: str | None = None) -> Command:
        """This cycle's command: zero for ``zero_cause`` (the loop stops the robot: hold,
        fault, stop, arming, done), else the limited `filter` of ``output``."""
        if zero_cause is not None:
            return self.zero(now, zero_cause)
        return self.filter(now, output)

    def zero(self, now: float, cause: str, v_cmd: float = 0.0, w_cmd: float = 0.0) -> Command:
        """An immediate zero command; the rate limiter restarts from rest."""
        self._v = self._w = 0.0
        self._last_t = float(now)
        return Command(0.0, 0.0, v_cmd, w_cmd, limited=bool(v_cmd or w_cmd), zero_cause=cause)

    def filter(self, now: float, output: ControlResult | None) -> Command:
        """Limited command for a controller output; zero for None or anything that is
        not a `ControlResult` with numeric v, w."""
        if output is None:
            return self.zero(now, "no controller output")
        try:
            v_cmd, w_cmd, valid = float(output.v), float(output.w), bool(output.valid)
        except (TypeError, ValueError, AttributeError):
            return self.zero(now, "controller output is not numeric")
        if not valid:
            return self.zero(now, "controller output invalid",
                             *(x if math.isfinite(x) else 0.0 for x in (v_cmd, w_cmd)))
        if not (math.isfinite(v_cmd) and math.isfinite(w_cmd)):
            return self.zero(now, "controller output not finite")
        lin, ang = self.robot.linear.x, self.robot.angular.z
        v, w = clamp(v_cmd, lin.max_velocity), clamp(w_cmd, ang.max_velocity)
        if self.robot.max_wheel_speed is not None:
            r = self.robot
            left, right = wheel_speeds(v, w, r.wheel_radius, r.wheel_separation, r.gear_ratio)
            peak = max(abs(left), abs(right))
            if peak > r.max_wheel_speed:
                k = r.max_wheel_speed / peak
                v, w = v * k, w * k
        dt = 0.0 if self._last_t is None else max(0.0, now - self._last_t)
        v = slew(v, self._v, lin.max_acceleration, dt)
        w = slew(w, self._w, ang.max_acceleration, dt)
        self._v, self._w, self._last_t = v, w, float(now)
        return Command(v, w, v_cmd, w_cmd, limited=(v != v_cmd or w != w_cmd))
