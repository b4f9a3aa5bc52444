"""Simulator-only ground-truth pose stream over loopback UDP (``tt1d hil --camera rendered``).

The HIL simulator process (`hil_sim.can_node` ``--truth-udp``, `hil_sim.mavlink_vehicle`
``--truth-udp``) sends its true pose; the simulated camera in the controller process
(`hil_sim.render.RenderedCamera`) renders the image of that pose. It exists only
because the rendered camera stands in for a real camera on the robot: nothing of the
firmware (estimator, controller, supervisor, drivers) reads it, and a field robot has
no such stream. Bind it to 127.0.0.1 only.

Wire format, version 1 (one pose per datagram, little-endian, exactly 44 bytes)::

    offset size  field
    0      4     magic     b"TT1T"
    4      1     version   1
    5      3     reserved  zero
    8      4     seq       sender sequence number (u32, increasing)
    12     8     t         sender's simulated time, s (f64)
    20     8     x         m   } the paper's frame (docs/conventions.md):
    28     8     z         m   } the target at the origin, heading 0
    36     8     phi       rad }

Anything else (size, magic, version, reserved bytes, non-finite numbers) is counted by
reason in `TruthPoseReceiver.counters` and dropped. The receiver pins one sender, as the
bearing frames do (`drivers.datagram_guard.SenderGuard`): datagrams from another sender
(``foreign_sender``) or not newer (by ``seq``) than the last one taken
(``seq_duplicates``, ``seq_regressions``) are dropped and counted; a sender silent for
more than ``sender_timeout`` s is replaced by the next (``sender_changes``: a restarted
simulator).
"""

from __future__ import annotations

import math
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable

from drivers.bearing_udp import DatagramSender
from drivers.datagram_guard import SenderGuard
from hil_sim.cli_args import LOOPBACK

MAGIC = b"TT1T"
VERSION = 1
PACKET = struct.Struct("<4sB3sIdddd")


class BadTruthPacket(ValueError):
    """A datagram that is not a truth pose; ``reason``: size, magic, version, reserved,
    non_finite."""

    def __init__(self, reason: str, detail: str):
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


def encode_pose(seq: int, t: float, pose) -> bytes:
    """One datagram. Raises ValueError on a non-finite time or pose."""
    x, z, phi = (float(p) for p in pose)
    if not all(math.isfinite(v) for v in (t, x, z, phi)):
        raise ValueError(f"truth pose must be finite, got t={t} pose={pose}")
    return PACKET.pack(MAGIC, VERSION, b"\0\0\0", int(seq) & 0xFFFFFFFF, float(t), x, z, phi)


def decode_pose(data: bytes) -> tuple[int, float, tuple[float, float, float]]:
    """(seq, t, (x, z, phi)); raises `BadTruthPacket`."""
    if len(data) != PACKET.size:
        raise BadTruthPacket("size", f"{len(data)} bytes, expected {PACKET.size}")
    magic, version, reserved, seq, t, x, z, phi = PACKET.unpack(data)
    if magic != MAGIC:
        raise BadTruthPacket("magic", repr(magic))
    if version != VERSION:
        raise BadTruthPacket("version", str(version))
    if reserved != b"\0\0\0":
        raise BadTruthPacket("reserved", reserved.hex())
    if not all(math.isfinite(v) for v in (t, x, z, phi)):
        raise BadTruthPacket("non_finite", f"t={t} pose=({x}, {z}, {phi})")
    return int(seq), float(t), (float(x), float(z), float(phi))


class TruthPoseSender(DatagramSender):
    """Sends the simulator's true pose (never raises on a missing receiver)."""

    def __init__(self, host: str, port: int):
        if host not in LOOPBACK:
            raise ValueError(f"the true-pose stream is loopback only, got host {host!r}")
        super().__init__(host, port)
        self.seq = 0

    def send(self, t: float, pose) -> bool:
        data = encode_pose(self.seq, t, pose)
        self.seq += 1
        return self.send_bytes(data)


class TruthPoseReceiver:
    """Non-blocking receiver; ``pose()`` is the ``pose_fn`` of a `RenderedCamera`.

    pose() drains the socket (at most ``max_packets`` datagrams) and returns the newest
    pose (x m, z m, phi rad) of the pinned sender, or None before the first one and when
    none arrived for ``timeout`` s on ``clock`` (a dead simulator: the camera then gives
    no frames and the loop holds on frame age instead of seeing a frozen world).
    sender_timeout (s): silence of the pinned sender after which another is taken."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, timeout: float = 0.5,
                 clock: Callable[[], float] = time.monotonic, max_packets: int = 1024,
                 sender_timeout: float = 1.0):
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be finite and > 0 s, got {timeout}")
        if host not in LOOPBACK:
            raise ValueError(f"the true-pose stream is loopback only, got host {host!r}")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, int(port)))
        self._sock.setblocking(False)
        self.port = int(self._sock.getsockname()[1])
        self.timeout = float(timeout)
        self.clock = clock
        self.max_packets = int(max_packets)
        self.counters: Counter = Counter()
        self.guard = SenderGuard(sender_timeout=sender_timeout, counters=self.counters)
        self.last: tuple[int, float, tuple[float, float, float]] | None = None
        self._last_arrival = -math.inf

    def pose(self) -> tuple[float, float, float] | None:
        for _ in range(self.max_packets):
            try:
                data, address = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.counters["socket_error"] += 1
                break
            try:
                seq, t, pose = decode_pose(data)
            except BadTruthPacket as exc:
                self.counters["bad"] += 1
                self.counters[f"bad_{exc.reason}"] += 1
                continue
            arrival = self.clock()
            if self.guard.admit(address, seq, arrival) is not None:
                continue
            self.last = (seq, t, pose)
            self._last_arrival = arrival
            self.counters["poses"] += 1
        if self.last is None or self.clock() - self._last_arrival > self.timeout:
            return None
        return self.last[2]

    def close(self) -> None:
        self._sock.close()
