"""Safety supervisor: every trigger ends with a zero command sent in the cycle that
detects it (within one cycle of the condition), limits hold on every cycle, and a
controller exception never gets past the supervisor."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_loop_support import Rig, ScriptedController, estimate

from firmware_py.core.control import ControlOutput
from firmware_py.core.kinematics import wheel_speeds
from firmware_py.core.ports import BaseFeedback, DriverError
from firmware_py.core.robot import AngularLimits, AxisLimits, LinearLimits, RobotConfig
from firmware_py.runtime.phases import Phase
from firmware_py.runtime.supervisor import Supervisor, SupervisorConfig

FULL = [(0.0, "bootstrap"), (1.0, "align"), (2.0, "position"), (3.0, "orientation")]


def running_rig(**kw) -> Rig:
    rig = Rig(ScriptedController(FULL), **kw)
    rig.until(Phase.POSITION)
    assert rig.base.commands[-1][1:] != (0.0, 0.0)   # moving before the trigger
    return rig


def assert_zero_now(rig: Rig, res) -> None:
    """The cycle `res` sent a zero command to the base at its own time."""
    assert res.sent and res.command.v == 0.0 and res.command.w == 0.0
    assert rig.base.commands[-1] == (res.t, 0.0, 0.0)


# --------------------------------------------------------------------------- triggers
def test_stale_frames_hold_with_zero_in_the_detecting_cycle():
    rig = running_rig()
    last = rig.loop.frame.stamp
    while True:
        res = rig.step(frames=False)
        if res.t - last > rig.supervisor.max_frame_age:
            break
        assert res.phase is Phase.POSITION and res.command.v != 0.0
    assert res.phase is Phase.HOLD and "stale frames" in res.cause
    assert_zero_now(rig, res)


@pytest.mark.parametrize("what", ["inliers", "untrustworthy"])
def test_bad_estimate_for_longer_than_the_timeout_holds(what):
    rig = running_rig(supervisor=SupervisorConfig(estimate_timeout=0.3, min_inliers=8))
    if what == "inliers":
        rig.estimator.inliers = 6
    else:
        rig.estimator.trustworthy = False
    t_bad = rig.clock.now()
    while True:
        res = rig.step()
        if res.t - t_bad > 0.3 + 1e-9:
            break
        assert res.phase is Phase.POSITION   # shorter than the timeout: no hold yet
    assert res.phase is Phase.HOLD
    assert ("6 inliers < 8" if what == "inliers" else "untrustworthy") in res.cause
    assert_zero_now(rig, res)
    # recovers after hold_recovery_time of good estimates
    rig.estimator.inliers, rig.estimator.trustworthy = None, True
    res = rig.until(Phase.POSITION, max_cycles=20)
    assert res.command.v != 0.0


def test_untrustworthy_estimate_is_expected_in_bootstrap():
    rig = Rig(ScriptedController([(0.0, "bootstrap")]),
              supervisor=SupervisorConfig(estimate_timeout=0.2))
    rig.estimator.trustworthy = False
    for _ in range(30):
        res = rig.step()
    assert res.phase is Phase.BOOTSTRAP and res.command.v != 0.0


def test_base_error_faults_with_zero_and_stop():
    rig = running_rig()
    rig.base.error = "axis 0: MOTOR_FAILED"
    res = rig.step()
    assert res.phase is Phase.FAULT and "MOTOR_FAILED" in rig.supervisor.fault
    assert_zero_now(rig, res)
    assert rig.base.stops == 1 and rig.loop.finished


def test_missing_feedback_faults_within_one_cycle_of_the_timeout():
    rig = running_rig(supervisor=SupervisorConfig(feedback_timeout=0.25))
    rig.base.feedback_lost = True
    t_lost = rig.clock.now() - rig.period   # the last poll that updated last_rx
    while True:
        res = rig.step()
        if res.t - t_lost > 0.25:
            break
        assert res.phase is Phase.POSITION
    assert res.phase is Phase.FAULT and "feedback lost" in rig.supervisor.fault
    assert_zero_now(rig, res)


def test_max_run_time_faults():
    rig = Rig(ScriptedController(FULL), supervisor=SupervisorConfig(max_run_time=2.5))
    start = rig.clock.now()
    while True:
        res = rig.step()
        if res.t - start > 2.5:
            break
        assert res.phase is not Phase.FAULT
    assert res.phase is Phase.FAULT and "max run time" in rig.supervisor.fault
    assert_zero_now(rig, res)


def test_estop_input_faults_and_stays_latched():
    flag = {"on": False}
    rig = running_rig(estops=[lambda: "button pressed" if flag["on"] else None])
    flag["on"] = True
    res = rig.step()
    assert res.phase is Phase.FAULT and "button pressed" in rig.supervisor.fault
    assert_zero_now(rig, res)
    flag["on"] = False
    res = rig.step()
    assert res.phase is Phase.FAULT and res.command.v == 0.0   # latched until reset


def test_broken_estop_input_is_an_estop():
    def broken():
        raise OSError("gpio gone")

    rig = Rig(ScriptedController(FULL), estops=[broken])
    res = rig.step()
    assert res.phase is Phase.FAULT and "gpio gone" in rig.supervisor.fault
    assert rig.loop.initial is None and rig.base.stops == 1


def test_software_estop_and_stop_request():
    rig = running_rig()
    rig.loop.trigger_estop("SIGUSR1 e-stop")
    res = rig.step()
    assert res.phase is Phase.FAULT and "SIGUSR1" in rig.supervisor.fault
    assert_zero_now(rig, res)

    rig = running_rig()
    rig.loop.request_stop("SIGTERM")        # what the signal handler does
    res = rig.step()
    assert res.phase is Phase.HOLD and res.verdict == "stop"
    assert_zero_now(rig, res)
    assert rig.loop.finished
    result = rig.loop.finish()
    assert result.result == "stopped" and result.exit_code == 0
    assert rig.base.stops == 1 and rig.base.commands[-1][1:] == (0.0, 0.0)


def test_controller_exception_is_contained_zero_and_fault():
    rig = Rig(ScriptedController(FULL, raise_at=2.5))
    res = rig.until(Phase.FAULT)
    assert rig.supervisor.fault == "controller exception: RuntimeError: boom"
    assert_zero_now(rig, res)
    assert rig.base.stops == 1
    result = rig.loop.finish()
    assert result.result == "fault" and result.exit_code == 1


def test_controller_exception_inside_run_does_not_propagate():
    rig = Rig(ScriptedController(FULL, raise_at=1.0))
    rig.auto_frames()
    result = rig.loop.run(max_cycles=100)
    assert result.result == "fault" and "boom" in result.fault
    assert rig.base.commands[-1][1:] == (0.0, 0.0)


def test_internal_error_in_a_cycle_sends_zero_and_ends_with_error():
    rig = Rig(ScriptedController(FULL))
    rig.until(Phase.POSITION)
    rig.loop._record = None   # a bug: calling None raises TypeError inside run_cycle
    rig.auto_frames()
    result = rig.loop.run(max_cycles=5)
    assert result.result == "error" and result.exit_code == 1
    assert "internal error" in result.fault
    assert rig.base.commands[-1][1:] == (0.0, 0.0) and rig.base.stops >= 1


@pytest.mark.parametrize("method", ["send_velocity", "poll"])
def test_driver_exception_is_a_fault(method):
    rig = running_rig()
    rig.base.fail_on[method] = DriverError("bus off")
    res = rig.step()
    assert res.phase is Phase.FAULT and "bus off" in rig.supervisor.fault
    assert rig.base.stops == 1


def test_driver_open_failure_is_a_fault():
    rig = Rig(ScriptedController(FULL))
    rig.base.fail_on["open"] = DriverError("no such device can0")
    result = rig.loop.run(max_cycles=10)
    assert result.result == "fault" and "can0" in result.fault


def test_base_error_while_arming_is_left_to_the_arming_sequence():
    rig = Rig(ScriptedController(FULL))
    rig.base.error = "watchdog expired"      # left over; arm() clears it
    rig.until(Phase.BOOTSTRAP, max_cycles=10)
    assert rig.supervisor.fault is None
    rig = Rig(ScriptedController(FULL), supervisor=SupervisorConfig(arm_timeout=1.0))
    rig.base.error, rig.base.clear_error_on_arm = "axis error 0x1", False
    rig.until(Phase.FAULT, max_cycles=20)   # an error arming cannot clear: timeout
    assert "arm_timeout" in rig.supervisor.fault and "axis error 0x1" in rig.supervisor.fault


def test_hold_lasting_too_long_faults():
    rig = running_rig(supervisor=SupervisorConfig(max_hold_time=1.0))
    res = None
    for _ in range(40):
        res = rig.step(frames=False)
        if res.phase is Phase.FAULT:
            break
    assert res.phase is Phase.FAULT and "max_hold_time" in rig.supervisor.fault
    assert_zero_now(rig, res)


# --------------------------------------------------------------------------- limits
ROBOT = RobotConfig(linear=LinearLimits(x=AxisLimits(max_velocity=0.4, max_acceleration=0.8)),
                    angular=AngularLimits(z=AxisLimits(max_velocity=1.0,
                                                       max_acceleration=2.0)))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=5, max_size=60))
def test_limits_hold_on_every_cycle(cmds):
    it = iter(cmds + [(0.0, 0.0)] * 200)
    rig = Rig(ScriptedController(FULL, command=lambda t: next(it)), robot=ROBOT)
    for _ in range(len(cmds) + 5):
        rig.step()
    sent = rig.base.commands
    for (t0, v0, w0), (t1, v1, w1) in zip(sent, sent[1:], strict=False):
        assert abs(v1) <= 0.4 + 1e-12 and abs(w1) <= 1.0 + 1e-12
        dt = t1 - t0
        assert abs(v1 - v0) <= 0.8 * dt + 1e-9
        assert abs(w1 - w0) <= 2.0 * dt + 1e-9


def test_non_finite_or_invalid_output_is_zero():
    sup = Supervisor(ROBOT)
    sup.filter(0.0, ControlOutput(0.1, 0.1, "position", False, True))
    for out in (ControlOutput(math.nan, 0.1, "position", False, True),
                ControlOutput(0.1, math.inf, "position", False, True),
                ControlOutput(0.3, 0.3, "position", False, False),
                None, object()):
        cmd = sup.filter(0.1, out)
        assert (cmd.v, cmd.w) == (0.0, 0.0) and cmd.zero_cause


def test_wheel_speed_limit_keeps_the_curvature():
    robot = RobotConfig(wheel_radius=0.1, wheel_separation=0.4, max_wheel_speed=0.5,
                        linear=LinearLimits(x=AxisLimits()), angular=AngularLimits(z=AxisLimits()))
    sup = Supervisor(robot)
    cmd = sup.filter(0.0, ControlOutput(1.0, 1.0, "position", False, True))
    left, right = wheel_speeds(cmd.v, cmd.w, 0.1, 0.4)
    assert max(abs(left), abs(right)) == pytest.approx(0.5)
    assert cmd.w / cmd.v == pytest.approx(1.0) and cmd.limited


def test_assess_unit_cases():
    sup = Supervisor(config=SupervisorConfig(feedback_timeout=0.5), max_frame_age=0.2)
    sup.begin(0.0)
    fb = BaseFeedback(ready=True, last_rx=1.0)
    est = estimate()
    assert sup.assess(1.0, Phase.POSITION, frame_age=0.1, estimate=est, feedback=fb).action \
        == "run"
    assert sup.assess(1.0, Phase.POSITION, frame_age=None, estimate=est, feedback=fb).action \
        == "hold"
    v = sup.assess(1.0, Phase.POSITION, frame_age=0.1, estimate=est,
                   feedback=BaseFeedback(ready=False, last_rx=1.0))
    assert v.action == "fault" and "no longer ready" in v.cause
    # latched: a good cycle afterwards is still a fault, until reset
    assert sup.assess(1.1, Phase.POSITION, frame_age=0.1, estimate=est,
                      feedback=fb).action == "fault"
    sup.reset()
    assert sup.fault is None
    with pytest.raises(ValueError):
        Supervisor(max_frame_age=0.0)


def test_a_hold_ends_by_the_measure_that_started_it():
    """Held on an unusable stretch longer than estimate_timeout, the run resumes after
    hold_recovery_time of usable estimates with gaps shorter than estimate_timeout (an
    estimator failing every other frame runs while it is running: it must not stay held);
    a gap longer than estimate_timeout restarts the recovery."""
    rig = running_rig(supervisor=SupervisorConfig(estimate_timeout=0.3, min_inliers=8,
                                                  hold_recovery_time=0.5))
    rig.estimator.inliers = 6
    rig.until(Phase.HOLD, max_cycles=40)
    # every other frame usable: gaps of one cycle, far under estimate_timeout
    held, resumed = 0, None
    for k in range(60):
        rig.estimator.inliers = None if k % 2 == 0 else 6
        res = rig.step()
        if res.phase is Phase.HOLD:
            held += 1
        else:
            resumed = res
            break
    assert resumed is not None and resumed.phase is Phase.POSITION
    assert rig.estimator.inliers is None                  # it resumed on a usable one
    assert 0.5 <= held * rig.loop.period <= 0.5 + 3 * rig.loop.period
    # back in hold; a gap longer than estimate_timeout inside the recovery restarts it
    rig.estimator.inliers = 6
    rig.until(Phase.HOLD, max_cycles=40)
    t0 = rig.clock.now()
    rig.estimator.inliers = None
    for _ in range(3):                                       # 0.3 s usable (10 Hz)
        assert rig.step().phase is Phase.HOLD
    rig.estimator.inliers = 6
    for _ in range(6):                                       # a 0.6 s gap
        assert rig.step().phase is Phase.HOLD
    rig.estimator.inliers = None
    res = rig.until(Phase.POSITION, max_cycles=40)
    assert res.t - t0 >= 0.3 + 0.6 + 0.5 - 1e-9             # recovery started over
