"""Bearing frames over loopback UDP: the wire format, a non-blocking `BearingSource`
receiving it, and the sender the simulator (or an external vision process) uses.

Wire format, version 1 (one frame per datagram, little-endian)::

    offset size  field
    0      4     magic      b"TT1B"
    4      1     version    1
    5      1     flags      bit 0 (`FLAG_TAG`): an authentication tag follows the
                            bearings; other bits reserved (non-zero is rejected)
    6      2     count      n, number of features (u16, <= MAX_FEATURES)
    8      4     seq        sender sequence number (u32, +1 per frame, wraps)
    12     8     stamp      capture time on the sender's clock, s (f64, informational)
    20     4     age        capture -> send delay measured by the sender, s (f32, >= 0)
    24     8n    ids        feature ids (i64 each)
    24+8n  8n    bearings   rad, NOTES §1 convention (f64 each; NaN = dropout)
    24+16n 32    tag        flags bit 0 only: HMAC-SHA256(key, bytes 0 .. 24+16n)

Total size 24 + 16 n bytes, plus 32 with a tag, exactly. The receiver stamps a frame on
ITS clock: ``stamp = arrival time - age`` (no clock synchronisation between processes
needed). Anything else (wrong size, magic, version, flags, non-finite stamp/age,
duplicate ids; with a key: a missing or wrong tag) is a bad packet: counted by its
`BadFrameReason` (`BearingUdpSource.bad_frame_counts`, and in `BearingUdpSource.counters`
as ``bad``, ``bad_<reason>``), never raised. A receiver without a key ignores a tag.

Guard rules of `BearingUdpSource` (`drivers.datagram_guard.SenderGuard`): one sender is
pinned per source (the first, or ``BearingUdpConfig.sender``); frames of any other
sender (``foreign_sender``) or with a seq not newer than the last one taken
(``seq_duplicates``, ``seq_regressions``) are dropped and counted, gaps counted
(``seq_gaps``, ``seq_missing``). Without a configured sender, a sender silent for more
than ``sender_timeout`` s is replaced by the next one (``sender_changes``). When
``max_rejected`` or more datagrams were dropped (bad, foreign, out of order) in the last
``reject_window`` s, the source hands out no frame at all and its `status` is
``"rejecting"`` with a `reason` naming the counts and senders: the loop's frames go
stale and it holds, naming the cause. Kernel receive-queue drops (Linux
``SO_RXQ_OVFL``) are counted as ``socket_drops`` (reported with the next datagram).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from drivers.config import BEARING_UDP_PORT, BearingUdpConfig
from drivers.datagram_guard import (
    DUPLICATE,
    FOREIGN,
    REGRESSION,
    Address,
    RejectTally,
    SenderGuard,
    format_address,
)
from drivers.udp_drops import DropCountingReceiver
from firmware_py.core.frames import BadFrameError, BearingFrame
from firmware_py.core.ports import BearingSource
from firmware_py.core.reasons import BadFrameReason

log = logging.getLogger("tt1d.bearing_udp")

MAGIC = b"TT1B"
VERSION = 1
HEADER = struct.Struct("<4sBBHIdf")
FLAG_TAG = 0x01
TAG_SIZE = hashlib.sha256().digest_size   # 32
MAX_FEATURES = (65507 - HEADER.size - TAG_SIZE) // 16  # fits one UDP datagram, tag included
#: Linux socket option asking for the receive queue's drop count with each datagram.


def _tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()


def encode_frame(frame: BearingFrame, age: float = 0.0, *, key: bytes | None = None) -> bytes:
    """One datagram for frame; age (s, >= 0): capture -> send delay; key: append the
    HMAC-SHA256 tag (flags bit 0). Raises ValueError."""
    n = len(frame)
    if n > MAX_FEATURES:
        raise ValueError(f"{n} features do not fit one datagram (max {MAX_FEATURES})")
    if not (math.isfinite(age) and age >= 0.0):
        raise ValueError(f"age must be finite and >= 0 s, got {age}")
    if key is not None and not (isinstance(key, bytes) and key):
        raise ValueError("key must be non-empty bytes")
    header = HEADER.pack(MAGIC, VERSION, 0 if key is None else FLAG_TAG, n,
                         int(frame.seq) & 0xFFFFFFFF, float(frame.stamp), float(age))
    data = (header + np.asarray(frame.ids, dtype="<i8").tobytes()
            + np.asarray(frame.bearings, dtype="<f8").tobytes())
    return data if key is None else data + _tag(key, data)


def decode_frame(data: bytes, arrival: float, *,
                 key: bytes | None = None) -> tuple[BearingFrame, float]:
    """(frame stamped ``arrival - age`` on the receiver's clock, sender stamp). With
    ``key``, the frame must carry a valid tag.

    Raises `BadFrameError` with its `BadFrameReason` (SIZE, MAGIC, VERSION, FLAGS, AUTH,
    STAMP, CONTENT), message ``"<reason>: <detail>"``.
    """
    bad = BadFrameError.because
    if len(data) < HEADER.size:
        raise bad(BadFrameReason.SIZE, f"{len(data)} bytes is shorter than the header")
    magic, version, flags, n, seq, stamp, age = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise bad(BadFrameReason.MAGIC, f"{magic!r}")
    if version != VERSION:
        raise bad(BadFrameReason.VERSION, f"{version} (this receiver reads {VERSION})")
    if flags & ~FLAG_TAG:
        raise bad(BadFrameReason.FLAGS, f"0x{flags:02x}")
    body = HEADER.size + 16 * n
    if len(data) != body + (TAG_SIZE if flags & FLAG_TAG else 0):
        raise bad(BadFrameReason.SIZE, f"{len(data)} bytes for {n} features"
                                       f"{' and a tag' if flags & FLAG_TAG else ''}")
    if key is not None:
        if not flags & FLAG_TAG:
            raise bad(BadFrameReason.AUTH, "no authentication tag")
        if not hmac.compare_digest(_tag(key, data[:body]), data[body:]):
            raise bad(BadFrameReason.AUTH, "wrong authentication tag")
    if not (math.isfinite(stamp) and math.isfinite(age) and age >= 0.0):
        raise bad(BadFrameReason.STAMP, f"stamp {stamp}, age {age}")
    ids = np.frombuffer(data, dtype="<i8", count=n, offset=HEADER.size)
    bearings = np.frombuffer(data, dtype="<f8", count=n, offset=HEADER.size + 8 * n)
    try:
        frame = BearingFrame.create(ids, bearings, stamp=arrival - age, seq=seq)
    except BadFrameError as exc:
        raise bad(BadFrameReason.CONTENT, str(exc)) from None
    return frame, stamp


#: How `BearingUdpSource.reason` words each kind of rejected datagram (the keys of its
#: `RejectTally`: the guard's verdicts, and ``bad_auth`` / ``bad`` for bad packets).
UNAUTHENTICATED, MALFORMED = "bad_auth", "bad"
_REJECTED = {FOREIGN: "from a foreign sender", REGRESSION: "with a regressing seq from",
             DUPLICATE: "with a duplicate seq from",
             UNAUTHENTICATED: "unauthenticated from", MALFORMED: "malformed from"}


def describe_rejections(by_reason: dict[str, Counter], window: float) -> str:
    """"bearing frames rejected: 40 from a foreign sender 127.0.0.1:5555 in the last 1 s"
    for a `RejectTally.by_reason` result."""
    parts = []
    for reason, senders in sorted(by_reason.items(), key=lambda kv: -sum(kv[1].values())):
        n = sum(senders.values())
        named = [a for a, _ in senders.most_common() if a is not None]
        if reason == FOREIGN and len(named) > 1:
            many = f"{len(named)}{'+' if None in senders else ''}"  # unnamed beyond the cap
            who = f"from {many} foreign senders ({', '.join(named[:3])}" \
                  f"{', ...' if len(named) > 3 else ''})"
        else:
            who = _REJECTED.get(reason, reason) + (f" {named[0]}" if named else "")
            if len(named) > 1:
                who += f" and {len(named) - 1} more"
        parts.append(f"{n} {who}")
    return f"bearing frames rejected: {', '.join(parts)} in the last {window:g} s"


class BearingUdpSource(BearingSource):
    """Receives bearing frames on a UDP socket; `poll` returns the newest frame of the
    pinned sender, never blocks. Guard rules and counters: the module docstring.

    clock: the consuming loop's clock (s), used to stamp arrivals and time the guard.
    status: ``"waiting"`` (no frame taken yet), ``"ok"``, ``"rejecting"`` (too many
    datagrams dropped in ``reject_window``: no frame is handed out; `reason` says which).
    """

    def __init__(self, config: BearingUdpConfig | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.config = config or BearingUdpConfig()
        self.clock = clock
        self.counters: Counter = Counter()
        self.bad: Counter[BadFrameReason] = Counter()   # bad packets by reason
        self.last_arrival: float | None = None
        self.guard = SenderGuard(sender=self.config.sender_address,
                                 sender_timeout=self.config.sender_timeout,
                                 counters=self.counters)
        self.rejected = RejectTally(self.config.reject_window)
        self._key = self.config.auth_key
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((self.config.host, self.config.port))
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]
        self._rx = DropCountingReceiver(self._sock)
        self._status = "waiting"
        self._reason = f"no bearing frame taken yet on {self.config.host}:{self.port}"

    @property
    def status(self) -> str:
        return self._status

    @property
    def reason(self) -> str:
        return self._reason

    def _recv(self) -> tuple[bytes, Address]:
        data, address = self._rx.recvfrom(65536)
        if self._rx.drops:
            self.counters["socket_drops"] = self._rx.drops
        return data, address

    def poll(self) -> BearingFrame | None:
        newest = None
        for _ in range(self.config.max_packets_per_poll):
            try:
                data, address = self._recv()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.counters["socket_errors"] += 1
                break
            arrival = self.clock()
            try:
                frame, _ = decode_frame(data, arrival, key=self._key)
            except BadFrameError as exc:
                self._count_bad(exc.reason, arrival, address)
                continue
            verdict = self.guard.admit(address, frame.seq, arrival)
            if verdict is not None:
                self.rejected.add(arrival, verdict, address)
                continue
            if newest is not None:
                self.counters["superseded"] += 1
            newest = frame
            self.counters["frames"] += 1
            self.last_arrival = arrival
        return self._judge(newest)

    def _count_bad(self, reason: BadFrameReason, arrival: float, address: Address) -> None:
        self.bad[reason] += 1
        self.counters["bad"] += 1
        self.counters[f"bad_{reason.value}"] += 1
        auth = reason is BadFrameReason.AUTH
        self.rejected.add(arrival, UNAUTHENTICATED if auth else MALFORMED, address)

    def bad_frame_counts(self) -> dict[BadFrameReason, int]:
        return dict(self.bad)

    def _judge(self, newest: BearingFrame | None) -> BearingFrame | None:
        """Withhold frames while the rejections of the window reach ``max_rejected``."""
        now = self.clock()
        by_reason = self.rejected.by_reason(now)
        n = sum(sum(c.values()) for c in by_reason.values())
        if n >= self.config.max_rejected:
            reason = describe_rejections(by_reason, self.config.reject_window)
            if self._status != "rejecting":
                log.warning("%s: holding (max_rejected %d)", reason, self.config.max_rejected)
            self._status, self._reason = "rejecting", reason
            if newest is not None:
                self.counters["withheld"] += 1
            return None
        if self._status == "rejecting":
            log.info("bearing frames: rejections below max_rejected again (%d in %g s)",
                     n, self.config.reject_window)
            self._status, self._reason = "waiting", "no frame taken since the rejections"
        if newest is not None:
            self._status, self._reason = "ok", ""
        return newest

    @property
    def sender(self) -> str:
        """The pinned sender, "HOST:PORT" ("none" before the first frame)."""
        return format_address(self.guard.pinned)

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
    """Sends bearing frames to a `BearingUdpSource` (default 127.0.0.1:BEARING_UDP_PORT);
    key: the shared secret tagging every frame (None: untagged)."""

    def __init__(self, host: str = "127.0.0.1", port: int = BEARING_UDP_PORT, *,
                 key: bytes | None = None):
        super().__init__(host, port)
        self._key = key

    def send(self, frame: BearingFrame, age: float = 0.0) -> bool:
        """Send one frame; False (counted) when the datagram could not be sent."""
        return self.send_bytes(encode_frame(frame, age, key=self._key))
