"""Who may send datagrams to a receiver, and in what order (the bearing frames of
`drivers.bearing_udp` and the simulator's true-pose stream `hil_sim.truth_udp`).

* `SenderGuard`: one sender pinned per run, a sequence check on it, counted rejections;
* `RejectTally`: the datagrams rejected in a sliding window, by reason and sender, to
  decide when a receiver stops trusting its input and to say why;
* `read_key_file`: a shared secret (hex or raw bytes) for authentication tags.

Pure: time (s) comes in as an argument; no sockets. Counters go to a caller's
`collections.Counter` under the keys listed in `SenderGuard`.
"""

from __future__ import annotations

import math
import re
from collections import Counter, deque
from pathlib import Path

Address = tuple[str, int]

SEQ_MODULUS = 1 << 32
"""Sequence numbers are u32 and wrap (serial-number arithmetic, RFC 1982)."""

FOREIGN = "foreign_sender"
REGRESSION = "seq_regressions"
DUPLICATE = "seq_duplicates"


def seq_delta(seq: int, last: int) -> int:
    """``seq - last`` modulo 2**32, in [-2**31, 2**31): > 0 newer, 0 the same, < 0 older."""
    d = (int(seq) - int(last)) % SEQ_MODULUS
    return d - SEQ_MODULUS if d >= SEQ_MODULUS // 2 else d


def format_address(address: Address | None) -> str:
    return "none" if address is None else f"{address[0]}:{address[1]}"


class SenderGuard:
    """Admits datagrams of one sender with an increasing sequence number.

    The first datagram pins its sender, or ``sender`` (host, port) is pinned from the
    start. Then, by ``admit(address, seq, now)``:

    * another address: rejected (``foreign_sender``), unless no ``sender`` was configured
      and the pinned one has been silent (nothing admitted) for more than
      ``sender_timeout`` s: the new address is pinned (``sender_changes``; a restarted
      sender on a new ephemeral port);
    * the pinned address, seq not newer than the last admitted: rejected
      (``seq_duplicates``, ``seq_regressions``), unless the sender was silent for more
      than ``sender_timeout`` s: a restart, admitted (``seq_restarts``);
    * seq newer by more than one: admitted, ``seq_gaps`` (+1) and ``seq_missing`` (the
      datagrams skipped) counted.

    Only the pinned sender's sequence is kept (bounded state under a flood of senders).
    """

    def __init__(self, *, sender: Address | None = None, sender_timeout: float = 1.0,
                 counters: Counter | None = None):
        if not (math.isfinite(sender_timeout) and sender_timeout > 0.0):
            raise ValueError(f"sender_timeout must be finite and > 0 s, got {sender_timeout}")
        self.configured = None if sender is None else (str(sender[0]), int(sender[1]))
        self.sender_timeout = float(sender_timeout)
        self.counters = Counter() if counters is None else counters
        self.pinned: Address | None = self.configured
        self.last_seq: int | None = None
        self.last_admitted: float | None = None

    def silent(self, now: float) -> bool:
        """The pinned sender has admitted nothing for more than ``sender_timeout`` s."""
        return (self.last_admitted is not None
                and now - self.last_admitted > self.sender_timeout)

    def admit(self, address: Address, seq: int, now: float) -> str | None:
        """None: admitted; else the reason (a counter key) it was rejected, counted."""
        address = (str(address[0]), int(address[1]))
        if self.pinned is None:
            self.pinned = address
        elif address != self.pinned:
            if self.configured is not None or not self.silent(now):
                return self._reject(FOREIGN)
            self.pinned, self.last_seq = address, None
            self.counters["sender_changes"] += 1
        if self.last_seq is not None:
            d = seq_delta(seq, self.last_seq)
            if d <= 0:
                if not self.silent(now):
                    return self._reject(DUPLICATE if d == 0 else REGRESSION)
                self.counters["seq_restarts"] += 1
            elif d > 1:
                self.counters["seq_gaps"] += 1
                self.counters["seq_missing"] += d - 1
        self.last_seq = int(seq) % SEQ_MODULUS
        self.last_admitted = float(now)
        return None

    def _reject(self, reason: str) -> str:
        self.counters[reason] += 1
        return reason


class RejectTally:
    """Rejected datagrams of the last ``window`` s, by reason and sender, in ``buckets``
    time buckets (the window is exact to one bucket, window / buckets s). At most
    ``max_senders`` distinct senders are kept per bucket and reason (the rest are
    counted, unnamed): bounded memory under a flood from many ports."""

    def __init__(self, window: float = 1.0, buckets: int = 10, max_senders: int = 8):
        if not (math.isfinite(window) and window > 0.0):
            raise ValueError(f"window must be finite and > 0 s, got {window}")
        self.window = float(window)
        self.buckets = int(buckets)
        self.width = self.window / self.buckets
        self.max_senders = int(max_senders)
        # (bucket index, {reason: Counter of senders (None: not named)})
        self._buckets: deque[tuple[int, dict[str, Counter]]] = deque()

    def _expire(self, now: float) -> int:
        k = math.floor(now / self.width)
        while self._buckets and self._buckets[0][0] <= k - self.buckets:
            self._buckets.popleft()
        return k

    def add(self, now: float, reason: str, sender: Address | None = None) -> None:
        k = self._expire(now)
        if not self._buckets or self._buckets[-1][0] < k:
            self._buckets.append((k, {}))
        senders = self._buckets[-1][1].setdefault(reason, Counter())
        key = None if sender is None else format_address(sender)
        if key is not None and key not in senders and len(senders) >= self.max_senders:
            key = None
        senders[key] += 1

    def by_reason(self, now: float) -> dict[str, Counter]:
        """{reason: Counter of senders ("HOST:PORT"; None: not named)} of the window."""
        self._expire(now)
        out: dict[str, Counter] = {}
        for _, reasons in self._buckets:
            for reason, senders in reasons.items():
                out.setdefault(reason, Counter()).update(senders)
        return out

    def total(self, now: float) -> int:
        return sum(sum(c.values()) for c in self.by_reason(now).values())


# ----------------------------------------------------------------------------- keys
MIN_KEY_BYTES = 16
"""Shortest secret accepted, bytes (32 recommended: the HMAC-SHA256 block is 64)."""
MAX_KEY_FILE_BYTES = 4096
_HEX_TEXT = re.compile(rb"[0-9a-fA-F\s]+")


class KeyFileError(ValueError):
    """A key file that cannot be used (the message names the file, never its content)."""


def parse_key(data: bytes, source: str = "key") -> bytes:
    """Key file content -> secret: hex digits (whitespace ignored) are decoded, anything
    else is the raw bytes. Raises `KeyFileError`."""
    if _HEX_TEXT.fullmatch(data):
        digits = b"".join(data.split())
        if len(digits) % 2:
            raise KeyFileError(f"{source}: an odd number of hex digits ({len(digits)})")
        key = bytes.fromhex(digits.decode("ascii"))
    else:
        key = bytes(data)
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"{source}: the key is {len(key)} bytes, at least "
                           f"{MIN_KEY_BYTES} are needed (32 recommended)")
    return key


def read_key_file(path) -> bytes:
    """The secret in the file at ``path`` (hex or raw, `parse_key`); raises `KeyFileError`
    (unreadable, larger than `MAX_KEY_FILE_BYTES`, too short, bad hex)."""
    text = str(path)
    if "\0" in text or not text:
        raise KeyFileError("key file: the path is empty or contains a NUL character")
    p = Path(text)
    try:
        with open(p, "rb") as fh:
            data = fh.read(MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise KeyFileError(f"cannot read the key file {text}: {exc.strerror or exc}") from None
    if len(data) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"key file {text}: larger than {MAX_KEY_FILE_BYTES} bytes")
    return parse_key(data, f"key file {text}")
