"""The MAVLink link pinned to the vehicle's address under a flood (issue 15, item 1).

pymavlink's udpin adds every sender to `conn.clients` and writes every message to all
of them; a flood from many source ports made every send cost one `sendto` per port.
Here the driver (udpin) and a vehicle (udpout, or a scripted raw peer) run on one fake
clock over loopback UDP, flooded from hundreds of source ports; the fan-out is measured
by counting the `sendto` calls of each write, never by time."""

from __future__ import annotations

import contextlib
import logging
import socket
import sys

import pytest
from mavlink_peer import Peer
from pydantic import ValidationError

from drivers.config import MavlinkTransportConfig
from drivers.mavlink_protocol import UNPINNED_PEERS, ensure_mavlink2
from drivers.mavlink_rover import FLOOD_LOG_INTERVAL, MavlinkRoverDriver
from hil_sim.config import PlantConfig
from hil_sim.mavlink_vehicle import MavlinkVehicle, MavlinkVehicleConfig

mavlink = ensure_mavlink2()
GUIDED, HOLD = 15, 4


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _CountingSocket:
    """The connection's socket, recording the destination of every `sendto`."""

    def __init__(self, sock):
        self._sock = sock
        self.sent_to: list[tuple[str, int]] = []

    def sendto(self, buf, addr):
        self.sent_to.append(addr)
        return self._sock.sendto(buf, addr)

    def __getattr__(self, name):
        return getattr(self._sock, name)


class WriteTargets:
    """Counts, for every message the driver's connection writes, the addresses it goes to."""

    def __init__(self, conn):
        self.sock = _CountingSocket(conn.port)
        conn.port = self.sock
        self.fanouts: list[int] = []
        self.targets: set[tuple[str, int]] = set()
        write = conn.write

        def counted(buf):
            before = len(self.sock.sent_to)
            write(buf)
            new = self.sock.sent_to[before:]
            self.fanouts.append(len(new))
            self.targets.update(new)

        conn.write = counted

    def reset(self) -> None:
        self.fanouts, self.targets = [], set()


class Flood:
    """`ports` UDP sockets on distinct source ports sending spoofed target heartbeats
    (HOLD, disarmed; unless `spoof` is False), heartbeats of another system and garbage
    to `dest`."""

    def __init__(self, dest: tuple[str, int], ports: int, spoof: bool = True):
        self.dest = dest
        self.socks = []
        for _ in range(ports):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            self.socks.append(s)
        target = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        hb = (mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
              mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD, mavlink.MAV_STATE_STANDBY)
        first = target if spoof else other
        self.payloads = [first.heartbeat_encode(*hb).pack(first),
                         other.heartbeat_encode(*hb).pack(other), bytes(range(64))]
        self.sent = 0

    def send(self, n: int) -> None:
        for _ in range(n):
            k = self.sent
            self.socks[k % len(self.socks)].sendto(self.payloads[k % 3], self.dest)
            self.sent += 1

    @property
    def addresses(self) -> set[tuple[str, int]]:
        return {s.getsockname() for s in self.socks}

    def close(self) -> None:
        for s in self.socks:
            s.close()


class Rig:
    """Driver (udpin) and simulated vehicle (udpout) on one fake clock."""

    def __init__(self, driver: dict | None = None):
        self.port = free_udp_port()
        self.t = 100.0
        self.vehicle = MavlinkVehicle(
            MavlinkVehicleConfig(connection=f"udpout:127.0.0.1:{self.port}",
                                 heartbeat_rate=2.0, initial_pose=(0.0, -3.0, 0.0),
                                 plant=PlantConfig()),
            clock=lambda: self.t, events=lambda e: None)
        self.driver = MavlinkRoverDriver(MavlinkTransportConfig(
            connection=f"udpin:127.0.0.1:{self.port}", link_timeout=2.0,
            heartbeat_timeout=3.0, ack_timeout=0.5, **(driver or {})))
        self.driver.open()
        self.vehicle.open()
        self.writes = WriteTargets(self.driver.connection)

    @property
    def vehicle_address(self) -> tuple[str, int]:
        return "127.0.0.1", self.vehicle.links[0].conn.port.getsockname()[1]  # bound 0.0.0.0

    def step(self, dt: float = 0.02, v: float | None = None):
        self.vehicle.spin_once(self.t)
        fb = self.driver.poll(self.t)
        if v is not None:
            self.driver.send_velocity(v, 0.0, self.t)
        self.t += dt
        return fb

    def arm(self, max_s: float = 10.0):
        self.driver.arm(self.t)
        t_end = self.t + max_s
        while self.t < t_end:
            fb = self.step()
            if fb.ready or fb.error:
                return fb
        raise AssertionError(f"not ready within {max_s} s: {self.driver.state}")

    def close(self):
        self.driver.stop()
        self.driver.close()
        self.vehicle.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


@pytest.fixture
def flood_factory():
    floods = []

    def make(dest, ports, **kw):
        floods.append(Flood(dest, ports, **kw))
        return floods[-1]

    yield make
    for f in floods:
        f.close()


FLOOD_DATAGRAMS, FLOOD_PORTS = 3000, 300


def test_a_flood_from_many_ports_leaves_one_write_target_and_the_link_up(
        rig, flood_factory, caplog):
    """A vehicle handshake, then 3000 datagrams from 300 source ports (spoofed target
    heartbeats in HOLD, another system, garbage) while the driver streams setpoints:
    every message goes to the vehicle's address alone, the flood is dropped and counted,
    the link stays up and the vehicle keeps getting setpoints."""
    caplog.set_level(logging.INFO, logger="tt1d.mavlink")
    assert rig.arm().ready
    vehicle = rig.vehicle_address
    assert rig.driver.feedback().extra["vehicle_address"] == f"{vehicle[0]}:{vehicle[1]}"
    flood = flood_factory(("127.0.0.1", rig.port), FLOOD_PORTS)
    rig.writes.reset()
    rx0 = rig.driver.counters["rx"]
    setpoints0 = rig.vehicle.counters["setpoints"]
    steps, duration = 60, 6.0
    for _ in range(steps):
        flood.send(FLOOD_DATAGRAMS // steps)
        fb = rig.step(dt=duration / steps, v=0.2)
        assert fb.ready and fb.error is None, fb.error
    for _ in range(5):   # read what is still queued
        fb = rig.step(dt=0.02, v=0.2)
    rig.vehicle.spin_once(rig.t)   # the last setpoint
    conn = rig.driver.connection
    assert conn.clients == {vehicle}
    assert rig.writes.targets == {vehicle}
    assert rig.writes.fanouts and max(rig.writes.fanouts) == 1
    extra = fb.extra
    assert flood.sent == FLOOD_DATAGRAMS
    assert FLOOD_DATAGRAMS - extra["kernel_drops"] <= extra["foreign_address"] <= FLOOD_DATAGRAMS
    assert extra["repins"] == 0 and fb.ready
    assert rig.driver.counters["rx"] - rx0 > 100           # heartbeats and telemetry
    assert rig.vehicle.counters["setpoints"] - setpoints0 == steps + 5
    pins = [r for r in caplog.records if "MAVLink link pinned" in r.getMessage()]
    floods = [r for r in caplog.records if "MAVLink flood" in r.getMessage()]
    assert len(pins) == 1 and "re-pinned" not in pins[0].getMessage()
    assert 1 <= len(floods) <= duration / FLOOD_LOG_INTERVAL + 1
    assert "datagrams from other addresses dropped" in floods[0].getMessage()


def test_a_flood_before_the_first_heartbeat_keeps_the_fan_out_bounded(rig, flood_factory):
    """Before the vehicle is seen, output goes to the few most recent senders only; the
    vehicle's heartbeat then pins the link and the handshake completes. (A spoofed target
    heartbeat arriving first would take the pin: `vehicle_address` or signing close that.)"""
    flood = flood_factory(("127.0.0.1", rig.port), FLOOD_PORTS, spoof=False)
    rig.driver.arm(rig.t)
    for _ in range(40):   # 2 s: the driver's heartbeats go out at 1 Hz
        flood.send(FLOOD_DATAGRAMS // 40)
        fb = rig.driver.poll(rig.t)
        rig.t += 0.05
        assert len(rig.driver.connection.clients) <= UNPINNED_PEERS
    assert fb.error is None and rig.driver.state == "wait_heartbeat"
    assert len(rig.writes.fanouts) >= 2
    assert max(rig.writes.fanouts) <= UNPINNED_PEERS
    assert rig.writes.targets <= flood.addresses
    rig.writes.reset()
    fb = rig.arm()
    assert fb.ready, fb.error
    assert rig.driver.connection.clients == {rig.vehicle_address}


# ------------------------------------------------------------------ scripted vehicles
@pytest.fixture
def peers():
    made = []

    def make(port):
        made.append(Peer(port))
        return made[-1]

    yield make
    for p in made:
        p.close()


def _driver(port, **kw) -> MavlinkRoverDriver:
    d = MavlinkRoverDriver(MavlinkTransportConfig(
        connection=f"udpin:127.0.0.1:{port}", link_timeout=2.0, heartbeat_timeout=30.0, **kw))
    d.open()
    return d


def test_the_pin_moves_only_after_the_vehicle_was_silent_for_the_link_timeout(peers, caplog):
    """A vehicle restarted on a new source port: its heartbeats are dropped while the
    old address still beats; after `link_timeout` of silence the first one re-pins."""
    caplog.set_level(logging.INFO, logger="tt1d.mavlink")
    port = free_udp_port()
    d = _driver(port)
    try:
        old, new = peers(port), peers(port)
        d.arm(0.0)
        old.heartbeat()
        d.poll(0.0)
        assert d.peers.pinned == old.address and d.state == "streams"
        for k in range(1, 4):   # both beat: the new address is ignored
            old.heartbeat()
            new.heartbeat(mode=HOLD)
            d.poll(0.5 * k)
        assert d.peers.pinned == old.address and d.counters["foreign_address"] == 3
        assert new.received() == [] and old.received("COMMAND_LONG")
        new.heartbeat()
        d.poll(1.5 + 2.0)          # old silent for exactly link_timeout: not yet
        assert d.peers.pinned == old.address and d.counters["repins"] == 0
        new.heartbeat()
        d.poll(1.5 + 2.01)         # silent for longer: the new address takes over
        assert d.peers.pinned == new.address and d.counters["repins"] == 1
        assert d.connection.clients == {new.address}
        old.received()
        d.notify("after re-pin")
        assert [m.text for m in new.received("STATUSTEXT")] == ["after re-pin"]
        assert old.received() == []
        old.heartbeat()
        d.poll(3.6)
        assert d.peers.pinned == new.address and d.counters["foreign_address"] == 5
        repins = [r for r in caplog.records if "re-pinned" in r.getMessage()]
        assert len(repins) == 1
        assert f"{new.address[0]}:{new.address[1]}" in repins[0].getMessage()
    finally:
        d.close()


def test_a_re_pin_while_running_is_a_lost_link(rig, peers):
    """A heartbeat from a new address after the vehicle fell silent must not carry the
    run over to it, even when it arrives in the poll that would detect the loss."""
    assert rig.arm().ready
    impostor = peers(rig.port)
    rig.t += 2.5                     # vehicle silent longer than link_timeout (2 s)
    impostor.heartbeat(mode=GUIDED, armed=True)
    fb = rig.driver.poll(rig.t)
    assert rig.driver.counters["repins"] == 1 and not fb.ready
    assert "MAVLink link lost" in fb.error and "now sends from" in fb.error


def test_a_configured_vehicle_address_is_strict(peers):
    """With vehicle_address set, output goes there from the start and nothing from any
    other address is ever handled, however long the configured vehicle is silent."""
    port = free_udp_port()
    vehicle_port = free_udp_port()
    d = _driver(port, vehicle_address=f"127.0.0.1:{vehicle_port}")
    try:
        writes = WriteTargets(d.connection)
        impostor = peers(port)
        d.arm(0.0)
        for k in range(10):
            impostor.heartbeat()
            d.poll(1.0 * k)
        assert d.state == "wait_heartbeat" and d.counters["rx"] == 0
        assert d.counters["foreign_address"] == 10 and d.counters["repins"] == 0
        assert impostor.received() == []
        assert writes.targets == {("127.0.0.1", vehicle_port)} and max(writes.fanouts) == 1
        vehicle = Peer(port)
        vehicle.sock.close()
        vehicle.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vehicle.sock.bind(("127.0.0.1", vehicle_port))
        vehicle.sock.setblocking(False)
        try:
            vehicle.heartbeat()
            d.poll(10.0)
            assert d.state == "streams" and d.counters["rx"] == 1
            assert vehicle.received("COMMAND_LONG")
        finally:
            vehicle.close()
    finally:
        d.close()


def test_input_is_read_in_bounded_batches_and_the_bound_is_counted(peers):
    port = free_udp_port()
    d = _driver(port, max_rx_per_poll=16)
    try:
        vehicle, stranger = peers(port), peers(port)
        vehicle.heartbeat()
        d.poll(0.0)
        for _ in range(40):
            stranger.heartbeat()
        d.poll(0.1)
        assert d.counters["foreign_address"] == 16 and d.counters["rx_limited"] == 1
        d.poll(0.2)
        d.poll(0.3)
        assert d.counters["foreign_address"] == 40 and d.counters["rx_limited"] == 2
    finally:
        d.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_RXQ_OVFL is Linux's")
def test_datagrams_the_kernel_drops_are_counted(peers):
    """The kernel's count arrives with the next datagram queued after the drops."""
    port = free_udp_port()
    d = _driver(port)
    try:
        d.connection.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        p = peers(port)
        for _ in range(500):
            p.heartbeat()
        for k in range(5):
            d.poll(0.1 * k)
        assert d.counters["kernel_drops"] == 0 and d.counters["rx"] < 500
        p.heartbeat()
        d.poll(1.0)
        assert d.counters["kernel_drops"] > 0
        assert d.counters["rx"] + d.counters["kernel_drops"] == 501
    finally:
        d.close()


@pytest.mark.parametrize("bad", [
    {"vehicle_address": "127.0.0.1"},
    {"vehicle_address": "127.0.0.1:0"},
    {"vehicle_address": "127.0.0.1:70000"},
    {"vehicle_address": "a b:14550"},
    {"vehicle_address": "127.0.0.1:14550", "connection": "tcp:127.0.0.1:5760"},
    {"max_rx_per_poll": 0},
])
def test_bad_pinning_config_is_refused(bad):
    with pytest.raises(ValidationError):
        MavlinkTransportConfig(**bad)


def test_an_unresolvable_vehicle_address_is_a_driver_error():
    from firmware_py.core.ports import DriverError
    d = MavlinkRoverDriver(MavlinkTransportConfig(
        connection=f"udpin:127.0.0.1:{free_udp_port()}", vehicle_address="no-such-host.invalid:1"))
    with pytest.raises(DriverError, match="cannot resolve vehicle_address"):
        d.open()
    assert d.connection is None
    with contextlib.suppress(Exception):
        d.close()
