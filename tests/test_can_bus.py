"""`drivers.can_bus`: one way to open a CAN bus, for the ODrive driver, the simulated node
and any further CAN protocol."""

from __future__ import annotations

import logging
import socket
import threading
import time
from types import SimpleNamespace

import can
import pytest

import drivers.odrive_can
import hil_sim.can_node
from drivers import can_bus
from drivers.config import CanTransportConfig
from firmware_py.core.ports import DriverError


def _settings(**kw):
    """Any object with the bus fields will do (`CanBusSettings` is a Protocol)."""
    base = dict(interface="virtual", channel="test-can-bus", bitrate=None, host="127.0.0.1",
                port=1, tcp_tune=True, connect_timeout=0.5)
    return SimpleNamespace(**{**base, **kw})


def test_the_odrive_driver_and_the_node_open_their_bus_with_the_one_make_bus():
    assert drivers.odrive_can.make_bus is can_bus.make_bus
    assert hil_sim.can_node.make_bus is can_bus.make_bus
    assert not hasattr(drivers.odrive_can, "_probe_socketcand")


def test_a_virtual_bus_from_any_section_with_the_bus_fields():
    a = can_bus.make_bus(_settings())
    b = can_bus.make_bus(CanTransportConfig(interface="virtual", channel="test-can-bus"))
    try:
        a.send(can.Message(arbitration_id=0x21, data=b"\x01", is_extended_id=False))
        msg = b.recv(1.0)
        assert msg is not None and msg.arbitration_id == 0x21
    finally:
        a.shutdown()
        b.shutdown()


def test_a_closed_socketcand_port_fails_within_the_connect_timeout():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(OSError):
        can_bus.make_bus(_settings(interface="socketcand", port=port))
    assert time.monotonic() - t0 < 2.0


@pytest.mark.parametrize("greeting", [b"SSH-2.0-OpenSSH\r\n", b""])
def test_a_peer_that_is_not_socketcand_is_a_driver_error(greeting):
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)

    def answer():
        conn, _ = server.accept()
        conn.sendall(greeting)
        conn.close()

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    try:
        with pytest.raises(DriverError, match="did not greet"):
            can_bus.probe_socketcand("127.0.0.1", server.getsockname()[1], 2.0)
    finally:
        t.join(5)
        server.close()


def test_quiet_python_can_is_idempotent():
    can_bus.quiet_python_can()
    can_bus.quiet_python_can()
    for name in can_bus.PYTHON_CAN_LOGGERS:
        assert logging.getLogger(name).filters.count(can_bus._RAISED_ANYWAY) == 1
