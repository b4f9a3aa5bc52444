"""Bearing frames over loopback UDP: the wire format, a non-blocking `BearingSource`
receiving it, and the sender the simulator (or an external vision process) uses.

Wire format, version 1 (one frame per datagram, little-endian)::

    offset size  field
    0      4     magic      b"TT1B"
    4      1     version    1
    5      1     flags      0 (reserved; non-zero is rejected)
    6      2     count      n, number of features (u16, <= MAX_FEATURES)
    8      4     seq        sender sequence number (u32, monotonic per sender)
    12     8     stamp      capture time on the sender's clock, s (f64, informational)
    20     4     age        capture -> send delay measured by the sender, s (f32, >= 0)
    24     8n    ids        feature ids (i64 each)
    24+8n  8n    bearings   rad, NOTES §1 convention (f64 each; NaN = dropout)

Total size 24 + 16 n bytes, exactly. The receiver stamps a frame on ITS clock:
``stamp = arrival time - age`` (no clock synchronisation between processes needed).
Anything else (wrong size, magic, version, flags, non-finite stamp/age, duplicate ids)
is a bad packet: counted by reason in `BearingUdpSource.counters`, never raised.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from drivers.base import BearingSource
from drivers.config import BEARING_UDP_PORT, BearingUdpConfig
from firmware_py.core.frames import BadFrameError, BearingFrame

MAGIC = b"TT1B"
VERSION = 1
HEADER = struct.Struct("<4sBBHIdf")
MAX_FEATURES = (65507 - HEADER.size) // 16  # fits one UDP datagram


def encode_frame(frame: BearingFrame, age: float = 0.0) -> bytes:
    """One datagram for frame; age (s, >= 0): capture -> send delay. Raises ValueError."""
    n = len(frame)
    if n > MAX_FEATURES:
        raise ValueError(f"{n} features do not fit one datagram (max {MAX_FEATURES})")
    if not (math.isfinite(age) and age >= 0.0):
        raise ValueError(f"age must be finite and >= 0 s, got {age}")
    header = HEADER.pack(MAGIC, VERSION, 0, n, int(frame.seq) & 0xFFFFFFFF,
                         float(frame.stamp), float(age))
    return (header + np.asarray(frame.ids, dtype="<i8").tobytes()
            + np.asarray(frame.bearings, dtype="<f8").tobytes())


def decode_frame(data: bytes, arrival: float) -> tuple[BearingFrame, float]:
    """(frame stamped ``arrival - age`` on the receiver's clock, sender stamp).

    Raises `BadFrameError` with a reason prefix (``size``, ``magic``, ``version``,
    ``flags``, ``stamp``, ``content``).
    """
    if len(data) < HEADER.size:
        raise BadFrameError(f"size: {len(data)} bytes is shorter than the header")
    magic, version, flags, n, seq, stamp, age = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadFrameError(f"magic: {magic!r}")
    if version != VERSION:
        raise BadFrameError(f"version: {version} (this receiver reads {VERSION})")
    if flags != 0:
        raise BadFrameError(f"flags: 0x{flags:02x}")
    if len(data) != HEADER.size + 16 * n:
        raise BadFrameError(f"size: {len(data)} bytes for {n} features")
    if not (math.isfinite(stamp) and math.isfinite(age) and age >= 0.0):
        raise BadFrameError(f"stamp: stamp {stamp}, age {age}")
    ids = np.frombuffer(data, dtype="<i8", count=n, offset=HEADER.size)
    bearings = np.frombuffer(data, dtype="<f8", count=n, offset=HEADER.size + 8 * n)
    try:
        frame = BearingFrame.create(ids, bearings, stamp=arrival - age, seq=seq)
    except BadFrameError as exc:
        raise BadFrameError(f"content: {exc}") from None
    return frame, stamp


class BearingUdpSource(BearingSource):
    """Receives bearing frames on a UDP socket; `poll` returns the newest, never blocks.

    clock: the consuming loop's clock (s), used to stamp arrivals.
    """

    def __init__(self, config: BearingUdpConfig | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.config = config or BearingUdpConfig()
        self.clock = clock
        self.counters: Counter = Counter()
        self.last_arrival: float | None = None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((self.config.host, self.config.port))
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]

    def poll(self) -> BearingFrame | None:
        newest = None
        for _ in range(self.config.max_packets_per_poll):
            try:
                data = self._sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.counters["socket_errors"] += 1
                break
            arrival = self.clock()
            try:
                frame, _ = decode_frame(data, arrival)
            except BadFrameError as exc:
                self.counters["bad"] += 1
                self.counters["bad_" + str(exc).split(":", 1)[0]] += 1
                continue
            if newest is not None:
                self.counters["superseded"] += 1
            newest = frame
            self.counters["frames"] += 1
            self.last_arrival = arrival
        return newest

    def close(self) -> None:
        self._sock.close()


class DatagramSender:
    """UDP datagrams to one address; never raises on a missing receiver (counted)."""

    def __init__(self, host: str, port: int):
        self.address = (host, int(port))
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def send_bytes(self, data: bytes) -> bool:
        """Send one datagram; returns False (counted) when it could not be sent (e.g.
        nobody listening yet: ECONNREFUSED on loopback)."""
        try:
            self._sock.sendto(data, self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        self._sock.close()


class BearingUdpSender(DatagramSender):
    """Sends bearing frames to a `BearingUdpSource` (default 127.0.0.1:BEARING_UDP_PORT)."""

    def __init__(self, host: str = "127.0.0.1", port: int = BEARING_UDP_PORT):
        super().__init__(host, port)

    def send(self, frame: BearingFrame, age: float = 0.0) -> bool:
        """Send one frame; False (counted) when the datagram could not be sent."""
        return self.send_bytes(encode_frame(frame, age))
