"""The interfaces the loop is given declare their optional members with a default: a
bearing source without a state reports None, a driver without an operator channel
ignores `notify`, estimators reset, controller outputs carry `fault`."""

from __future__ import annotations

import math

import numpy as np
from test_loop_support import FakeEstimator, QueueBearingSource, Rig, ScriptedController

from firmware_py.core.control import ControllerConfig, ControlOutput, HomingController
from firmware_py.core.estimator import MetricEstimator, OnlineEstimator
from firmware_py.core.ports import NOTIFY_SEVERITY_ERROR, BaseDriver, BaseFeedback, BearingSource
from firmware_py.core.tensor import TensorEstimate, metric_tensor
from firmware_py.runtime.phases import Phase

FULL = [(0.0, "bootstrap"), (1.0, "align"), (2.0, "position"), (3.0, "orientation")]


class Silent(BearingSource):
    def poll(self):
        return None


class Minimal(BaseDriver):
    def open(self):
        pass

    def arm(self, now):
        pass

    def send_velocity(self, v, w, now):
        pass

    def poll(self, now):
        return BaseFeedback()

    def stop(self):
        pass


class Reporting(QueueBearingSource):
    """A source that says why its images are unusable (like the camera source)."""

    def __init__(self, status, reason):
        super().__init__()
        self._status, self._reason = status, reason

    @property
    def status(self):
        return self._status

    @property
    def reason(self):
        return self._reason


def test_a_bearing_source_without_a_state_reports_none():
    src = Silent()
    assert src.status is None and src.reason is None
    src.close()                       # the default close releases nothing


def test_a_driver_without_an_operator_channel_ignores_notify():
    drv = Minimal()
    assert drv.notify("tt1d: phase align") is None
    assert drv.notify("tt1d: phase fault", severity=NOTIFY_SEVERITY_ERROR) is None
    drv.close()


def test_a_run_with_a_driver_that_does_not_override_notify_is_unaffected():
    rig = Rig(ScriptedController(FULL, done_at=4.0))
    assert type(rig.base).notify is BaseDriver.notify
    assert rig.until(Phase.DONE).phase is Phase.DONE and rig.supervisor.fault is None


def _stale_hold_cause(source) -> str:
    rig = Rig(ScriptedController(FULL))
    rig.source = rig.loop.source = source
    rig.until(Phase.POSITION)
    res = None
    for _ in range(10):
        res = rig.step(frames=False)
        if res.phase is Phase.HOLD:
            break
    assert res.phase is Phase.HOLD
    return rig.loop.phases.history[-1].cause


def test_a_hold_names_the_source_state_unless_it_is_ok_or_absent():
    cause = _stale_hold_cause(Reporting("black_image", "mean level 0.0 < 10"))
    assert cause.startswith("stale frames") and cause.endswith(
        "(source black_image: mean level 0.0 < 10)")
    assert "(source" not in _stale_hold_cause(Reporting("ok", ""))
    assert "(source" not in _stale_hold_cause(QueueBearingSource())   # status None


def test_every_estimator_resets_for_a_new_run():
    fake = FakeEstimator()
    fake.reset()
    assert fake.resets == 1
    online = OnlineEstimator()
    online.pose1 = (0.0, 0.0, 0.0)
    online.reset()
    assert online.stage == "baseline"


def test_the_metric_estimator_returns_ground_truth_and_has_nothing_to_reset():
    c1, pose = (1.0, -5.0, 0.2), [(0.5, -3.0, 0.1)]
    est = MetricEstimator(c1, lambda: pose[0])
    z = np.zeros(3)
    first = est(z, z, z)
    want = TensorEstimate.from_metric(metric_tensor(c1, pose[0]))
    np.testing.assert_array_equal(first.tensor, want.tensor)
    assert first.trustworthy and first.sign_known
    est.reset()
    pose[0] = (0.2, -1.0, 0.0)
    np.testing.assert_array_equal(est(z, z, z).tensor,
                                  TensorEstimate.from_metric(metric_tensor(c1, pose[0])).tensor)


def test_a_loop_with_the_metric_estimator_starts_a_run():
    rig = Rig(ScriptedController(FULL))
    rig.estimator = rig.loop.estimator = MetricEstimator((1.0, -5.0, 0.2),
                                                         lambda: (0.5, -3.0, 0.1))
    assert rig.until(Phase.ALIGN).phase is Phase.ALIGN and rig.supervisor.fault is None


def test_control_output_has_no_fault_by_default():
    assert ControlOutput(0.1, 0.0, "position", False, True).fault == ""


def test_only_the_bootstrap_bound_sets_a_bootstrap_fault():
    ctl = HomingController(ControllerConfig(bootstrap_max_duration=1.0))
    est = TensorEstimate.from_metric(metric_tensor((1.0, -5.0, 0.2), (1.0, -5.0, 0.2)))
    untrusted = TensorEstimate(tensor=est.tensor, inliers=np.ones(3, bool),
                               residuals_rad=np.zeros(3), trustworthy=False, degeneracy=1.0,
                               theta1=np.zeros(3), theta2=np.zeros(3), theta3=np.zeros(3))
    early = ctl.step(0.5, untrusted)
    assert early.phase == "bootstrap" and early.valid and not early.fault
    assert not ctl.step(0.6, None).fault          # invalid, but within the bounds
    late = ctl.step(1.5, untrusted)
    assert not late.valid and late.fault.startswith("bootstrap: ")
    assert (late.v, late.w) == (0.0, 0.0)
    assert math.isfinite(late.diagnostics["phase_elapsed"])
