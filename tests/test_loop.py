"""The fixed-rate loop: phases, timing on absolute deadlines, frames, records."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_loop_support import QueueBearingSource, Rig, ScriptedController, frame

from drivers.fakes import FakeBase, SensorBearingSource
from firmware_py.core.clock import MonotonicClock, ScaledClock, SimClock
from firmware_py.runtime.loop import FirmwareLoop, LoopConfig, TimingStats
from firmware_py.runtime.phases import Phase, PhaseError, PhaseMachine, controller_phase
from firmware_py.runtime.records import RunRecord, read_events, read_telemetry
from firmware_py.runtime.supervisor import Supervisor

FULL = [(0.0, "bootstrap"), (1.0, "align"), (2.0, "position"), (3.0, "orientation")]


def test_every_phase_transition_of_a_run_is_logged_with_its_cause(tmp_path):
    rec = RunRecord.create(tmp_path, {"test": 1}, threaded=False)
    rig = Rig(ScriptedController(FULL, done_at=4.0), record=rec)
    rig.until(Phase.DONE)
    path = [(str(t.source), str(t.target)) for t in rig.loop.phases.history]
    assert path == [("idle", "arming"), ("arming", "bootstrap"), ("bootstrap", "align"),
                    ("align", "position"), ("position", "orientation"),
                    ("orientation", "done")]
    assert all(t.cause for t in rig.loop.phases.history)
    assert "initial view" in rig.loop.phases.history[1].cause
    res = rig.loop.finish()
    assert res.result == "done" and res.exit_code == 0
    events = [e for e in read_events(rec.path) if e["kind"] == "phase"]
    assert [(e["source"], e["target"]) for e in events] == path
    summary = json.loads((rec.path / "summary.json").read_text())
    assert summary["result"] == "done" and summary["final_phase"] == "done"
    assert [t["to"] for t in summary["transitions"]][-1] == "done"
    # done: zero sent and the base stopped
    assert rig.base.commands[-1][1:] == (0.0, 0.0) and rig.base.stops == 1


def test_paper_strategy_skips_align_and_bootstrap():
    rig = Rig(ScriptedController([(0.0, "position"), (1.0, "orientation")], done_at=2.0))
    rig.until(Phase.DONE)
    assert [str(t.target) for t in rig.loop.phases.history] == [
        "arming", "bootstrap", "position", "orientation", "done"]


def test_controller_going_back_a_phase_is_a_fault():
    rig = Rig(ScriptedController([(0.0, "position"), (0.5, "bootstrap")]))
    res = rig.until(Phase.FAULT)
    assert "not allowed" in rig.supervisor.fault
    assert res.command.v == 0.0 and rig.base.commands[-1][1:] == (0.0, 0.0)


def test_unknown_controller_phase_is_a_fault():
    rig = Rig(ScriptedController([(0.0, "dancing")]))
    rig.until(Phase.FAULT)
    assert "unknown phase" in rig.supervisor.fault


def test_hold_resumes_the_interrupted_phase_and_pauses_controller_time():
    rig = Rig(ScriptedController(FULL))
    rig.until(Phase.POSITION)
    t_before = rig.controller.calls[-1][0]
    for _ in range(10):                       # 1 s without frames: stale -> hold
        res = rig.step(frames=False)
    assert res.phase is Phase.HOLD and "stale" in rig.loop.phases.history[-1].cause
    n_calls = len(rig.controller.calls)
    for _ in range(20):
        res = rig.step(frames=False)
    assert len(rig.controller.calls) == n_calls  # not stepped while holding
    res = rig.until(Phase.POSITION, max_cycles=20)
    assert rig.loop.phases.history[-1].source is Phase.HOLD
    assert "resumed" in rig.loop.phases.history[-1].cause
    # controller time: advanced by the running cycles only (the hold does not count)
    t_after = rig.controller.calls[-1][0]
    # 3 cycles ran after t_before (frame ages 0.1, 0.2, 0.3 s <= 0.35 s); the hold and the
    # resume cycle itself add nothing
    running_cycles = 3
    assert t_after - t_before == pytest.approx(running_cycles * rig.period, abs=1e-9)


def test_fault_latches_and_reset_returns_to_idle_then_runs_again():
    rig = Rig(ScriptedController(FULL))
    rig.until(Phase.POSITION)
    rig.base.error = "axis error 0x40"
    res = rig.step()
    assert res.phase is Phase.FAULT
    rig.base.error = None
    for _ in range(5):
        assert rig.step().phase is Phase.FAULT   # latched
    rig.loop.reset(rig.clock.now())
    assert rig.loop.phases.phase is Phase.IDLE and rig.supervisor.fault is None
    rig.loop.start(rig.clock.now())
    rig.until(Phase.BOOTSTRAP)
    assert rig.controller.resets == 2
    assert rig.estimator.resets == 2      # the estimator forgets the last run's view 1


def test_initial_view_is_the_first_usable_frame_after_the_base_is_ready():
    rig = Rig(ScriptedController(FULL), arm_polls=3)
    src = rig.source
    # before arming completes, frames do not become the initial view
    rig.frames = False
    src.push(frame(rig.clock.now(), seq=1, offset=0.3))
    rig.step()
    assert rig.loop.phases.phase is Phase.ARMING and rig.loop.initial is None
    # frames with too few features shared with the target are not usable
    for i in range(4):
        src.push(frame(rig.clock.now(), n=5, seq=10 + i))
        rig.step()
    assert rig.loop.phases.phase is Phase.ARMING
    src.push(frame(rig.clock.now(), seq=42))
    rig.step()
    assert rig.loop.phases.phase is Phase.BOOTSTRAP and rig.loop.initial.seq == 42


def test_arming_timeout_is_a_fault_with_zero_sent():
    from firmware_py.runtime.supervisor import SupervisorConfig
    rig = Rig(ScriptedController(FULL), arm_polls=10**6,
              supervisor=SupervisorConfig(arm_timeout=1.0))
    res = rig.until(Phase.FAULT, max_cycles=30)
    assert "arm_timeout" in rig.supervisor.fault
    assert res.sent and rig.base.commands[-1][1:] == (0.0, 0.0) and rig.base.stops == 1


def test_loop_takes_the_newest_frame_and_estimates_once_per_new_frame():
    rig = Rig(ScriptedController(FULL))
    rig.until(Phase.BOOTSTRAP)
    calls = rig.estimator.calls
    now = rig.clock.now()
    rig.source.push(frame(now - 0.05, seq=100))
    rig.source.push(frame(now, seq=101))
    rig.loop.run_cycle(now, now)
    assert rig.loop.frame.seq == 101 and rig.estimator.calls == calls + 1
    rig.clock.advance(rig.period)
    rig.loop.run_cycle(rig.clock.now(), rig.clock.now())   # no new frame: no new estimate
    assert rig.estimator.calls == calls + 1


def test_garbage_frames_are_counted_not_fatal():
    rig = Rig(ScriptedController(FULL))
    rig.until(Phase.BOOTSTRAP)
    for junk in ("not a frame", 42):
        rig.source.push(junk)
        rig.loop.run_cycle(rig.clock.now(), rig.clock.now())
        rig.clock.advance(rig.period)
    rig.source.push(frame(rig.clock.now() + 100.0, seq=7))   # stamped in the future
    rig.loop.run_cycle(rig.clock.now(), rig.clock.now())
    assert rig.loop.bad_frames == 3 and rig.supervisor.fault is None


def test_estimator_exception_means_no_estimate_then_hold():
    rig = Rig(ScriptedController(FULL))
    rig.until(Phase.ALIGN)
    rig.estimator.fail = ValueError("singular")
    res = rig.until(Phase.HOLD, max_cycles=30)
    assert "no estimate" in rig.loop.phases.history[-1].cause
    assert res.command.v == 0.0 and rig.base.commands[-1][1:] == (0.0, 0.0)


def test_bootstrap_timeout_from_the_controller_is_a_fault():
    class TimingOut(ScriptedController):
        def step(self, t, est):
            out = super().step(t, est)
            if t > 0.5:
                out.valid = False
                out.fault = "bootstrap: no trustworthy estimate after 0.6 s"
            return out

    rig = Rig(TimingOut([(0.0, "bootstrap")]))
    res = rig.until(Phase.FAULT, max_cycles=40)
    assert "bootstrap" in rig.supervisor.fault and res.command.v == 0.0


# --------------------------------------------------------------------------- timing
def test_run_keeps_absolute_deadlines_and_counts_overruns():
    clock = SimClock(0.0)
    ctl = ScriptedController(FULL, clock=clock, slow=(0.5, 0.25))  # one 250 ms cycle at 10 Hz
    rig = Rig(ctl)
    rig.clock = clock
    loop = rig.loop
    loop.clock = clock
    wakes = []
    orig = loop.run_cycle

    def cycle(now, deadline):
        wakes.append((now, deadline))
        rig.source.push(frame(now, seq=len(wakes)))
        return orig(now, deadline)

    loop.run_cycle = cycle
    res = loop.run(max_cycles=40)
    period = 0.1
    # every wake-up is exactly on the grid t0 + k * period (no drift, no slip)
    ks = [round(now / period, 9) for now, _ in wakes]
    assert all(abs(k - round(k)) < 1e-6 for k in ks)
    assert all(now == dl for now, dl in wakes)
    assert res.overruns == 1 and res.missed_deadlines == 2
    gaps = np.diff([now for now, _ in wakes])
    assert sorted(set(np.round(gaps, 9))) == [0.1, 0.3]
    assert loop.compute.max == pytest.approx(0.25)


def test_jitter_is_wake_time_minus_deadline():
    rig = Rig(ScriptedController(FULL))
    now = rig.clock.now()
    res = rig.loop.run_cycle(now + 0.004, now)
    assert res.jitter == pytest.approx(0.004) and not res.overrun
    res = rig.loop.run_cycle(now + 0.2, now + 0.05)
    assert res.overrun            # woke after the next deadline
    assert rig.loop.overruns == 1


def test_timing_stats_quantiles():
    st = TimingStats(span=0.01)
    for x in np.linspace(0.0, 0.002, 1001):
        st.add(x)
    st.add(0.5)  # beyond the span: kept exactly
    assert st.quantile(0.5) == pytest.approx(0.001, abs=2e-6)
    assert st.quantile(1.0) == pytest.approx(0.5)
    assert st.max == 0.5 and st.count == 1002
    assert math.isnan(TimingStats().quantile(0.5))


def test_clocks():
    c = SimClock(1.0)
    c.sleep_until(3.0)
    c.sleep_until(2.0)           # never backwards
    assert c.now() == 3.0
    with pytest.raises(ValueError):
        c.advance(-1.0)
    with pytest.raises(ValueError):
        ScaledClock(0.0)
    with pytest.raises(ValueError):
        MonotonicClock(spin_s=-1)
    real = MonotonicClock()
    d = real.now() + 0.002
    real.sleep_until(d)
    assert real.now() >= d
    fast = ScaledClock(50.0)
    t = fast.now()
    fast.sleep_until(t + 0.5)     # 10 ms of wall time
    assert fast.now() >= t + 0.5


def test_phase_machine_rejects_illegal_transitions():
    pm = PhaseMachine()
    with pytest.raises(PhaseError):
        pm.go(Phase.POSITION, 0.0, "skip arming")
    pm.go(Phase.ARMING, 0.0, "start")
    pm.go(Phase.FAULT, 1.0, "x")
    with pytest.raises(PhaseError):
        pm.go(Phase.BOOTSTRAP, 2.0, "after a fault")
    assert controller_phase("align") is Phase.ALIGN
    for bad in ("hold", "fault", "idle", None, "x"):
        with pytest.raises(PhaseError):
            controller_phase(bad)


# --------------------------------------------------------------------------- records
def test_run_record_telemetry_rows_and_torn_last_line(tmp_path):
    rec = RunRecord.create(tmp_path, {"a": 1}, flush_interval=0.5)  # threaded writer
    rig = Rig(ScriptedController(FULL), record=rec)
    for _ in range(25):
        rig.step()
    rec.flush()
    cols = read_telemetry(rec.path)
    assert len(cols["t"]) == 25
    assert cols["phase"][0] == "arming" and "position" in cols["phase"]
    assert cols["v"][-1] == pytest.approx(0.1) and cols["y1"][-1] == 0.5
    assert np.isfinite(cols["T111"][-1])
    rig.loop.finish()
    # a crash while writing leaves a torn last line: it is dropped on reading
    with open(rec.path / "telemetry.csv", "a") as fh:
        fh.write("3.3,99,posi")
    assert len(read_telemetry(rec.path)["t"]) == 25
    assert (rec.path / "config.yaml").read_text().startswith("a: 1")


def test_summary_says_running_until_the_end(tmp_path):
    rec = RunRecord.create(tmp_path, {}, threaded=False)
    assert json.loads((rec.path / "summary.json").read_text()) == {"result": "running"}
    rec.close({"result": "stopped", "x": float("nan")})
    assert json.loads((rec.path / "summary.json").read_text()) == {"result": "stopped",
                                                                    "x": None}


def test_loop_rejects_a_bad_target_view():
    with pytest.raises(TypeError):
        FirmwareLoop(config=LoopConfig(), supervisor=Supervisor(), controller=None,
                     driver=FakeBase(), source=QueueBearingSource(), target="view",
                     clock=SimClock(), estimator=None)
    with pytest.raises(ValueError):
        FirmwareLoop(config=LoopConfig(), supervisor=Supervisor(), controller=None,
                     driver=FakeBase(), source=QueueBearingSource(), target=frame(0.0, n=3),
                     clock=SimClock(), estimator=None)


def test_sensor_source_rate_and_latency():
    class Sensor:
        def measure(self, pose, stamp):
            return frame(stamp)

    clock = SimClock(0.0)
    src = SensorBearingSource(Sensor(), lambda: (0.0, 0.0, 0.0), clock, rate_hz=8.0,
                              latency=0.0625)   # binary-exact times
    got = []
    for _ in range(40):
        f = src.poll()
        if f is not None:
            got.append((clock.now(), f.stamp))
        clock.advance(0.03125)
    assert len(got) == 10
    assert all(now - stamp == 0.0625 for now, stamp in got)
    assert [s for _, s in got] == [0.125 * k for k in range(10)]
    with pytest.raises(ValueError):
        SensorBearingSource(Sensor(), lambda: (0, 0, 0), clock, rate_hz=0.0)


def test_only_real_time_clocks_freeze_the_garbage_collector(monkeypatch):
    """A run on virtual time skips the collector's full pass and freeze (no deadline to
    miss; they cost tens of ms per simulated run); real-time clocks keep them."""
    import gc

    from firmware_py.core.clock import MonotonicClock, ScaledClock, SimClock
    from firmware_py.runtime.timing import run_on_deadlines

    assert SimClock.realtime is False
    assert MonotonicClock.realtime is True and ScaledClock.realtime is True
    calls = []
    monkeypatch.setattr(gc, "freeze", lambda: calls.append("freeze"))
    monkeypatch.setattr(gc, "unfreeze", lambda: calls.append("unfreeze"))
    monkeypatch.setattr(gc, "collect", lambda *a: calls.append("collect") or 0)
    for clock, want in ((SimClock(), []), (MonotonicClock(), ["collect", "freeze", "unfreeze"])):
        calls.clear()
        cycles = iter(range(3))
        run_on_deadlines(clock, clock.now(), 1e-4, lambda now, deadline: False,
                         lambda cycles=cycles: next(cycles, None) is not None,
                         lambda counted, missed: None)
        assert calls == want
