"""The composition root: the one place that builds a transport, a clock, a loop and a
rendered-camera loop from a validated configuration (`firmware_py.app.config.Tt1dConfig`).

`build_loop` is used by ``tt1d run``, ``tt1d hil``, the rendered loop, the benches and
the tests; nothing else assembles estimator + controller + supervisor + driver + source
+ record.

Transports (`build_transport`, through the transport registry `firmware_py.app.transports`):

* ``sim``: the in-process simulator: a `drivers.fakes.FakeBase` integrating a
  `hil_sim.plant.Unicycle`, a `drivers.fakes.SensorBearingSource` over a
  `hil_sim.sensor.BearingSensor` in a seeded `hil_sim.world.LandmarkWorld`; the target
  view is measured at the origin (heading 0) unless ``target.view_file`` is given.
  ``tensor: metric`` replaces the estimator by the ground-truth tensor (eq. 3).
* ``can``: `drivers.odrive_can.OdriveCanDriver` (geometry from the robot section);
  ``mavlink``: `drivers.mavlink_rover.MavlinkRoverDriver`; both receive bearing frames
  with `drivers.bearing_udp.BearingUdpSource` (from the HIL simulator or a vision
  process) and need the taught ``target.view_file`` (built in
  `firmware_py.app.field_transports`).

In simulation all randomness comes from ``transport.seed`` (numpy SeedSequence spawned
per stream); field runs seed the estimator from the OS unless ``transport.seed`` is set
(HIL runs set it, `tt1d hil`). ``transport.hil`` marks the HIL simulator as the peer;
the same driver is built either way and never gets the simulator's ground truth
(``Transport.truth`` stays None).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_py.app import transports
from firmware_py.app.config import Tt1dConfig, controller_config, resolved
from firmware_py.core.clock import Clock, MonotonicClock, ScaledClock
from firmware_py.core.control import HomingController
from firmware_py.core.estimator import Estimator, MetricEstimator, OnlineEstimator
from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import BaseDriver, BearingSource
from firmware_py.core.schema import ConfigError
from firmware_py.core.views import average_frames
from firmware_py.runtime.loop import CycleResult, FirmwareLoop
from firmware_py.runtime.records import RunRecord
from firmware_py.runtime.snapshot import ImageTap
from firmware_py.runtime.supervisor import Supervisor
from firmware_py.vision.target_view import TargetViewError, load_target_view

log = logging.getLogger("tt1d.wiring")


@dataclass
class Transport:
    """What the loop needs from the outside world.

    estimator: None (use the real estimator) or a replacement (metric simulation).
    rng:       the estimator's Generator (seeded from the transport seed).
    phi1:      the true initial heading, rad (sim only; for ``phi1_mode: known``).
    truth:     callable returning the true pose (x m, z m, phi rad) (sim only).
    landmarks: (ids, points (n, 2) m) of the simulated world, for the record's scene (sim only).
    """

    driver: BaseDriver
    source: BearingSource
    target: BearingFrame
    rng: np.random.Generator
    estimator: Estimator | None = None
    phi1: float | None = None
    truth: Callable[[], tuple[float, float, float]] | None = None
    landmarks: tuple[np.ndarray, np.ndarray] | None = None

    def close(self) -> None:
        for closer in (self.driver.close, self.source.close):
            try:
                closer()
            except Exception as exc:  # noqa: BLE001 - closing must not mask the run's result
                log.warning("closing the transport: %s: %s", type(exc).__name__, exc)


def target_view(cfg: Tt1dConfig) -> BearingFrame | None:
    """The taught target view of ``target.view_file`` (None: not configured); raises
    ConfigError naming the key when the file is unusable."""
    if cfg.target.view_file is None:
        return None
    try:
        return load_target_view(cfg.target.view_file)
    except TargetViewError as exc:
        raise ConfigError("target.view_file", [str(exc)]) from None


def build_transport(cfg: Tt1dConfig, clock: Clock) -> Transport:
    """Build the transport of a validated configuration on `clock`, with the builder the
    transport registry names for its kind (`firmware_py.app.transports`). Only that
    builder's modules are imported: a robot on CAN loads neither pymavlink nor the
    simulator, the in-process simulator no protocol library."""
    return transports.builder(cfg.transport.kind)(cfg, clock, target_view(cfg))


def build_sim(cfg: Tt1dConfig, clock: Clock, target: BearingFrame | None) -> Transport:
    """The in-process simulator (transport kind ``sim``; docs/simulation.md): a
    `FakeBase` moving the plant by the command sent, a `SensorBearingSource` of the pose
    at each frame's stamp in the seed's landmark world, the target view averaged from
    ``target_frames`` still frames at the origin (unless ``target`` is given)."""
    from drivers.fakes import FakeBase, SensorBearingSource
    from hil_sim.offline import landmark_world
    from hil_sim.plant import Unicycle
    from hil_sim.sensor import BearingSensor

    t = cfg.transport
    x, z, phi_deg = t.initial_pose
    c1 = (float(x), float(z), math.radians(phi_deg))
    world_ss, sensor_ss, est_ss = np.random.SeedSequence(int(t.seed)).spawn(3)
    world = landmark_world(world_ss, t.world, c1)
    sensor = BearingSensor(world, t.sensor, np.random.default_rng(sensor_ss))
    plant = Unicycle(c1, t.plant)
    base = FakeBase(arm_polls=t.arm_polls, plant=plant)
    source = SensorBearingSource(sensor, lambda: base.advance(clock.now()), clock,
                                 rate_hz=t.frame_rate_hz, latency=t.frame_latency)
    if target is None:
        target = average_frames(sensor.measure_still((0.0, 0.0, 0.0), t.target_frames, 0.0,
                                                     outliers=False))
    estimator = MetricEstimator(c1, lambda: plant.pose) if t.tensor == "metric" else None
    return Transport(driver=base, source=source, target=target,
                     rng=np.random.default_rng(est_ss), estimator=estimator, phi1=c1[2],
                     truth=lambda: plant.pose, landmarks=(world.ids, world.points))


def make_clock(cfg: Tt1dConfig) -> Clock:
    """The loop clock: real monotonic, or scaled (loop.time_scale != 1: the in-process
    simulator, or a HIL simulator peer running at the same scale)."""
    if cfg.loop.time_scale != 1.0:
        return ScaledClock(cfg.loop.time_scale, spin_s=cfg.loop.spin_s)
    return MonotonicClock(cfg.loop.spin_s)


@dataclass
class Built:
    """A run ready to start: its loop, the transport it drives and its record."""

    loop: FirmwareLoop
    transport: Transport
    record: RunRecord | None


def build_loop(cfg: Tt1dConfig, *, clock: Clock | None = None,
               transport: Transport | None = None, record: RunRecord | bool | None = None,
               config_dump: dict | None = None, record_threaded: bool = True,
               record_name: str = "run", source: BearingSource | None = None,
               target: BearingFrame | None = None,
               truth: Callable[[], tuple[float, float, float] | None] | None = None,
               images: ImageTap | None = None,
               image_encoder: Callable[[np.ndarray], bytes] | None = None,
               observer: Callable[[CycleResult], None] | None = None) -> Built:
    """Everything of a run from a validated config: transport (built from the config
    unless given), controller, supervisor, estimator, run record
    (``<root_dir>/<date-time>-<record_name>/``; ``record`` None: as configured, or a
    `RunRecord` to use), e-stop
    file input, and the `FirmwareLoop` tying them together. ``source`` / ``target``
    replace the transport's bearing source (closed) and target view: the rendered camera
    and the view taught from it (`tt1d hil --camera rendered`). The record's MCAP gets,
    beside the loop's snapshots, ``truth`` (the true pose for the record only, default the
    transport's) and ``images`` (the camera's `ImageTap`) with ``image_encoder`` (JPEG).
    ``observer`` sees every cycle's `CycleResult` (`FirmwareLoop`)."""
    clock = clock or make_clock(cfg)
    transport = transport or build_transport(cfg, clock)
    if source is not None:
        try:
            transport.source.close()
        except Exception as exc:  # noqa: BLE001 - the replaced source is not used
            log.warning("closing the replaced bearing source: %s: %s", type(exc).__name__, exc)
        transport.source = source
    if target is not None:
        transport.target = target
    phi1 = transport.phi1 if cfg.controller.phi1_mode == "known" else None
    controller = HomingController(controller_config(cfg), phi1=phi1)
    supervisor = Supervisor(cfg.robot, cfg.supervisor, max_frame_age=cfg.loop.max_frame_age)
    estimator = transport.estimator or OnlineEstimator(cfg.estimation, transport.rng)
    rec = record if isinstance(record, RunRecord) else None
    if rec is None and (cfg.logging.record if record is None else record):
        rec = RunRecord.create(cfg.logging.root_dir, config_dump or resolved(cfg),
                               name=record_name, flush_interval=cfg.logging.flush_interval,
                               threaded=record_threaded,
                               on_write_error=cfg.logging.on_write_error)
    estops = []
    if cfg.supervisor.estop_file:
        path = Path(cfg.supervisor.estop_file)
        estops.append(lambda: f"e-stop file {path} exists" if path.exists() else None)
    loop = FirmwareLoop(config=cfg.loop, supervisor=supervisor, controller=controller,
                        driver=transport.driver, source=transport.source,
                        target=transport.target, clock=clock, estimator=estimator,
                        record=rec, estops=estops, observer=observer)
    if rec is not None:
        rec.attach(truth=truth or transport.truth, images=images,
                   landmarks=transport.landmarks, image_encoder=image_encoder)
    return Built(loop=loop, transport=transport, record=rec)
