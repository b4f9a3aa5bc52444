"""`BackgroundBearingSource`: the loop's poll never waits for an image (issue 14: under
load the rendered camera stalled `tt1d hil`'s loop past the base's command watchdog).

The inner sources below block on an event until the test releases them (bounded: every
wait has a timeout), so "poll does not wait" is checked without timing: a poll that
waited would still be blocked when the test asks for its result."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from firmware_py.app.config import Tt1dConfig
from firmware_py.app.rendered import build_rendered_source
from firmware_py.core.clock import SimClock
from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import BearingSource
from firmware_py.vision.background import BackgroundBearingSource
from hil_sim.scenario import Scenario

WAIT = 10.0  # s, bound of every wait in these tests


def _frame(seq: int) -> BearingFrame:
    return BearingFrame.create(np.arange(5), np.linspace(0.0, 1.0, 5), stamp=float(seq), seq=seq)


class GatedSource(BearingSource):
    """Each poll blocks until `release` is set (or WAIT), then gives the next frame."""

    def __init__(self):
        self.entered = threading.Event()
        self.release = threading.Event()
        self.seq = 0
        self.resets = 0
        self.fail: Exception | None = None
        self.closed = False

    def poll(self):
        self.entered.set()
        self.release.wait(WAIT)
        if self.fail is not None:
            raise self.fail
        self.seq += 1
        return _frame(self.seq)

    @property
    def status(self):
        return "ok" if self.seq else "waiting"

    def reset(self):
        self.resets += 1

    def close(self):
        self.closed = True


def poll_in_thread(source, timeout: float = 2.0):
    """(returned, value): whether ``source.poll()`` returned within ``timeout`` s."""
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("v", source.poll()), daemon=True)
    t.start()
    t.join(timeout)
    return "v" in out, out.get("v")


def wait_frame(source) -> BearingFrame:
    for _ in range(int(WAIT / 0.01)):
        frame = source.poll()
        if frame is not None:
            return frame
        threading.Event().wait(0.01)
    raise AssertionError("no frame from the background source")


def test_poll_returns_at_once_while_the_inner_source_is_busy_then_hands_each_frame_once():
    inner = GatedSource()
    bg = BackgroundBearingSource(inner)
    try:
        returned, value = poll_in_thread(bg)
        assert returned and value is None
        assert inner.entered.wait(WAIT)          # the worker is inside the blocked poll
        returned, value = poll_in_thread(bg)
        assert returned and value is None and bg.status == "waiting"
        inner.release.set()
        frame = wait_frame(bg)
        assert frame.seq >= 1 and bg.status == "ok"
        assert bg.frames == 1
    finally:
        inner.release.set()
        bg.close()
    assert inner.closed and not bg._thread.is_alive()


def test_a_failing_inner_source_is_raised_by_the_next_poll():
    inner = GatedSource()
    inner.fail = RuntimeError("camera unplugged")
    bg = BackgroundBearingSource(inner)
    try:
        assert bg.poll() is None
        inner.release.set()
        with pytest.raises(RuntimeError, match="camera unplugged"):
            for _ in range(int(WAIT / 0.01)):
                bg.poll()
                threading.Event().wait(0.01)
        assert bg.poll() is None                 # raised once; the worker has ended
    finally:
        bg.close()


def test_reset_is_carried_out_by_the_worker_and_drops_the_old_runs_frame():
    inner = GatedSource()
    bg = BackgroundBearingSource(inner)
    try:
        bg.reset()                               # before the worker: done at once
        assert inner.resets == 1
        inner.release.set()
        wait_frame(bg)
        bg.reset()
        for _ in range(int(WAIT / 0.01)):
            if inner.resets == 2:
                break
            threading.Event().wait(0.01)
        assert inner.resets == 2
        assert wait_frame(bg).seq > 1
    finally:
        bg.close()


class BlockingTruth:
    """A true-pose feed whose `pose` blocks until released (a slow image path)."""

    def __init__(self):
        self.release = threading.Event()
        self.counters: dict = {}

    def pose(self):
        self.release.wait(WAIT)
        return (0.8, -1.2, 0.3)


def test_the_rendered_hil_camera_does_not_block_the_loops_poll():
    """``tt1d hil --camera rendered``'s source (`build_rendered_source`): render and front
    end run off the loop's thread. With the image path blocked, poll returns None at
    once; released, the images give frames."""
    truth = BlockingTruth()
    sc = Scenario(camera="rendered")
    rendered = build_rendered_source(Tt1dConfig(), sc, SimClock(), truth)
    try:
        returned, value = poll_in_thread(rendered.source)
        assert returned, "poll waited for the image"
        assert value is None
        truth.release.set()
        frame = wait_frame(rendered.source)
        assert len(frame) >= 8 and rendered.source.status == "ok"
        assert rendered.images.latest is not None
    finally:
        truth.release.set()
        rendered.source.close()
