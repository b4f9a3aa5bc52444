"""The image path inside the firmware loop (rendered camera -> front end -> loop), and bad
camera input through it: the loop holds with zero command, logs why and never crashes."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pytest

from drivers.camera import CameraCapture
from drivers.config import CaptureConfig
from firmware_py.app.config import load_config
from firmware_py.app.rendered import build_rendered_loop
from firmware_py.core.clock import SimClock
from firmware_py.core.ports import CapturedFrame, DriverError, FrameGrabber
from firmware_py.runtime.loop import Phase
from hil_sim.render import RenderedCamera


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


class _Scripted(FrameGrabber):
    """Frames from a renderer for `good` grabs, then a failure mode."""

    def __init__(self, clock, mode, good=0, hil_holder=None):
        self.clock, self.mode, self.good, self.k = clock, mode, good, 0
        self.holder = hil_holder
        self.last = -1.0
        self.bad_since = None      # loop time of the first bad grab

    def grab(self):
        now = self.clock.now()
        if now - self.last < 0.1:
            return None
        self.last = now
        self.k += 1
        if self.k <= self.good:
            return self.holder["cam"].grab()
        if self.bad_since is None:
            self.bad_since = now
        if self.mode == "empty":
            return CapturedFrame(np.zeros((0, 0), np.uint8), now, self.k)
        if self.mode == "none":
            return CapturedFrame(None, now, self.k)
        if self.mode == "black":
            return CapturedFrame(np.zeros((480, 640), np.uint8), now, self.k)
        if self.mode == "featureless":
            return CapturedFrame(np.full((480, 640), 20, np.uint8)
                                 + (np.arange(640) // 6).astype(np.uint8)[None, :], now, self.k)
        raise DriverError("camera unplugged")


BAD = [("black", "black_image", "black"), ("featureless", "too_few_features", "features"),
       ("dead", "camera_error", "unplugged"), ("empty", "bad_image", "empty image"),
       ("none", "no_image", "no image")]


@pytest.mark.parametrize("mode, status, why", BAD)
def test_bad_camera_never_moves_the_robot(cfg, mode, status, why, caplog):
    clock = SimClock()
    hil = build_rendered_loop(cfg, (-0.55, -1.35, -0.6), clock=clock, seed=2,
                              grabber=_Scripted(clock, mode))
    with caplog.at_level(logging.WARNING, logger="tt1d.vision"):
        res = hil.loop.run(max_cycles=int(2.0 * cfg.loop.rate_hz))
    assert res.result != "error"
    assert hil.source.status == status and why in hil.source.reason
    # said once (on the change of status), not every frame
    said = [r.getMessage() for r in caplog.records if r.name == "tt1d.vision"]
    assert said == [f"camera: {status}: {hil.source.reason}"]
    assert hil.source.status_counts[status] >= 10
    assert all(v == 0.0 and w == 0.0 for _, v, w in hil.base.commands)
    assert hil.plant.pose == pytest.approx((-0.55, -1.35, -0.6))
    assert hil.loop.initial is None


@pytest.mark.parametrize("mode, status, why", BAD)
def test_camera_failure_mid_run_holds_with_zero(cfg, mode, status, why, caplog):
    clock = SimClock()
    holder = {}
    grabber = _Scripted(clock, mode, good=30, hil_holder=holder)
    hil = build_rendered_loop(cfg, (-0.55, -1.35, -0.6), clock=clock, seed=3, grabber=grabber)
    holder["cam"] = RenderedCamera(hil.renderer, lambda: hil.plant.pose, clock=clock.now,
                                   period=1e-3, rng=np.random.default_rng(0))
    with caplog.at_level(logging.WARNING, logger="tt1d.vision"):
        res = hil.loop.run(max_cycles=int(6.0 * cfg.loop.rate_hz))
    assert res.result != "error" and res.fault is None
    assert hil.loop.initial is not None                     # the run had started
    t_bad = grabber.bad_since
    moving = [c for c in hil.base.commands if c[0] < t_bad and (c[1] or c[2])]
    assert moving                                           # it was driving before
    # from the first bad image on (a dead camera: once its last frame is older than
    # max_frame_age): zero command, every cycle
    if mode == "dead":
        t_bad += cfg.loop.max_frame_age + 2.0 / cfg.loop.rate_hz
    after = [c for c in hil.base.commands if c[0] >= t_bad]
    assert len(after) >= 1.5 * cfg.loop.rate_hz
    assert all(v == 0.0 and w == 0.0 for _, v, w in after)
    assert hil.source.status == status and why in hil.source.reason
    # the loop holds (after estimate_timeout / max_frame_age) and says so; the camera's
    # reason is in the log
    holds = [t for t in res.transitions if t.target is Phase.HOLD]
    assert holds and holds[0].t >= grabber.bad_since and holds[0].cause
    # the recorded hold cause carries the camera's own account (firmware_py.runtime.loop)
    assert f"(source {status}: " in holds[0].cause and why in holds[0].cause
    assert hil.loop.phases.phase is Phase.HOLD
    assert f"camera: {status}: {hil.source.reason}" in [
        r.getMessage() for r in caplog.records if r.name == "tt1d.vision"]


def test_unreadable_camera_file_through_the_loop(cfg, tmp_path, caplog):
    """A real capture (drivers.camera, image directory) whose next file is unreadable:
    the bearing source reports camera_error, the loop keeps sending zero, logs why."""
    import cv2

    clock = SimClock()
    pose = (-0.55, -1.35, -0.6)
    hil0 = build_rendered_loop(cfg, pose, clock=clock, seed=5)
    shots = tmp_path / "shots"
    shots.mkdir()
    rng = np.random.default_rng(1)
    for k in range(2):
        cv2.imwrite(str(shots / f"{k:02d}.png"), hil0.renderer.render(pose, rng).image)
    (shots / "99.png").write_bytes(b"\x89PNG but not really")
    cap = CameraCapture(CaptureConfig(source=str(shots), fps=200.0, open_timeout=2.0),
                        clock=clock.now).open()
    try:
        hil = build_rendered_loop(cfg, pose, clock=clock, seed=5, grabber=cap,
                                  target=hil0.target)
        deadline = time.monotonic() + 10.0
        with caplog.at_level(logging.WARNING, logger="tt1d.vision"):
            while hil.source.status != "camera_error" and time.monotonic() < deadline:
                hil.loop.run_cycle(clock.now())
                clock.advance(hil.loop.period)
                time.sleep(0.002)              # the capture thread runs on the wall clock
            for _ in range(int(2 * cfg.loop.rate_hz)):
                hil.loop.run_cycle(clock.now())
                clock.advance(hil.loop.period)
    finally:
        cap.close()
    assert hil.source.status == "camera_error" and "cannot read image file" in hil.source.reason
    assert hil.source.status_counts.get("ok", 0) >= 1      # the good files were used
    assert hil.loop.phases.phase is not Phase.FAULT
    assert all(v == 0.0 and w == 0.0 for _, v, w in hil.base.commands[-10:])
    assert any("cannot read image file" in r.getMessage() for r in caplog.records
               if r.name == "tt1d.vision")


def test_rendered_source_for_the_hil_command(cfg, tmp_path):
    """`make_rendered_source`: what `tt1d hil --camera rendered` uses in the controller
    process: a pose callable in, a BearingSource out, framed on the loop's clock."""
    from firmware_py.app.rendered import make_rendered_source
    from firmware_py.vision.camera_model import CameraConfig, CameraModel
    from firmware_py.vision.target_view import TargetView, TargetViewError

    clock = SimClock()
    pose = {"p": None}
    rs = make_rendered_source(cfg, lambda: pose["p"], clock=clock, seed=1)
    assert rs.camera.period == pytest.approx(1.0 / cfg.render.frame_rate_hz)
    assert len(rs.target_frame) == len(rs.target) >= 100
    src = rs.source
    assert src.poll() is None and src.status == "waiting"     # pose unknown: no frame
    pose["p"] = (0.3, -1.2, 0.4)
    clock.advance(1.0)
    frame = src.poll()
    assert src.status == "ok" and frame.stamp == 1.0 and len(frame) >= 50
    assert set(frame.ids) <= set(range(len(rs.target)))
    assert src.poll() is None                                  # within the period
    clock.advance(rs.camera.period)
    assert src.poll().stamp == pytest.approx(1.0 + rs.camera.period)
    # a broken pose feed is a camera error (the loop holds), never an exception
    pose["p"] = (math.nan, 0.0, 0.0)
    clock.advance(1.0)
    assert src.poll() is None and src.status == "camera_error" and "pose" in src.reason

    def broken():
        raise ConnectionError("simulator gone")

    rs.camera.pose_fn = broken
    clock.advance(1.0)
    assert src.poll() is None and src.status == "camera_error" and "simulator gone" in src.reason
    # a taught target file is used as is; another calibration is a clear error
    path = rs.target.save(tmp_path / "target.npz")
    loaded = TargetView.load(path, CameraModel(cfg.camera))
    again = make_rendered_source(cfg, lambda: (0.0, 0.0, 0.0), clock=clock, target=loaded)
    assert again.target is loaded
    with pytest.raises(TargetViewError, match="forward_angle"):
        make_rendered_source(cfg, lambda: (0.0, 0.0, 0.0), clock=clock, target=loaded,
                             camera=CameraConfig(forward_angle=0.0))
