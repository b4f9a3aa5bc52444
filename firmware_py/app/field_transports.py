"""The builders of the field transports (registry entries ``can`` and ``mavlink``,
`firmware_py.app.transports`): a base driver over its protocol, bearing frames over UDP
(`drivers.bearing_udp.BearingUdpSource`, from the HIL simulator or a vision process),
and the taught target view (``target.view_file``, required).

`with_udp_bearings` is the part every such transport shares; a further one (a CANopen
or ROS 2 base) adds a builder of three lines beside these. The driver's module is
imported only when its transport is built: a robot on CAN loads no pymavlink.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from drivers.bearing_udp import BearingUdpSource
from firmware_py.app.config import Tt1dConfig
from firmware_py.app.wiring import Transport
from firmware_py.core.clock import Clock
from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import BaseDriver, DriverError


def with_udp_bearings(cfg: Tt1dConfig, clock: Clock, target: BearingFrame | None,
                      driver: Callable[[], BaseDriver]) -> Transport:
    """The transport of the driver ``driver()`` builds and a `BearingUdpSource` on
    ``transport.bearing_udp``; the estimator's generator is seeded from ``transport.seed``
    (None: OS entropy). Raises DriverError without a target view or when the bearing
    port cannot be bound."""
    t = cfg.transport
    if target is None:
        how = " (`tt1d hil` sets it to the view the simulator measures)" if t.hil else ""
        raise DriverError(f"transport {t.kind!r} needs target.view_file{how}")
    base = driver()
    try:
        source = BearingUdpSource(t.bearing_udp, clock=clock.now)
    except OSError as exc:
        raise DriverError(f"cannot listen for bearing frames on {t.bearing_udp.host}:"
                          f"{t.bearing_udp.port}: {exc}") from None
    seed = np.random.SeedSequence(t.seed).spawn(1)[0]  # t.seed None: OS entropy
    return Transport(driver=base, source=source, target=target,
                     rng=np.random.default_rng(seed))


def build_can(cfg: Tt1dConfig, clock: Clock, target: BearingFrame | None) -> Transport:
    """``kind: can``: `drivers.odrive_can.OdriveCanDriver` (geometry from ``robot``)."""
    def driver() -> BaseDriver:
        from drivers.odrive_can import OdriveCanDriver
        return OdriveCanDriver(cfg.transport.can, cfg.robot)

    return with_udp_bearings(cfg, clock, target, driver)


def build_mavlink(cfg: Tt1dConfig, clock: Clock, target: BearingFrame | None) -> Transport:
    """``kind: mavlink``: `drivers.mavlink_rover.MavlinkRoverDriver`."""
    def driver() -> BaseDriver:
        from drivers.mavlink_rover import MavlinkRoverDriver
        return MavlinkRoverDriver(cfg.transport.mavlink)

    return with_udp_bearings(cfg, clock, target, driver)
