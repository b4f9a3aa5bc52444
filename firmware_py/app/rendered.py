"""The rendered-camera path: images rendered at a pose (`hil_sim.render`) -> the vision
front end (`firmware_py.vision.frontend`) -> a bearing source, and the loop built on it
(`build_loop` of `firmware_py.app.wiring`, the one composition root).

Used by ``tt1d hil --camera rendered`` (the controller renders at the true pose streamed
by the simulator process), by `build_rendered_loop` (the whole image path in one
process) and by the tests. Apart from `firmware_py.app.wiring` so that a robot's
``tt1d run`` never loads OpenCV or the renderer.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np

from drivers.fakes import FakeBase
from firmware_py.app.config import SimTransport, Tt1dConfig
from firmware_py.app.wiring import Transport, build_loop
from firmware_py.core.clock import Clock
from firmware_py.core.ports import BearingSource
from firmware_py.runtime.loop import FirmwareLoop
from firmware_py.runtime.records import RunRecord
from firmware_py.runtime.snapshot import ImageTap
from firmware_py.vision.background import BackgroundBearingSource
from firmware_py.vision.camera_model import CameraConfig, CameraModel
from firmware_py.vision.config import FrontendConfig
from firmware_py.vision.frontend import Frontend, VisionBearingSource
from firmware_py.vision.target_view import TargetView
from hil_sim.config import RenderConfig, SceneConfig
from hil_sim.plant import Unicycle
from hil_sim.render import RenderedCamera, Renderer, TexturedWorld, teach_rendered

Pose = tuple[float, float, float]


@dataclass
class RenderedSource:
    """A rendered camera wired to the vision front end (see `make_rendered_source`).

    source:   the loop's `BearingSource`: `VisionBearingSource` over `camera`, or (across
              processes, `build_rendered_source`) that source on its own thread
              (`BackgroundBearingSource`).
    target:   the `TargetView` in use; `target_frame` is its `BearingFrame` (the loop's
              view 3).
    camera:   the `RenderedCamera` (its `period`, `pose_fn`).
    renderer: the `Renderer` (its `world`, `world_points` for ground truth).
    images:   the `ImageTap` keeping the newest image for the run record (None: none)."""

    source: VisionBearingSource | BackgroundBearingSource
    target: TargetView
    camera: RenderedCamera
    renderer: Renderer
    images: ImageTap | None = None

    @property
    def target_frame(self):
        return self.source.target_frame


def make_rendered_source(cfg: Tt1dConfig | None, pose_fn: Callable[[], Pose | None], *,
                         clock: Clock, seed=0, target: TargetView | None = None,
                         scene: SceneConfig | None = None, camera: CameraConfig | None = None,
                         render: RenderConfig | None = None,
                         frontend: FrontendConfig | None = None,
                         frame_period: float | None = None) -> RenderedSource:
    """A rendered camera and the vision front end as a bearing source.

    cfg:      a validated configuration (or None: defaults): its sections ``camera``,
              ``vision``, ``render``, ``scene`` are used unless overridden by the keyword
              arguments of the same meaning (`frontend` = ``vision``).
    pose_fn:  () -> (x, z, phi) true pose (m, m, rad) or None while unknown.
    clock:    the loop's clock; frames are stamped with it and rendered at most every
              `frame_period` s on it (default 1 / ``render.frame_rate_hz``).
    seed:     an int or `numpy.random.SeedSequence`: seeds the sensor effects (and the
              teach frames).
    target:   a `TargetView` (e.g. `TargetView.load(path, CameraModel(cfg.camera))` of a
              file written by `tt1d teach --camera rendered`); None: taught here at the
              origin from 3 rendered frames (teach by showing).
    Raises `TargetViewError` for a target taught with another calibration or detector."""
    cfg = cfg if cfg is not None else Tt1dConfig()
    cam_cfg = camera if camera is not None else cfg.camera
    render_cfg = render if render is not None else cfg.render
    scene_cfg = scene if scene is not None else cfg.scene
    front_cfg = frontend if frontend is not None else cfg.vision
    cam = CameraModel(cam_cfg)
    renderer = Renderer(TexturedWorld.from_scene(scene_cfg, render_cfg.texture_resolution), cam,
                        render_cfg)
    rng = np.random.default_rng(seed)
    front = Frontend(cam, None, front_cfg)
    if target is None:
        target = teach_rendered(renderer, front, rng)
    front.set_target(target)
    period = 1.0 / render_cfg.frame_rate_hz if frame_period is None else float(frame_period)
    grabber = RenderedCamera(renderer, pose_fn, rng=rng, clock=clock.now, period=period)
    return RenderedSource(VisionBearingSource(grabber, front), target, grabber, renderer)


def build_rendered_source(cfg: Tt1dConfig, sc, clock: Clock, receiver) -> RenderedSource:
    """The camera of ``tt1d hil --camera rendered``: `make_rendered_source` with the
    scenario's ``scene`` / ``render`` (they take precedence over the controller config's),
    the controller's ``camera`` and ``vision``, taught at the origin from rendered frames,
    the pose from ``receiver`` (a `hil_sim.truth_udp.TruthPoseReceiver`; None while no
    fresh truth pose: no frame, the loop holds on frame age). ``sc``: the
    `hil_sim.scenario.Scenario`. Render and front end run on their own thread
    (`BackgroundBearingSource`: the loop keeps its rate and the base's command watchdog
    fed while an image is made); `images` keeps the newest image for the run record.
    OpenCV runs single-threaded in this process: its thread pool's fork-join waits for
    the slowest chunk, which on a loaded machine is a preempted one (one run each at
    scale 2: frame wall time p90 77 -> 56 ms, max 208 -> 77 ms, holds 2 -> 0)."""
    cv2.setNumThreads(1)
    made = make_rendered_source(cfg, receiver.pose, clock=clock,
                                seed=np.random.SeedSequence([int(sc.seed), 0x7E4D]),
                                scene=sc.scene, render=sc.render)
    tap = ImageTap(made.camera)
    source = BackgroundBearingSource(VisionBearingSource(tap, made.source.frontend))
    return replace(made, source=source, images=tap)


@dataclass
class RenderedHil:
    """A firmware loop whose bearings come from rendered images (see `build_rendered_loop`)."""

    loop: FirmwareLoop
    plant: Unicycle
    base: FakeBase
    source: BearingSource     # a VisionBearingSource
    renderer: Renderer
    target: TargetView


def build_rendered_loop(cfg: Tt1dConfig, initial_pose: Pose, *, clock: Clock,
                        scene: SceneConfig | None = None, camera: CameraConfig | None = None,
                        render: RenderConfig | None = None,
                        frontend: FrontendConfig | None = None,
                        target: TargetView | None = None, frame_period: float | None = None,
                        seed: int = 0, grabber=None,
                        record: RunRecord | None = None) -> RenderedHil:
    """The full image path in one process: plant -> rendered image -> front end ->
    triplets -> estimator -> controller -> supervisor -> FakeBase driving the plant.

    cfg: robot, controller, estimation, loop, supervisor, the sim transport's plant /
    arm_polls (defaults when the transport is not the simulator), and the vision sections
    camera, vision, render, scene unless overridden by the keyword arguments; initial_pose
    (x m, z m, phi rad). Without `target`, the target is taught at the origin from 3
    rendered frames (teach by showing). `frame_period` (s, default 1 /
    render.frame_rate_hz) is the camera period on `clock`. `grabber` replaces the
    rendered camera (bad-camera tests); `record`: an optional run record."""
    render_ss, est_ss = np.random.SeedSequence(int(seed)).spawn(2)
    sim = cfg.transport if isinstance(cfg.transport, SimTransport) else SimTransport()
    plant = Unicycle(tuple(float(p) for p in initial_pose), sim.plant)
    rendered = make_rendered_source(cfg, lambda: plant.pose, clock=clock, seed=render_ss,
                                    target=target, scene=scene, camera=camera, render=render,
                                    frontend=frontend, frame_period=frame_period)
    source = rendered.source
    if grabber is not None:
        source = VisionBearingSource(grabber, source.frontend)
    base = FakeBase(arm_polls=sim.arm_polls, plant=plant)
    transport = Transport(driver=base, source=source, target=source.target_frame,
                          rng=np.random.default_rng(est_ss), phi1=float(initial_pose[2]),
                          truth=lambda: plant.pose)
    built = build_loop(cfg, clock=clock, transport=transport, record=record or False)
    return RenderedHil(built.loop, plant, base, source, rendered.renderer, rendered.target)
