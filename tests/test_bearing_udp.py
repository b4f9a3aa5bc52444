"""Bearing frames over loopback UDP (drivers.bearing_udp)."""

from __future__ import annotations

import hashlib
import hmac
import math
import select
import socket
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from drivers.bearing_udp import (
    HEADER,
    MAGIC,
    MAX_FEATURES,
    TAG_SIZE,
    BearingUdpSender,
    BearingUdpSource,
    decode_frame,
    encode_frame,
)
from drivers.config import BearingUdpConfig
from firmware_py.core.frames import BadFrameError, BearingFrame


class FakeClock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


@given(st.lists(st.integers(-2**62, 2**62), unique=True, max_size=50),
       st.floats(-1e6, 1e6), st.integers(0, 2**32 - 1), st.floats(0, 10))
def test_roundtrip(ids, stamp, seq, age):
    rng = np.random.default_rng(len(ids))
    brg = rng.uniform(-math.pi, math.pi, len(ids))
    frame = BearingFrame.create(ids, brg, stamp=stamp, seq=seq)
    data = encode_frame(frame, age=age)
    assert len(data) == 24 + 16 * len(ids)
    back, sender_stamp = decode_frame(data, arrival=500.0)
    assert back.ids.tolist() == frame.ids.tolist()
    assert np.array_equal(back.bearings, frame.bearings)
    assert back.seq == seq and sender_stamp == stamp
    assert back.stamp == pytest.approx(500.0 - age, abs=1e-6)  # f32 age


def test_layout_is_documented_little_endian():
    frame = BearingFrame.create([7, 9], [0.5, -0.25], stamp=1.5, seq=3)
    data = encode_frame(frame, age=0.25)
    assert data[:4] == b"TT1B" and data[4] == 1 and data[5] == 0
    assert struct.unpack_from("<HIdf", data, 6) == (2, 3, 1.5, 0.25)
    assert struct.unpack_from("<2q2d", data, 24) == (7, 9, 0.5, -0.25)


def test_tagged_layout_is_the_documented_hmac():
    key = bytes(range(32))
    frame = BearingFrame.create([7, 9], [0.5, -0.25], stamp=1.5, seq=3)
    data = encode_frame(frame, age=0.25, key=key)
    body = encode_frame(frame, age=0.25)
    assert TAG_SIZE == 32 and len(data) == 24 + 16 * 2 + 32 and data[5] == 0x01
    assert data[6:-32] == body[6:]                   # the same frame, flags bit 0 set
    assert data[-32:] == hmac.new(key, data[:-32], hashlib.sha256).digest()
    back, _ = decode_frame(data, 10.0, key=key)
    assert back.ids.tolist() == [7, 9] and back.seq == 3
    back, _ = decode_frame(data, 10.0)               # no key: the tag is ignored
    assert back.ids.tolist() == [7, 9]


def test_the_largest_tagged_frame_fits_one_datagram():
    n = MAX_FEATURES
    big = BearingFrame.create(np.arange(n), np.zeros(n), stamp=0.0)
    assert len(encode_frame(big, key=b"k" * 32)) <= 65507


def test_nan_bearings_are_dropouts():
    data = HEADER.pack(MAGIC, 1, 0, 2, 1, 0.0, 0.0) + struct.pack("<2q2d", 1, 2, 0.1, math.nan)
    frame, _ = decode_frame(data, arrival=0.0)
    assert frame.ids.tolist() == [1]


def _good():
    return encode_frame(BearingFrame.create([1, 2], [0.1, 0.2], stamp=0.0, seq=1))


@pytest.mark.parametrize("data,reason", [
    (b"", "size"),
    (b"TT1B", "size"),
    (b"XXXX" + _good()[4:], "magic"),
    (_good()[:4] + b"\x02" + _good()[5:], "version"),
    (_good()[:5] + b"\x02" + _good()[6:], "flags"),
    (_good()[:5] + b"\x01" + _good()[6:], "size"),      # flags say a tag follows: none
    (_good()[:-1], "size"),
    (_good() + b"\x00", "size"),
    (HEADER.pack(MAGIC, 1, 0, 0, 1, math.nan, 0.0), "stamp"),
    (HEADER.pack(MAGIC, 1, 0, 0, 1, 0.0, -1.0), "stamp"),
    (HEADER.pack(MAGIC, 1, 0, 2, 1, 0.0, 0.0) + struct.pack("<2q2d", 5, 5, 0.1, 0.2), "content"),
])
def test_bad_packets_raise_bad_frame_error_with_reason(data, reason):
    with pytest.raises(BadFrameError, match=f"^{reason}:"):
        decode_frame(data, arrival=0.0)


def test_encode_refuses_bad_age_and_oversize():
    frame = BearingFrame.create([1], [0.0], stamp=0.0)
    with pytest.raises(ValueError):
        encode_frame(frame, age=-1.0)
    with pytest.raises(ValueError):
        encode_frame(frame, age=math.nan)
    big = BearingFrame.create(np.arange(MAX_FEATURES + 1), np.zeros(MAX_FEATURES + 1), stamp=0.0)
    with pytest.raises(ValueError):
        encode_frame(big)


@pytest.fixture
def source():
    clock = FakeClock()
    src = BearingUdpSource(BearingUdpConfig(port=0), clock=clock)
    src.fake_clock = clock
    yield src
    src.close()


def test_source_returns_newest_and_stamps_on_its_clock(source):
    tx = BearingUdpSender("127.0.0.1", source.port)
    try:
        assert source.poll() is None
        for k in range(3):
            tx.send(BearingFrame.create([1, 2, 3], [0.1 * k, 0.2, 0.3], stamp=999.0, seq=k),
                    age=0.5)
        select.select([source._sock], [], [], 2.0)
        frame = None
        for _ in range(100):  # all three datagrams are queued on loopback
            got = source.poll()
            frame = got or frame
            if source.counters["frames"] == 3:
                break
            select.select([source._sock], [], [], 0.1)
        assert frame.seq == 2 and frame.bearings[0] == pytest.approx(0.2)
        assert frame.stamp == pytest.approx(100.0 - 0.5)
        assert source.poll() is None
    finally:
        tx.close()


def test_source_counts_bad_packets_and_keeps_going(source):
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        raw.sendto(b"garbage", ("127.0.0.1", source.port))
        raw.sendto(b"XXXX" + _good()[4:], ("127.0.0.1", source.port))
        raw.sendto(_good(), ("127.0.0.1", source.port))
        frame = None
        for _ in range(100):
            select.select([source._sock], [], [], 0.1)
            frame = source.poll() or frame
            if frame is not None and source.counters["bad"] == 2:
                break
        assert frame is not None and frame.ids.tolist() == [1, 2]
        assert source.counters["bad"] == 2
        assert source.counters["bad_size"] == 1 and source.counters["bad_magic"] == 1
    finally:
        raw.close()


def test_sender_without_listener_does_not_raise():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tx = BearingUdpSender("127.0.0.1", port)
    try:
        frame = BearingFrame.create([1], [0.0], stamp=0.0)
        for _ in range(3):
            tx.send(frame)  # may be refused (ICMP) on loopback: counted, never raised
        assert tx.sent + tx.errors == 3
    finally:
        tx.close()


def test_config_validation():
    with pytest.raises(ValidationError):
        BearingUdpConfig(port=70000)
    with pytest.raises(ValidationError):
        BearingUdpConfig(extra=1)
    for bad in ({"sender": "localhost:5000"}, {"sender": "127.0.0.1"},
                {"sender": "127.0.0.256:1"}, {"sender": "127.0.0.1:0"},
                {"sender": "127.0.0.1:65536"}, {"sender_timeout": math.inf},
                {"sender_timeout": math.nan}, {"sender_timeout": 0.0},
                {"reject_window": math.inf}, {"max_rejected": 0}, {"host": "127.0.0.1\0"},
                {"host": "h" * 254}, {"auth_key_file": ""}, {"auth_key_file": "k\0ey"}):
        with pytest.raises(ValidationError):
            BearingUdpConfig(**bad)
    cfg = BearingUdpConfig(sender=" 127.000.0.1:05000 ")
    assert cfg.sender == "127.0.0.1:5000" and cfg.sender_address == ("127.0.0.1", 5000)
    assert BearingUdpConfig().sender_address is None and BearingUdpConfig().auth_key is None


def test_source_on_a_busy_port_raises_oserror(source):
    with pytest.raises(OSError):
        BearingUdpSource(BearingUdpConfig(port=source.port))
