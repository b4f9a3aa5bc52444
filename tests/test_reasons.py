"""Reasons travel typed (`firmware_py.core.reasons`): every hold cause, fault, rejected
frame and invalid controller output reaches the cycle's result, the phase transition,
the counters, the record and the summary as its enum member; the text beside it is for
people and is never parsed back."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_loop_support import Rig, ScriptedController, frame

from drivers.bearing_udp import HEADER, MAGIC, decode_frame, encode_frame
from firmware_py.core.control import ControllerConfig, ControlOutput, HomingController
from firmware_py.core.frames import BadFrameError
from firmware_py.core.ports import DriverError
from firmware_py.core.reasons import BadFrameReason, FaultReason, HoldReason, InvalidReason
from firmware_py.core.tensor import TensorEstimate, metric_tensor
from firmware_py.runtime.phases import Phase
from firmware_py.runtime.records import RunRecord, read_events
from firmware_py.runtime.supervisor import SupervisorConfig

FULL = [(0.0, "bootstrap"), (1.0, "align"), (2.0, "position"), (3.0, "orientation")]


def test_a_reason_is_its_value_as_text_and_in_json():
    for reason in (HoldReason.STALE_FRAMES, FaultReason.ESTOP, BadFrameReason.MAGIC,
                   InvalidReason.GEOMETRY):
        assert str(reason) == f"{reason}" == reason.value == reason
        assert json.dumps({"r": reason}) == json.dumps({"r": reason.value})


# --------------------------------------------------------------------------- holds
def _stale(rig):
    rig.frames = False


def _no_estimate(rig):
    rig.estimator.fail = ValueError("singular")


def _few_inliers(rig):
    rig.estimator.inliers = 6


def _untrustworthy(rig):
    rig.estimator.trustworthy = False


def _output_invalid(rig):
    rig.controller.valid = False


def _stop(rig):
    rig.loop.request_stop("SIGTERM")


@pytest.mark.parametrize("reason, cause", [
    (HoldReason.STALE_FRAMES, _stale), (HoldReason.NO_ESTIMATE, _no_estimate),
    (HoldReason.FEW_INLIERS, _few_inliers), (HoldReason.UNTRUSTWORTHY, _untrustworthy),
    (HoldReason.OUTPUT_INVALID, _output_invalid), (HoldReason.STOP, _stop)])
def test_every_hold_cause_arrives_as_its_reason(tmp_path, reason, cause):
    rec = RunRecord.create(tmp_path, {}, threaded=False, mcap=False)
    rig = Rig(ScriptedController(FULL), record=rec,
              supervisor=SupervisorConfig(estimate_timeout=0.3, min_inliers=8))
    rig.until(Phase.POSITION)
    cause(rig)
    res = rig.until(Phase.HOLD, max_cycles=30)
    assert res.reason is reason and res.verdict == ("stop" if reason is HoldReason.STOP
                                                    else "hold")
    hold = rig.loop.phases.history[-1]
    assert hold.target is Phase.HOLD and hold.reason is reason
    own = rig.loop.own_counters()
    assert own["holds"] == own[f"holds_{reason.value}"] == 1
    rig.loop.finish()
    holds = [e for e in read_events(rec.path) if e["kind"] == "phase" and e["target"] == "hold"]
    assert [e["reason"] for e in holds] == [reason.value]


def test_holding_the_supervisor_says_why_it_does_not_resume_yet():
    rig = Rig(ScriptedController(FULL))
    rig.until(Phase.POSITION)
    rig.frames = False
    assert rig.until(Phase.HOLD, max_cycles=10).reason is HoldReason.STALE_FRAMES
    res = rig.step()
    assert res.phase is Phase.HOLD and res.reason is HoldReason.RECOVERING
    assert res.cause == "waiting for fresh frames and a usable estimate"
    assert rig.loop.own_counters()["holds"] == 1        # a hold counts once, when entered


def test_the_invalid_output_s_reason_comes_from_its_field_not_its_diagnostics():
    class Invalid(ScriptedController):
        def step(self, t, est):
            out = super().step(t, est)
            if out.valid:
                return out
            return ControlOutput(v=0.0, w=0.0, phase=out.phase, done=False, valid=False,
                                 diagnostics={"invalid_geometry": 1.0},
                                 invalid_reason=InvalidReason.NONFINITE_TENSOR)

    rig = Rig(Invalid(FULL))
    rig.until(Phase.ALIGN)
    rig.controller.valid = False
    rig.until(Phase.HOLD)
    assert rig.loop.phases.history[-1].cause.endswith("(controller: nonfinite_tensor)")


# --------------------------------------------------------------------------- faults
class _TimingOut(ScriptedController):
    def step(self, t, est):
        out = super().step(t, est)
        if t > 0.5:
            out.valid, out.fault = False, "bootstrap: no trustworthy estimate after 0.6 s"
        return out


def _running(**kw) -> Rig:
    rig = Rig(ScriptedController(FULL), **kw)
    rig.until(Phase.POSITION)
    return rig


def _estop():
    rig = _running()
    rig.loop.trigger_estop("SIGUSR1")
    return rig


def _send_fails():
    rig = _running()
    rig.base.fail_on["send_velocity"] = DriverError("bus off")
    return rig


def _base_error():
    rig = _running()
    rig.base.error = "axis 0: MOTOR_FAILED"
    return rig


def _hold_too_long():
    rig = _running(supervisor=SupervisorConfig(max_hold_time=1.0))
    rig.frames = False
    return rig


@pytest.mark.parametrize("reason, make", [
    (FaultReason.ESTOP, _estop), (FaultReason.DRIVER_FAILED, _send_fails),
    (FaultReason.BASE_ERROR, _base_error), (FaultReason.HOLD_TOO_LONG, _hold_too_long),
    (FaultReason.CONTROLLER_EXCEPTION, lambda: Rig(ScriptedController(FULL, raise_at=1.5))),
    (FaultReason.CONTROLLER_PHASE,
     lambda: Rig(ScriptedController([(0.0, "position"), (0.5, "bootstrap")]))),
    (FaultReason.CONTROLLER_FAULT, lambda: Rig(_TimingOut([(0.0, "bootstrap")]))),
    (FaultReason.ARM_TIMEOUT, lambda: Rig(ScriptedController(FULL), arm_polls=10**6,
                                          supervisor=SupervisorConfig(arm_timeout=1.0)))])
def test_every_fault_arrives_as_its_reason_in_the_result_and_the_summary(tmp_path, reason, make):
    rig = make()
    rig.loop.record = rec = RunRecord.create(tmp_path, {}, threaded=False, mcap=False)
    rig.until(Phase.FAULT, max_cycles=60)
    assert rig.supervisor.fault_reason is reason and rig.supervisor.fault
    assert rig.loop.phases.history[-1].reason is reason
    result = rig.loop.finish()
    assert result.fault_reason is reason and result.fault == rig.supervisor.fault
    summary = json.loads((rec.path / "summary.json").read_text())
    assert summary["fault_reason"] == reason.value and summary["fault"] == result.fault


def test_an_internal_error_is_its_own_reason():
    rig = _running()
    rig.loop._record = None   # a bug: calling None raises TypeError inside run_cycle
    rig.auto_frames()
    result = rig.loop.run(max_cycles=5)
    assert result.result == "error" and result.fault_reason is FaultReason.INTERNAL_ERROR


def test_a_done_run_has_no_fault_reason(tmp_path):
    rec = RunRecord.create(tmp_path, {}, threaded=False, mcap=False)
    rig = Rig(ScriptedController(FULL, done_at=4.0), record=rec)
    rig.until(Phase.DONE)
    assert rig.loop.finish().fault_reason is None
    assert json.loads((rec.path / "summary.json").read_text())["fault_reason"] is None


# --------------------------------------------------------------------------- bad frames
def test_a_rejected_frame_is_counted_by_its_reason_whatever_its_message(tmp_path):
    rec = RunRecord.create(tmp_path, {}, threaded=False, mcap=False)
    rig = Rig(ScriptedController(FULL), record=rec)
    rig.until(Phase.POSITION)
    source = rig.source

    def poll():   # a source that lets a typed rejection through, with a misleading text
        raise BadFrameError("magic: looks like a magic error", BadFrameReason.STAMP)

    source.poll = poll
    rig.loop.run_cycle(rig.clock.now(), rig.clock.now())
    del source.poll
    rig.source.push("not a frame")
    rig.loop.run_cycle(rig.clock.now(), rig.clock.now())
    rig.source.push(frame(rig.clock.now() + 100.0, seq=999))
    rig.loop.run_cycle(rig.clock.now(), rig.clock.now())
    own = rig.loop.own_counters()
    assert own["bad_frames"] == 3 and "bad_frames_magic" not in own
    assert own["bad_frames_stamp"] == own["bad_frames_type"] == own["bad_frames_future"] == 1
    rig.loop.finish()
    summary = json.loads((rec.path / "summary.json").read_text())
    assert summary["bad_frames_by_reason"] == {"stamp": 1, "type": 1, "future": 1}


def _packet(**fields) -> bytes:
    good = encode_frame(frame(0.0, n=2, seq=1))
    values = dict(zip(("magic", "version", "flags", "n", "seq", "stamp", "age"),
                      HEADER.unpack_from(good), strict=True))
    values.update(fields)
    return HEADER.pack(*values.values()) + good[HEADER.size:]


@pytest.mark.parametrize("reason, data", [
    (BadFrameReason.SIZE, b"TT1B"), (BadFrameReason.MAGIC, _packet(magic=b"XXXX")),
    (BadFrameReason.VERSION, _packet(version=2)), (BadFrameReason.FLAGS, _packet(flags=2)),
    (BadFrameReason.STAMP, _packet(stamp=math.nan)),
    (BadFrameReason.CONTENT, HEADER.pack(MAGIC, 1, 0, 2, 1, 0.0, 0.0)
     + np.array([5, 5], "<i8").tobytes() + np.array([0.1, 0.2], "<f8").tobytes())])
def test_a_bad_datagram_carries_its_reason_typed(reason, data):
    with pytest.raises(BadFrameError) as info:
        decode_frame(data, arrival=0.0)
    assert info.value.reason is reason and str(info.value).startswith(f"{reason.value}: ")


def test_an_unauthenticated_datagram_is_an_auth_reason():
    with pytest.raises(BadFrameError) as info:
        decode_frame(encode_frame(frame(0.0, n=2)), arrival=0.0, key=b"k" * 32)
    assert info.value.reason is BadFrameReason.AUTH


# --------------------------------------------------------------------------- invalid outputs
def _untrusted() -> TensorEstimate:
    est = TensorEstimate.from_metric(metric_tensor((1.0, -5.0, 0.2), (1.0, -5.0, 0.2)))
    return TensorEstimate(tensor=est.tensor, inliers=np.ones(3, bool), residuals_rad=np.zeros(3),
                          trustworthy=False, degeneracy=1.0, theta1=np.zeros(3),
                          theta2=np.zeros(3), theta3=np.zeros(3))


def test_every_invalid_controller_output_says_why_typed_and_in_its_diagnostics():
    ctl = HomingController(ControllerConfig(bootstrap_max_duration=1.0))
    outs = {"no estimate": ctl.step(0.1, None), "time": ctl.step(math.nan, None)}
    outs["valid"] = ctl.step(0.5, _untrusted())
    outs["fault"] = ctl.step(1.5, _untrusted())
    assert outs["no estimate"].invalid_reason is InvalidReason.NO_ESTIMATE
    assert outs["time"].invalid_reason is InvalidReason.TIME
    assert outs["fault"].invalid_reason is InvalidReason.FAULT and outs["fault"].fault
    assert outs["valid"].valid and outs["valid"].invalid_reason is None
    for out in outs.values():
        keys = [k for k in out.diagnostics if k.startswith("invalid_")]
        assert keys == ([] if out.valid else [f"invalid_{out.invalid_reason.value}"])
