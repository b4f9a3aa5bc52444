"""The one place that turns the configuration's transport section into a base driver and
a bearing source (plus the taught target view).

* ``sim``: the in-process simulator: a `drivers.fakes.FakeBase` integrating a
  `hil_sim.plant.Unicycle`, a `drivers.fakes.SensorBearingSource` over a
  `hil_sim.sensor.BearingSensor` in a seeded `hil_sim.world.LandmarkWorld`; the target
  view is measured at the origin (heading 0) unless ``target.view_file`` is given.
  ``tensor: metric`` replaces the estimator by the ground-truth tensor (eq. 3).
* ``can``: `drivers.odrive_can.OdriveCanDriver` (geometry from the robot section);
  ``mavlink``: `drivers.mavlink_rover.MavlinkRoverDriver`; both receive bearing frames
  with `drivers.bearing_udp.BearingUdpSource` (from the HIL simulator or a vision
  process) and need the taught ``target.view_file``.
In simulation all randomness comes from ``transport.seed`` (numpy SeedSequence spawned
per stream); field runs seed the estimator from the OS unless ``transport.seed`` is set
(HIL runs set it, `tt1d hil`). ``transport.hil`` marks the HIL simulator as the peer
(`firmware_py.config.CanTransport`); the factory builds the same driver either way and
never gets the simulator's ground truth (``Transport.truth`` stays None).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.base import BaseDriver, BearingFrame, BearingSource, DriverError


@dataclass
class Transport:
    """What the loop needs from the outside world.

    estimator: None (use the real estimator) or a replacement (metric simulation).
    rng:       the estimator's Generator (seeded from the transport seed).
    phi1:      the true initial heading, rad (sim only; for ``phi1_mode: known``).
    truth:     callable returning the true pose (x m, z m, phi rad) (sim only).
    """

    driver: BaseDriver
    source: BearingSource
    target: BearingFrame
    rng: np.random.Generator
    estimator: Callable | None = None
    phi1: float | None = None
    truth: Callable[[], tuple[float, float, float]] | None = None

    def close(self) -> None:
        for closer in (self.driver.close, self.source.close):
            try:
                closer()
            except Exception:  # noqa: BLE001 - closing must not mask the run's result
                pass


def build_transport(cfg, clock) -> Transport:
    """Build the transport of a validated `firmware_py.config.Tt1dConfig` on `clock`."""
    from firmware_py.config import load_target_view

    t = cfg.transport
    target = load_target_view(cfg.target.view_file) if cfg.target.view_file else None
    if t.kind == "sim":
        return _build_sim(cfg, clock, target)
    if t.kind in ("can", "mavlink"):
        from drivers.bearing_udp import BearingUdpSource

        if target is None:
            how = (" (`tt1d hil` sets it to the view the simulator measures)" if t.hil
                   else "")
            raise DriverError(f"transport {t.kind!r} needs target.view_file{how}")
        if t.kind == "can":
            from drivers.odrive_can import OdriveCanDriver
            driver = OdriveCanDriver(t.can, cfg.robot)
        else:
            from drivers.mavlink_rover import MavlinkRoverDriver
            driver = MavlinkRoverDriver(t.mavlink)
        try:
            source = BearingUdpSource(t.bearing_udp, clock=clock.now)
        except OSError as exc:
            raise DriverError(f"cannot listen for bearing frames on {t.bearing_udp.host}:"
                              f"{t.bearing_udp.port}: {exc}") from None
        seed = np.random.SeedSequence(t.seed).spawn(1)[0]  # t.seed None: OS entropy
        return Transport(driver=driver, source=source, target=target,
                         rng=np.random.default_rng(seed))
    raise DriverError(f"unknown transport kind {t.kind!r}")  # pragma: no cover - validated


def _build_sim(cfg, clock, target: BearingFrame | None) -> Transport:
    from drivers.fakes import FakeBase, SensorBearingSource
    from firmware_py.tensor import TensorEstimate, metric_tensor
    from hil_sim.plant import Unicycle
    from hil_sim.sensor import BearingSensor
    from hil_sim.world import LandmarkWorld

    t = cfg.transport
    x, z, phi_deg = t.initial_pose
    c1 = (float(x), float(z), math.radians(phi_deg))
    world_ss, sensor_ss, est_ss = np.random.SeedSequence(int(t.seed)).spawn(3)
    world = LandmarkWorld.random(np.random.default_rng(world_ss), t.world,
                                 path=[c1[:2], (0.0, 0.0)])
    sensor = BearingSensor(world, t.sensor, np.random.default_rng(sensor_ss))
    plant = Unicycle(c1, t.plant)
    base = FakeBase(arm_polls=t.arm_polls, plant=plant)
    source = SensorBearingSource(sensor, lambda: plant.pose, clock, rate_hz=t.frame_rate_hz,
                                 latency=t.frame_latency)
    if target is None:
        target = sensor.measure((0.0, 0.0, 0.0), stamp=0.0, outliers=False)
    estimator = None
    if t.tensor == "metric":
        def estimator(theta1, theta2, theta3):  # noqa: ARG001 - ground truth replaces them
            return TensorEstimate.from_metric(metric_tensor(c1, plant.pose))
    return Transport(driver=base, source=source, target=target,
                     rng=np.random.default_rng(est_ss), estimator=estimator, phi1=c1[2],
                     truth=lambda: plant.pose)
