"""Opening a CAN bus with python-can, for every CAN protocol (the ODrive CANSimple driver
`drivers.odrive_can`, the simulated base `hil_sim.can_node`, a CANopen driver next).

* `make_bus(settings)`: the python-can bus of any configuration section with the bus
  fields of `CanBusSettings` (`drivers.config.CanTransportConfig` is one). Blocking, and
  bounded for socketcand: python-can's socketcand client retries its connect for 10 s,
  so a TCP probe (`probe_socketcand`, ``connect_timeout``) runs first and a refused or
  silent port fails within that timeout instead.
* `quiet_python_can()`: python-can's socketcand client logs every receive failure at
  ERROR, with the whole traceback in the message, before it raises the same error; the
  filter it installs drops those records (the caller reports the raised error once).
  `make_bus` installs it; drivers that open their bus some other way call it themselves.

Failure modes: `make_bus` raises OSError (refused, timeout, reset), `DriverError`
(something answers but is not socketcand) or python-can's own errors
(`can.CanError`, ValueError for an unknown interface).
"""

from __future__ import annotations

import logging
import socket
from typing import Protocol

import can

from firmware_py.core.ports import DriverError

#: python-can loggers whose "Failed to receive" records repeat the error they raise.
PYTHON_CAN_LOGGERS = ("can.interfaces.socketcand.socketcand",)
#: What a socketcand server sends first on a new connection.
SOCKETCAND_GREETING = b"< hi >"


class CanBusSettings(Protocol):
    """The bus fields `make_bus` reads (a CAN protocol's configuration section has them).

    interface:       python-can interface (``socketcand``, ``socketcan``, ``virtual``, ...).
    channel:         CAN channel (``vcan0``, ``can0``; the socketcand bus name).
    bitrate:         bit/s for interfaces that set it (None: not passed).
    host, port:      socketcand server.
    tcp_tune:        socketcand: TCP_NODELAY/QUICKACK.
    connect_timeout: s for the socketcand probe (connect and greeting).
    """

    interface: str
    channel: str
    bitrate: int | None
    host: str
    port: int
    tcp_tune: bool
    connect_timeout: float


class _RaisedAnyway(logging.Filter):
    """Drops python-can's "Failed to receive" records and any with a traceback in the
    message: the error is raised as well, and the caller reports it in one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            text = record.getMessage()
        except Exception:  # noqa: BLE001 - a malformed record is left to logging
            return True
        return not (text.startswith("Failed to receive")
                    or "Traceback (most recent call last)" in text)


_RAISED_ANYWAY = _RaisedAnyway()


def quiet_python_can() -> None:
    """Install the filter on `PYTHON_CAN_LOGGERS` (idempotent)."""
    for name in PYTHON_CAN_LOGGERS:
        logger = logging.getLogger(name)
        if _RAISED_ANYWAY not in logger.filters:
            logger.addFilter(_RAISED_ANYWAY)


def probe_socketcand(host: str, port: int, timeout: float) -> None:
    """Connect, expect ``< hi >`` within ``timeout`` s, close. Raises OSError (refused,
    timeout) or DriverError (the peer is not socketcand)."""
    with socket.create_connection((host, port), timeout=timeout) as sock:
        sock.settimeout(timeout)
        greeting = sock.recv(64)
    if not greeting.startswith(SOCKETCAND_GREETING):
        raise DriverError(f"socketcand at {host}:{port} did not greet (got {greeting!r})")


def make_bus(settings: CanBusSettings) -> can.BusABC:
    """Open the python-can bus described by ``settings`` (blocking, bounded for
    socketcand by ``connect_timeout``; see the module docstring)."""
    quiet_python_can()
    if settings.interface == "socketcand":
        probe_socketcand(settings.host, settings.port, settings.connect_timeout)
        return can.Bus(interface="socketcand", channel=settings.channel, host=settings.host,
                       port=settings.port, tcp_tune=settings.tcp_tune)
    kwargs = {}
    if settings.bitrate is not None:
        kwargs["bitrate"] = settings.bitrate
    return can.Bus(interface=settings.interface, channel=settings.channel, **kwargs)
