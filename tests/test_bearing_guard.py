"""Who may send bearing frames and true poses: sender pinning, the sequence check, the
hold past ``max_rejected``, HMAC tags and key files (drivers.datagram_guard,
drivers.bearing_udp, hil_sim.truth_udp)."""

from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import time

import pytest
from test_loop_support import Rig, ScriptedController, frame

from drivers.bearing_udp import BearingUdpSender, BearingUdpSource, decode_frame, encode_frame
from drivers.config import BearingUdpConfig
from firmware_py.core.frames import BadFrameError
from firmware_py.core.schema import ConfigError, validate
from firmware_py.runtime.phases import Phase

SPOOF_SEQ = 0xFFFFFFFF
KEY = bytes(range(32))


class FakeClock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


class Peer:
    """A UDP socket bound to 127.0.0.1 (its own port) sending to ``port``."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.address = self.sock.getsockname()
        self.to = ("127.0.0.1", port)

    @property
    def name(self) -> str:
        return f"{self.address[0]}:{self.address[1]}"

    def send(self, seq: int, *, offset: float = 0.0, key: bytes | None = None,
             stamp: float = 0.0) -> None:
        f = frame(stamp, seq=seq, offset=offset)
        self.sock.sendto(encode_frame(f) if key is None else encode_frame(f, key=key), self.to)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def peers():
    made = []

    def make(port):
        made.append(Peer(port))
        return made[-1]

    yield make
    for p in made:
        p.close()


def make_source(**kw) -> BearingUdpSource:
    src = BearingUdpSource(BearingUdpConfig(port=0, **kw), clock=FakeClock())
    return src


def drain(src: BearingUdpSource, handled: int, timeout: float = 2.0) -> list:
    """Poll until ``handled`` datagrams were taken or dropped in all (bounded wait);
    returns the frames poll handed out."""
    out, deadline = [], time.monotonic() + timeout
    keys = ("frames", "bad", "foreign_sender", "seq_regressions", "seq_duplicates")
    while sum(src.counters[k] for k in keys) < handled and time.monotonic() < deadline:
        select.select([src._sock], [], [], 0.05)
        f = src.poll()
        if f is not None:
            out.append(f)
    f = src.poll()
    return out + ([f] if f is not None else [])


# ----------------------------------------------------------------------------- the spoof
def test_a_spoofer_beside_the_pinned_sender_is_never_taken_and_past_the_limit_named(peers):
    src = make_source()                          # defaults: max_rejected 10 in 1 s
    try:
        legit, spoof = peers(src.port), peers(src.port)
        legit.send(1)
        taken = drain(src, 1)
        assert [f.seq for f in taken] == [1]
        handled = 1
        for k in range(4):                       # 4 legit frames, 8 spoofed: below the limit
            legit.send(2 + k)
            spoof.send(SPOOF_SEQ, offset=3.0)
            spoof.send(SPOOF_SEQ, offset=3.0)
            handled += 3
            taken += drain(src, handled)
        assert taken and all(f.seq != SPOOF_SEQ for f in taken)
        assert [f.seq for f in taken][-1] == 5 and src.sender == legit.name
        assert src.counters["foreign_sender"] == 8 and src.status == "ok"
        for _ in range(2):                       # the 9th and 10th spoofed frame: hold
            spoof.send(SPOOF_SEQ, offset=3.0)
        legit.send(6)
        handled += 3
        assert all(f.seq != SPOOF_SEQ for f in drain(src, handled))
        assert src.counters["foreign_sender"] == 10
        assert src.status == "rejecting"
        assert src.reason == (f"bearing frames rejected: 10 from a foreign sender "
                              f"{spoof.name} in the last 1 s")
        legit.send(7)                            # the pinned sender's frames are withheld
        assert drain(src, handled + 1) == [] and src.counters["withheld"] >= 1
        src.clock.t += 1.2                       # the window passes: frames flow again
        legit.send(8)
        assert [f.seq for f in drain(src, handled + 2)] == [8] and src.status == "ok"
    finally:
        src.close()


def test_a_hold_of_the_loop_names_the_spoofer_instead_of_driving(peers):
    """FirmwareLoop with the real BearingUdpSource: a legit sender, then a spoofer."""
    rig = Rig(ScriptedController([(0.0, "position")]))
    src = BearingUdpSource(BearingUdpConfig(port=0), clock=rig.clock.now)
    rig.source = rig.loop.source = src
    legit, spoof = peers(src.port), peers(src.port)
    seqs = []

    def cycle(spoofed: int):
        now = rig.clock.now()
        rig.seq += 1
        legit.send(rig.seq, stamp=now)
        for _ in range(spoofed):
            spoof.send(SPOOF_SEQ, offset=3.0, stamp=now)
        select.select([src._sock], [], [], 1.0)
        res = rig.loop.run_cycle(now, now)
        seqs.append(None if rig.loop.frame is None else rig.loop.frame.seq)
        rig.clock.advance(rig.period)
        return res

    try:
        for _ in range(50):
            if cycle(0).phase is Phase.POSITION:
                break
        assert rig.loop.phases.phase is Phase.POSITION
        for _ in range(30):
            res = cycle(3)
            if res.phase is Phase.HOLD:
                break
        assert res.phase is Phase.HOLD
        cause = rig.loop.phases.history[-1].cause
        assert cause.startswith("stale frames")
        assert "(source rejecting: bearing frames rejected: " in cause
        assert f"from a foreign sender {spoof.name}" in cause
        assert SPOOF_SEQ not in seqs
        for _ in range(40):                      # the spoofer stops: the run resumes
            res = cycle(0)
            if res.phase is Phase.POSITION:
                break
        assert res.phase is Phase.POSITION and SPOOF_SEQ not in seqs
    finally:
        src.close()


# ----------------------------------------------------------------------------- sequence
def test_regressions_duplicates_and_gaps_are_counted_and_only_newer_frames_taken(peers):
    src = make_source()
    try:
        tx = peers(src.port)
        for seq in (10, 11, 11, 9, 14, 15, 3):
            tx.send(seq)
        taken = drain(src, 7)
        assert src.counters["frames"] == 4          # 10, 11, 14, 15
        assert taken[-1].seq == 15
        assert src.counters["seq_duplicates"] == 1 and src.counters["seq_regressions"] == 2
        assert src.counters["seq_gaps"] == 1 and src.counters["seq_missing"] == 2
        assert src.status == "ok"                   # 3 rejected < max_rejected
    finally:
        src.close()


def test_the_sequence_wraps_without_a_gap():
    from drivers.datagram_guard import SenderGuard, seq_delta

    assert seq_delta(0, SPOOF_SEQ) == 1 and seq_delta(SPOOF_SEQ, 5) == -6
    g = SenderGuard()
    a = ("127.0.0.1", 5000)
    assert g.admit(a, SPOOF_SEQ - 1, 0.0) is None
    assert g.admit(a, SPOOF_SEQ, 0.1) is None and g.admit(a, 0, 0.2) is None
    assert g.admit(a, SPOOF_SEQ, 0.3) == "seq_regressions"
    assert g.counters["seq_gaps"] == 0


def test_a_restarted_sender_is_pinned_after_sender_timeout_of_silence(peers):
    src = make_source(sender_timeout=1.0, max_rejected=100)
    try:
        old, new = peers(src.port), peers(src.port)
        for seq in (1, 2, 3):
            old.send(seq)
        drain(src, 3)
        src.clock.t += 0.5                           # new process, new port, seq from 0
        new.send(0)
        assert drain(src, 4) == [] and src.counters["foreign_sender"] == 1
        src.clock.t += 0.6                           # 1.1 s since the old sender's last
        new.send(1)
        assert [f.seq for f in drain(src, 5)] == [1]
        assert src.counters["sender_changes"] == 1 and src.sender == new.name
        old.send(4)                                  # the old one is foreign now
        assert drain(src, 6) == [] and src.counters["foreign_sender"] == 2
    finally:
        src.close()


def test_a_configured_sender_is_strict(peers):
    probe = BearingUdpSource(BearingUdpConfig(port=0), clock=FakeClock())
    port = probe.port
    probe.close()
    legit, other = peers(port), peers(port)
    src = BearingUdpSource(BearingUdpConfig(port=port, sender=legit.name, max_rejected=100),
                           clock=FakeClock())
    try:
        other.send(1)                               # first, but not the configured one
        legit.send(1)
        assert [f.seq for f in drain(src, 2)] == [1] and src.sender == legit.name
        src.clock.t += 10.0                         # silence does not open the door
        other.send(2)
        assert drain(src, 3) == []
        assert src.counters["foreign_sender"] == 2 and src.counters["sender_changes"] == 0
        legit.send(0)                               # the configured sender restarted
        assert [f.seq for f in drain(src, 4)] == [0] and src.counters["seq_restarts"] == 1
    finally:
        src.close()


def test_many_foreign_ports_stay_bounded_and_are_summarised():
    from drivers.bearing_udp import describe_rejections
    from drivers.datagram_guard import RejectTally

    tally = RejectTally(window=1.0, max_senders=4)
    for port in range(10000, 10100):
        tally.add(5.0, "foreign_sender", ("127.0.0.1", port))
    tally.add(5.0, "bad", ("127.0.0.1", 7))
    by = tally.by_reason(5.5)
    assert sum(by["foreign_sender"].values()) == 100 and len(by["foreign_sender"]) == 5
    text = describe_rejections(by, 1.0)
    assert text.startswith("bearing frames rejected: 100 from 4+ foreign senders (")
    assert text.endswith(", 1 malformed from 127.0.0.1:7 in the last 1 s")
    assert tally.total(6.2) == 0                  # older than the window


def test_kernel_receive_queue_drops_are_counted(peers):
    src = make_source(max_packets_per_poll=10_000)
    try:
        if not src._rx._ancillary:
            pytest.skip("no SO_RXQ_OVFL on this platform")
        src._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        tx = peers(src.port)
        for seq in range(1, 201):                   # far more than 4 kB of queue
            tx.send(seq)
        drain(src, 200, timeout=0.2)
        tx.send(1000)                               # the next datagram reports the drops
        drain(src, src.counters["frames"] + 1)
        assert src.counters["socket_drops"] > 0
        assert src.counters["socket_drops"] + src.counters["frames"] == 201
    finally:
        src.close()


# ----------------------------------------------------------------------------- HMAC
def test_tags_good_accepted_bad_missing_and_wrong_key_dropped(peers, tmp_path):
    key_file = tmp_path / "bearing.key"
    key_file.write_text(KEY.hex() + "\n")
    src = make_source(auth_key_file=str(key_file), max_rejected=100)
    try:
        tx = peers(src.port)
        tx.send(1, key=KEY)
        tx.send(2)                                  # no tag
        tx.send(3, key=bytes(32))                   # another key
        good = encode_frame(frame(0.0, seq=4), key=KEY)
        tampered = bytearray(good)
        tampered[30] ^= 1                           # one bit of the ids
        tx.sock.sendto(bytes(tampered), tx.to)
        taken = drain(src, 4)
        assert [f.seq for f in taken] == [1]
        assert src.counters["bad_auth"] == 3 and src.counters["frames"] == 1
        tx.send(5, key=KEY)
        assert [f.seq for f in drain(src, 5)] == [5]
    finally:
        src.close()


def test_decode_with_a_key_names_the_auth_problem():
    data = encode_frame(frame(0.0, seq=1))
    with pytest.raises(BadFrameError, match="^auth: no authentication tag"):
        decode_frame(data, 0.0, key=KEY)
    with pytest.raises(BadFrameError, match="^auth: wrong authentication tag"):
        decode_frame(encode_frame(frame(0.0, seq=1), key=b"x" * 32), 0.0, key=KEY)
    assert decode_frame(encode_frame(frame(0.0, seq=1), key=KEY), 0.0, key=KEY)[0].seq == 1


def test_a_keyed_sender_talks_to_a_keyed_source(tmp_path):
    (tmp_path / "k").write_bytes(b"a raw secret of more than sixteen bytes")
    src = make_source(auth_key_file=str(tmp_path / "k"))
    tx = BearingUdpSender("127.0.0.1", src.port, key=b"a raw secret of more than sixteen bytes")
    try:
        tx.send(frame(0.0, seq=1))
        assert [f.seq for f in drain(src, 1)] == [1] and src.counters["bad"] == 0
    finally:
        tx.close()
        src.close()


@pytest.mark.parametrize("content,message", [
    (b"", "the key is 0 bytes, at least 16"),
    (b"   \n", "the key is 0 bytes, at least 16"),
    (b"abc", "an odd number of hex digits (3)"),
    (b"0011", "the key is 2 bytes, at least 16"),
    (b"x" * 5000, "larger than 4096 bytes"),
])
def test_key_file_problems_are_config_errors_naming_the_key(tmp_path, content, message):
    path = tmp_path / "bearing.key"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as info:
        validate(BearingUdpConfig, {"auth_key_file": str(path)}, "tt1d.yaml")
    (problem,) = info.value.problems
    assert problem.startswith(f"auth_key_file: key file {path}: ") and message in problem


def test_key_files_hex_raw_missing_and_never_shown(tmp_path):
    hexed = tmp_path / "hex.key"
    hexed.write_text(" ".join(f"{b:02X}" for b in KEY) + "\n")
    cfg = BearingUdpConfig(auth_key_file=str(hexed))
    assert cfg.auth_key == KEY
    assert KEY.hex() not in repr(cfg) and KEY.hex() not in str(cfg.model_dump())
    raw = tmp_path / "raw.key"
    raw.write_bytes(b"\x00\xff" * 16)
    assert BearingUdpConfig(auth_key_file=str(raw)).auth_key == b"\x00\xff" * 16
    with pytest.raises(ConfigError, match="auth_key_file: cannot read the key file .*nope"):
        validate(BearingUdpConfig, {"auth_key_file": str(tmp_path / "nope")}, "tt1d.yaml")


def test_the_hil_simulator_gets_the_key_file_path_not_the_key(tmp_path):
    from firmware_py.app.config import validate_config
    from firmware_py.app.hil.controller_config import controller_config_data, patch_config
    from firmware_py.app.hil.simulator_command import simulator_args
    from hil_sim.scenario import Scenario

    (tmp_path / "k").write_text(KEY.hex())
    for transport in ("can", "mavlink"):
        sc = Scenario(transport=transport, time_scale=5.0, seed=11)
        data, src = controller_config_data(sc, None)
        data = patch_config(data, sc, bearing_port=40001, mavlink_port=40002, can_port=40003)
        data["transport"]["bearing_udp"]["auth_key_file"] = str(tmp_path / "k")
        args = simulator_args(sc, validate_config(data, src), tmp_path, bearing_port=40001,
                              mavlink_port=40002, record=None)
        assert args[-2:] == ["--bearing-key-file", str(tmp_path / "k")]
        assert KEY.hex() not in " ".join(args)


@pytest.mark.hil
def test_the_vehicle_simulator_tags_frames_with_its_key_file(tmp_path):
    key = tmp_path / "k"
    key.write_text(KEY.hex())
    src = BearingUdpSource(BearingUdpConfig(port=0, auth_key_file=str(key)))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the vehicle's MAVLink peer
    sink.bind(("127.0.0.1", 0))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "hil_sim.mavlink_vehicle",
           "--connection", f"udpout:127.0.0.1:{sink.getsockname()[1]}",
           "--bearings-out", f"127.0.0.1:{src.port}", "--bearing-key-file", str(key),
           "--duration", "20"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        got, deadline = None, time.monotonic() + 20.0
        while got is None and time.monotonic() < deadline and proc.poll() is None:
            select.select([src._sock], [], [], 0.2)
            got = src.poll()
        assert got is not None, proc.stderr.read().decode() if proc.poll() is not None else ""
        assert src.counters["bad"] == 0
    finally:
        proc.terminate()
        proc.wait(10)
        sink.close()
        src.close()
    bad = subprocess.run([*cmd[:-2], "--bearing-key-file", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=60, env=env)
    assert bad.returncode == 2 and "cannot read the key file" in bad.stderr
    assert KEY.hex() not in bad.stderr


# ----------------------------------------------------------------------------- true pose
def test_the_true_pose_stream_pins_its_sender_and_checks_the_sequence():
    from hil_sim.truth_udp import TruthPoseReceiver, encode_pose

    now = [0.0]
    rx = TruthPoseReceiver(timeout=5.0, clock=lambda: now[0], sender_timeout=1.0)
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))

    def pump(n):
        deadline = time.monotonic() + 2.0
        while sum(rx.counters[k] for k in ("poses", "foreign_sender", "seq_regressions",
                                            "seq_duplicates")) < n and \
                time.monotonic() < deadline:
            select.select([rx._sock], [], [], 0.05)
            rx.pose()
        return rx.pose()

    try:
        for seq, x in ((5, 1.0), (3, 9.0), (5, 9.0), (8, 2.0)):
            a.sendto(encode_pose(seq, 0.0, (x, 0.0, 0.0)), ("127.0.0.1", rx.port))
        b.sendto(encode_pose(SPOOF_SEQ, 0.0, (7.0, 7.0, 7.0)), ("127.0.0.1", rx.port))
        assert pump(5) == (2.0, 0.0, 0.0)
        assert rx.counters["poses"] == 2 and rx.counters["foreign_sender"] == 1
        assert rx.counters["seq_regressions"] == 1 and rx.counters["seq_duplicates"] == 1
        assert rx.counters["seq_gaps"] == 1
        now[0] = 1.5                                # a's simulator died; b restarts
        b.sendto(encode_pose(0, 0.0, (4.0, 0.0, 0.0)), ("127.0.0.1", rx.port))
        assert pump(6) == (4.0, 0.0, 0.0) and rx.counters["sender_changes"] == 1
    finally:
        a.close()
        b.close()
        rx.close()
