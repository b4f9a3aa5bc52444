"""Counters reach the record: the bearing source's bad frames, the base driver's garbage,
the loop's own (overruns, holds by cause); once per second on /tt1d/counters, final in
summary.json and `LoopResult.counters`; a hold names the bad frames behind it."""

from __future__ import annotations

import json
import re
import struct
import time
from collections import Counter

import can
import pytest
from test_loop_support import Rig, ScriptedController, frame

from drivers.bearing_udp import BearingUdpSender, BearingUdpSource
from drivers.config import BearingUdpConfig, CanTransportConfig
from drivers.fakes import FakeBase
from drivers.odrive_can import OdriveCanDriver
from firmware_py.core.control import ControlOutput
from firmware_py.core.ports import BaseDriver, BearingSource
from firmware_py.core.reasons import InvalidReason
from firmware_py.core.robot import RobotConfig
from firmware_py.runtime.mcap_read import read_mcap
from firmware_py.runtime.phases import Phase
from firmware_py.runtime.records import RunRecord

FULL = [(0.0, "bootstrap"), (1.0, "align"), (2.0, "position"), (3.0, "orientation")]
JUNK = b"JUNK" + bytes(40)   # 44 bytes: a header's length, not a bearing frame
WAIT_S = 5.0


class UdpRig:
    """`Rig` (SimClock, fake base, scripted controller) reading a real `BearingUdpSource`
    on 127.0.0.1, fed by a `BearingUdpSender`; ``record``: a threaded `RunRecord`."""

    def __init__(self, record=None):
        self.rig = Rig(ScriptedController(FULL), record=record)
        self.source = BearingUdpSource(BearingUdpConfig(host="127.0.0.1", port=0),
                                       clock=self.rig.clock.now)
        self.rig.loop.source = self.source
        self.sender = BearingUdpSender("127.0.0.1", self.source.port)
        self.seq = 0
        self.junk = 0

    def step(self, good: bool = True, junk: int = 0):
        rig = self.rig
        now = rig.clock.now()
        if good:
            self.seq += 1
            assert self.sender.send(frame(now, seq=self.seq))
        for _ in range(junk):
            assert self.sender.send_bytes(JUNK)
        self.junk += junk
        res = rig.loop.run_cycle(now, now)
        rig.clock.advance(rig.period)
        return res

    def until(self, phase, limit=100):
        for _ in range(limit):
            if self.step().phase is phase:
                return
        raise AssertionError(f"never reached {phase}")

    def close(self):
        self.sender.close()
        self.source.close()


@pytest.fixture
def udp(tmp_path):
    rig = UdpRig(RunRecord.create(tmp_path, {}, flush_interval=0.1))
    yield rig
    rig.close()


def test_bad_bearing_datagrams_are_counted_into_summary_and_telemetry_and_name_the_hold(udp):
    udp.until(Phase.ALIGN)
    for _ in range(2):                                   # a little garbage beside good frames
        assert udp.step(junk=4).phase is Phase.ALIGN
    for _ in range(10):                                  # then garbage only: stale frames
        res = udp.step(good=False, junk=30)
        if res.phase is Phase.HOLD:
            break
    assert res.phase is Phase.HOLD
    cause = udp.rig.loop.phases.history[-1].cause
    assert cause.startswith("stale frames")
    note = re.search(r"; (\d+) bad bearing frames in the last ([\d.]+) s \((.+)\)$", cause)
    assert note, cause
    reasons = {r.value: n for r, n in udp.source.bad_frame_counts().items()}
    assert 0 < int(note[1]) <= udp.junk and float(note[2]) >= 1.0
    assert {r.split(" ")[0] for r in note[3].split(", ")} <= set(reasons), cause
    end = time.monotonic() + WAIT_S                      # every datagram read (bounded)
    while udp.source.counters["bad"] < udp.junk and time.monotonic() < end:
        udp.step()
    result = udp.rig.loop.finish()
    run_dir = udp.rig.loop.record.path
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["bad_frames"] == result.bad_frames == udp.junk
    by_reason = {r.value: n for r, n in udp.source.bad_frame_counts().items()}
    assert summary["bad_frames_by_reason"] == by_reason
    assert sum(summary["bad_frames_by_reason"].values()) == udp.junk
    counters = summary["counters"]
    assert counters == result.counters
    assert all(counters[f"bearing.bad_{r}"] == n for r, n in by_reason.items())
    assert counters["bearing.bad"] == udp.junk and counters["bearing.frames"] >= udp.seq - 2
    assert counters["loop.holds"] == counters["loop.holds_stale_frames"] == 1
    assert counters["loop.cycles"] == udp.rig.loop.cycles
    assert {k.split(".")[0] for k in counters} == {"bearing", "loop"}   # FakeBase: none
    # once per second of loop time on /tt1d/counters, the last one the final totals
    samples = [p for _, p in read_mcap(run_dir / "run.mcap").messages["/tt1d/counters"]]
    seconds = udp.rig.loop.cycles * udp.rig.period
    assert seconds <= len(samples) <= seconds + 2
    assert [s["t"] for s in samples] == sorted(s["t"] for s in samples)
    bad = [s["bearing"].get("bad", 0) for s in samples]
    assert bad == sorted(bad) and bad[-1] == udp.junk and bad[0] == 0
    assert samples[-1]["loop"]["holds_stale_frames"] == 1


def test_an_invalid_controller_output_hold_names_the_controller_s_reason():
    class Invalid(ScriptedController):
        def step(self, t, est):
            out = super().step(t, est)
            if not out.valid:
                out = ControlOutput(v=0.0, w=0.0, phase=out.phase, done=False, valid=False,
                                    diagnostics={"invalid_geometry": 1.0},
                                    invalid_reason=InvalidReason.GEOMETRY)
            return out

    rig = Rig(Invalid(FULL))
    rig.until(Phase.ALIGN)
    rig.controller.valid = False
    rig.until(Phase.HOLD)
    cause = rig.loop.phases.history[-1].cause
    assert cause.startswith("controller output invalid for") and cause.endswith(
        "(controller: geometry)"), cause
    assert "bad bearing frames" not in cause             # none came
    assert rig.loop.own_counters()["holds_output_invalid"] == 1


def test_the_loop_counts_its_own_rejections_overruns_and_holds_by_cause():
    rig = Rig(ScriptedController(FULL))
    rig.until(Phase.ALIGN)
    rig.source.push("not a frame")
    rig.loop.run_cycle(rig.clock.now(), rig.clock.now())
    rig.clock.advance(rig.period)
    for _ in range(10):
        rig.step(frames=False)
    own = rig.loop.own_counters()
    assert own["bad_frames"] == own["bad_frames_type"] == 1
    assert own["holds"] == own["holds_stale_frames"] == 1
    assert rig.loop.counter_totals()["loop.bad_frames_type"] == 1


# --------------------------------------------------------------------------- drivers
def test_every_driver_and_source_gives_its_counters_without_an_edit():
    class Plain(FakeBase):
        pass

    class WithDict(FakeBase):
        def __init__(self):
            super().__init__()
            self.counters = {"bad_data": 2, "ignored_foreign": 5, "state": "armed",
                             "flag": True}

    class Source(BearingSource):
        def __init__(self):
            self.counters = Counter(bad=3, bad_magic=3)

        def poll(self):
            return None

    assert Plain().counter_snapshot() == {}
    assert WithDict().counter_snapshot() == {"bad_data": 2, "ignored_foreign": 5}
    snap = Source().counter_snapshot()
    assert snap == {"bad": 3, "bad_magic": 3} and type(snap) is dict
    assert BaseDriver.counter_snapshot is FakeBase.counter_snapshot


def test_can_garbage_is_counted_into_the_summary(tmp_path):
    channel = "test-counters-can"
    cfg = CanTransportConfig(interface="virtual", channel=channel, left_node_id=3,
                             right_node_id=4)
    intruder = can.Bus(interface="virtual", channel=channel)
    driver = OdriveCanDriver(cfg, RobotConfig())
    rec = RunRecord.create(tmp_path, {}, threaded=False)
    rig = Rig(ScriptedController(FULL), record=rec)
    rig.loop.driver = driver
    try:
        garbage = [
            can.Message(arbitration_id=3 << 5 | 0x01, data=bytes(3), is_extended_id=False),
            can.Message(arbitration_id=4 << 5 | 0x09, data=struct.pack("<ff", float("nan"),
                                                                       0.0),
                        is_extended_id=False),
        ]
        assert rig.step().phase is Phase.ARMING          # the loop opened the driver
        for _ in range(12):                              # arming: the axes never answer
            for m in garbage:
                intruder.send(m)
            assert rig.step().phase is Phase.ARMING
        result = rig.loop.finish()
    finally:
        intruder.shutdown()
        driver.close()
    summary = json.loads((rec.path / "summary.json").read_text())
    counters = summary["counters"]
    assert counters["base.garbage"] == 24 == result.counters["base.garbage"]
    assert counters["base.garbage_dlc"] == 12 and counters["base.garbage_non_finite"] == 12
