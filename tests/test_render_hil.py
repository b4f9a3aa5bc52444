"""The image path inside the firmware loop (rendered camera -> front end -> loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import DriverError
from drivers.camera import CapturedFrame
from firmware_py.clock import SimClock
from firmware_py.config import load_config
from firmware_py.loop import Phase
from hil_sim.render import RenderedCamera, build_rendered_loop


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


def test_images_feed_the_loop(cfg):
    clock = SimClock()
    hil = build_rendered_loop(cfg, (-0.55, -1.35, math.radians(-35.0)), clock=clock, seed=1)
    res = hil.loop.run(max_cycles=int(2.0 * cfg.loop.rate_hz))
    phases = [str(t.target) for t in res.transitions]
    assert str(Phase.BOOTSTRAP) in phases, phases          # initial view taken from images
    assert hil.source.status == "ok"
    assert len(hil.loop.initial) >= cfg.loop.min_triplets
    assert hil.loop.estimate is not None                    # tensors estimated from images
    cmds = np.array([c[1:] for c in hil.base.commands])
    assert np.all(np.isfinite(cmds)) and np.any(np.abs(cmds) > 0)


class _Scripted:
    """Frames from a renderer for `good` grabs, then a failure mode."""

    def __init__(self, clock, mode, good=0, hil_holder=None):
        self.clock, self.mode, self.good, self.k = clock, mode, good, 0
        self.holder = hil_holder
        self.last = -1.0

    def grab(self):
        now = self.clock.now()
        if now - self.last < 0.1:
            return None
        self.last = now
        self.k += 1
        if self.k <= self.good:
            return self.holder["cam"].grab()
        if self.mode == "black":
            return CapturedFrame(np.zeros((480, 640), np.uint8), now, self.k)
        if self.mode == "featureless":
            return CapturedFrame(np.full((480, 640), 20, np.uint8)
                                 + (np.arange(640) // 6).astype(np.uint8)[None, :], now, self.k)
        raise DriverError("camera unplugged")


@pytest.mark.parametrize("mode, status", [("black", "black_image"),
                                          ("featureless", "too_few_features"),
                                          ("dead", "camera_error")])
def test_bad_camera_never_moves_the_robot(cfg, mode, status):
    clock = SimClock()
    hil = build_rendered_loop(cfg, (-0.55, -1.35, -0.6), clock=clock, seed=2,
                              grabber=_Scripted(clock, mode))
    res = hil.loop.run(max_cycles=int(2.0 * cfg.loop.rate_hz))
    assert res.result != "error"
    assert hil.source.status == status and hil.source.reason
    assert all(v == 0.0 and w == 0.0 for _, v, w in hil.base.commands)
    assert hil.plant.pose == pytest.approx((-0.55, -1.35, -0.6))
    assert hil.loop.initial is None


@pytest.mark.parametrize("mode", ["black", "dead"])
def test_camera_failure_mid_run_holds_with_zero(cfg, mode):
    clock = SimClock()
    holder = {}
    grabber = _Scripted(clock, mode, good=10, hil_holder=holder)
    hil = build_rendered_loop(cfg, (-0.55, -1.35, -0.6), clock=clock, seed=3, grabber=grabber)
    holder["cam"] = RenderedCamera(hil.renderer, lambda: hil.plant.pose, clock=clock.now,
                                   period=1e-3, rng=np.random.default_rng(0))
    res = hil.loop.run(max_cycles=int(4.0 * cfg.loop.rate_hz))
    assert res.result != "error"
    assert hil.loop.initial is not None                     # the run had started
    assert hil.source.status in ("black_image", "camera_error")
    tail = hil.base.commands[-int(cfg.loop.rate_hz):]       # the last second
    assert tail and all(v == 0.0 and w == 0.0 for _, v, w in tail)
