"""Fuzz targets for every parser of outside data, and a runner for long local runs.

Each target feeds one parser bytes (or structured input built from them) and lets only
the parser's documented error pass; anything else escapes and is a finding. Accepted
input must give a valid value (finite floats, bounded strings, well-formed frames).
`tests/test_fuzz.py` runs the same checks under hypothesis in CI.

    python3 tests/fuzz_harness.py TARGET [atheris/libFuzzer args]   # coverage-guided
    python3 tests/fuzz_harness.py TARGET --no-atheris --iterations N [--seed S]
    python3 tests/fuzz_harness.py all --no-atheris --iterations N

TARGET: bearing, can, mavlink, mavlink-driver, config, scenario, campaign, target-view.
Without atheris (or with ``--no-atheris``) the runner mutates a seed corpus of valid
inputs (bit flips, byte overwrites, insertions, deletions, truncation, splices) from a
seeded RNG, so a run is reproducible; a finding prints the target, the seed, the
iteration and the input, then exits 1. docs/fuzzing.md.
"""

from __future__ import annotations

import argparse
import atexit
import io
import math
import random
import shutil
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np
import yaml

from drivers.bearing_udp import decode_frame, encode_frame
from drivers.cansimple import CanSimpleError, Cmd, arbitration_id, protocol
from drivers.config import MavlinkTransportConfig
from drivers.mavlink_protocol import drain, mavlink, mavutil
from drivers.mavlink_rover import MavlinkRoverDriver
from firmware_py.app.campaign.spec import SpecError, expand, load_spec, validate_spec
from firmware_py.app.config import load_config, resolved, validate_config
from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import BaseFeedback
from firmware_py.core.schema import MAX_STRING_CHARS, ConfigError
from firmware_py.data import data_file
from firmware_py.vision.camera_model import CameraConfig, CameraModel
from firmware_py.vision.target_view import TargetView, TargetViewError, load_target_view
from hil_sim.scenario import ScenarioError, load_scenario, validate_scenario

# ----------------------------------------------------------------------------- scratch
_scratch: Path | None = None


def scratch_file(name: str, data: bytes) -> Path:
    """``data`` written to ``name`` in a private directory removed at exit."""
    global _scratch
    if _scratch is None:
        _scratch = Path(tempfile.mkdtemp(prefix="tt1d-fuzz-"))
        atexit.register(shutil.rmtree, _scratch, True)
    path = _scratch / name
    path.write_bytes(data)
    return path


# ----------------------------------------------------------------------------- validity
def assert_clean(value, where: str = "") -> None:
    """Every float finite, every string NUL-free and at most MAX_STRING_CHARS (a
    validated file as the program sees it)."""
    if isinstance(value, float):
        assert math.isfinite(value), f"{where}: non-finite {value!r} accepted"
    elif isinstance(value, str):
        assert "\0" not in value, f"{where}: NUL accepted"
        assert len(value) <= MAX_STRING_CHARS, f"{where}: {len(value)}-character string"
    elif isinstance(value, dict):
        for k, v in value.items():
            assert_clean(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            assert_clean(v, f"{where}[{i}]")


def assert_frame(frame: BearingFrame) -> None:
    """A well-formed bearing frame: unique int64 ids, finite bearings in (-pi, pi]."""
    assert isinstance(frame, BearingFrame)
    assert frame.ids.dtype == np.int64 and frame.bearings.dtype == np.float64
    assert frame.ids.shape == frame.bearings.shape and frame.ids.ndim == 1
    assert np.unique(frame.ids).size == frame.ids.size
    assert np.all(np.isfinite(frame.bearings))
    assert np.all(frame.bearings > -math.pi - 1e-12) and np.all(frame.bearings <= math.pi + 1e-12)
    assert math.isfinite(frame.stamp)


# ----------------------------------------------------------------------------- checks
def check_bearing(data: bytes, arrival: float = 100.0) -> BearingFrame | None:
    """`drivers.bearing_udp.decode_frame`: a frame or BadFrameError."""
    from firmware_py.core.frames import BadFrameError
    try:
        frame, sent = decode_frame(data, arrival)
    except BadFrameError:
        return None
    assert_frame(frame)
    assert math.isfinite(sent)
    return frame


def can_message(data: bytes) -> can.Message:
    """A CAN frame from bytes: 4 bytes id, 1 byte flags (extended, remote, error), data."""
    head = data[:5].ljust(5, b"\0")
    flags = head[4]
    extended = bool(flags & 1)
    arb = int.from_bytes(head[:4], "little") & (0x1FFFFFFF if extended else 0x7FF)
    return can.Message(arbitration_id=arb, is_extended_id=extended,
                       is_remote_frame=bool(flags & 2), is_error_frame=bool(flags & 4),
                       data=data[5:13], dlc=len(data[5:13]))


def check_can(msg: can.Message, firmware: str = "0.6"):
    """`drivers.cansimple.CanSimple.decode`: a message or CanSimpleError."""
    try:
        out = protocol(firmware).decode(msg)
    except CanSimpleError as exc:
        assert exc.reason, "CanSimpleError without a reason"
        return None
    for name, value in out.signals.items():
        assert not isinstance(value, float) or math.isfinite(value), (name, value)
    return out


class DatagramLink(mavutil.mavudp):
    """A pymavlink UDP connection without a socket: `recv` returns queued datagrams,
    writes are dropped (pymavlink's own parser and `post_message` run as on a link)."""

    def __init__(self, datagrams=(), system: int = 1, component: int = 191):
        self.port = None
        self.udp_server = False
        self.broadcast = False
        self.last_address = None
        self.timeout = 0
        self.clients: set = set()
        self.clients_last_alive: dict = {}
        self.resolved_destination_addr = None
        self.destination_addr = ("127.0.0.1", 9)
        mavutil.mavfile.__init__(self, None, "fuzz-udp", source_system=system,
                                 source_component=component, input=False)
        self.first_byte = False
        self.WIRE_PROTOCOL_VERSION = "2.0"
        self.queue = deque(datagrams)

    def recv(self, n=None):
        return self.queue.popleft() if self.queue else b""

    def write(self, buf):
        return len(buf)

    def close(self):
        self.queue.clear()


class StreamLink(mavutil.mavfile):
    """A pymavlink stream connection (as TCP or serial) without a device: `feed` bytes,
    `recv(n)` returns up to n of them, writes are dropped."""

    def __init__(self, system: int = 1, component: int = 191):
        mavutil.mavfile.__init__(self, None, "fuzz-stream", source_system=system,
                                 source_component=component, input=False)
        self.first_byte = False
        self.WIRE_PROTOCOL_VERSION = "2.0"
        self.pending = bytearray()

    def feed(self, data: bytes) -> None:
        self.pending += data

    def recv(self, n=None):
        n = len(self.pending) if n is None else max(1, int(n))
        out = bytes(self.pending[:n])
        del self.pending[:n]
        return out

    def write(self, buf):
        return len(buf)

    def close(self):
        self.pending.clear()


SIGNING_KEY = bytes(range(32))


def check_mavlink_datagrams(datagrams: list[bytes], signed: bool = False) -> int:
    """`drivers.mavlink_protocol.drain` over a UDP link: never raises, reads every
    datagram, hands each parsed message (BAD_DATA included) to the handler."""
    conn = DatagramLink(datagrams)
    if signed:
        conn.setup_signing(SIGNING_KEY, sign_outgoing=True, allow_unsigned_callback=None)
    seen = []
    count = drain(conn, seen.append)
    # an empty datagram reads as "nothing pending": the rest waits for the next poll
    pending = next((i for i, d in enumerate(datagrams) if not d), len(datagrams))
    assert count == pending, (count, pending)
    for msg in seen:
        assert isinstance(msg.get_type(), str)
    return len(seen)


_DRIVER_STATES = ("closed", "idle", "wait_heartbeat", "streams", "set_mode", "arming",
                  "confirm", "ready", "stopped", "fault")


def check_mavlink_driver(chunks: list[bytes], signed: bool = False) -> BaseFeedback:
    """`drivers.mavlink_rover.MavlinkRoverDriver` reading a stream link: open, arm, then
    a poll per chunk of received bytes; never raises, feedback always well formed."""
    conn = StreamLink()
    key = SIGNING_KEY.hex() if signed else None
    cfg = MavlinkTransportConfig(connection="tcp:127.0.0.1:5760", signing_key=key)
    if signed:
        conn.setup_signing(SIGNING_KEY, sign_outgoing=True, allow_unsigned_callback=None)
    driver = MavlinkRoverDriver(cfg, connection_factory=lambda _cfg: conn,
                                wall_clock=lambda: 0.0)
    driver.open()
    driver.arm(0.0)
    fb = driver.feedback()
    for i, chunk in enumerate(chunks):
        now = 0.05 * (i + 1)
        conn.feed(chunk)
        fb = driver.poll(now)
        driver.send_velocity(0.1, 0.0, now)
        assert isinstance(fb, BaseFeedback)
        assert driver.state in _DRIVER_STATES, driver.state
        assert fb.error is None or isinstance(fb.error, str)
    driver.stop()
    driver.close()
    return fb


def vehicle_packet(msg, system: int = 1, component: int = 1, signed: bool = False) -> bytes:
    """A message packed as the vehicle (system, component) would send it."""
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    if signed:
        mav.signing.secret_key = SIGNING_KEY
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = 1
    return bytes(msg.pack(mav))


def check_config_text(data: bytes):
    """`firmware_py.app.config.load_config` of a file: a config or ConfigError."""
    path = scratch_file("config.yaml", data)
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        assert exc.problems and all(isinstance(p, str) for p in exc.problems)
        return None
    assert_clean(resolved(cfg), "config")
    return cfg


def check_config_data(data) -> object:
    """`validate_config` of a mapping: a config or ConfigError."""
    try:
        cfg = validate_config(data)
    except ConfigError as exc:
        assert exc.problems
        return None
    assert_clean(resolved(cfg), "config")
    return cfg


def check_scenario_text(data: bytes):
    """`hil_sim.scenario.load_scenario` of a file: a scenario or ScenarioError."""
    path = scratch_file("scenario.yaml", data)
    try:
        sc = load_scenario(path)
    except ScenarioError as exc:
        assert exc.problems
        return None
    assert_clean(sc.resolved(), "scenario")
    return sc


def check_scenario_data(data):
    try:
        sc = validate_scenario(data)
    except ScenarioError as exc:
        assert exc.problems
        return None
    assert_clean(sc.resolved(), "scenario")
    return sc


def _check_spec(spec) -> None:
    assert_clean(spec.resolved(), "campaign")
    runs = spec.poses.count() * len(spec.seeds) * math.prod(
        len(getattr(spec, axis)) for axis in ("noise_deg", "outlier_ratio", "landmarks",
                                              "dropout_ratio"))
    if runs <= 2000:
        runs = expand(spec)
        assert runs and all(math.isfinite(r.x0) and math.isfinite(r.z0) for r in runs)


def check_campaign_text(data: bytes):
    """`firmware_py.app.campaign.spec.load_spec` of a file: a spec or SpecError."""
    path = scratch_file("campaign.yaml", data)
    try:
        spec = load_spec(path)
    except SpecError as exc:
        assert exc.problems
        return None
    _check_spec(spec)
    return spec


def check_campaign_data(data):
    try:
        spec = validate_spec(data)
    except SpecError as exc:
        assert exc.problems
        return None
    _check_spec(spec)
    return spec


def check_target_view(data: bytes, suffix: str = ".npz"):
    """`firmware_py.vision.target_view.load_target_view` of a file (``.npz`` archive or
    JSON): a bearing frame or TargetViewError."""
    path = scratch_file("target" + suffix, data)
    try:
        frame = load_target_view(path)
    except TargetViewError as exc:
        assert str(exc)
        return None
    assert_frame(frame)
    return frame


# ----------------------------------------------------------------------------- corpus
def sample_target_view(n: int = 12, seed: int = 0) -> TargetView:
    """A small valid target view (64x48 omni camera)."""
    rng = np.random.default_rng(seed)
    model = CameraModel(CameraConfig(width=64, height=48, r_min=4.0))
    angle = rng.uniform(-math.pi, math.pi, n)
    radius = rng.uniform(6.0, 20.0, n)
    u0, v0 = model.config.centre
    uv = np.column_stack([u0 + radius * np.cos(angle), v0 + radius * np.sin(angle)])
    return TargetView(uv=uv, size=np.full(n, 7.0, np.float32),
                      angle=np.zeros(n, np.float32), response=np.ones(n, np.float32),
                      octave=np.zeros(n, np.int32),
                      descriptors=rng.integers(0, 256, (n, 32), dtype=np.uint8),
                      bearings=model.bearings(uv),
                      image=rng.integers(0, 256, (48, 64), dtype=np.uint8),
                      calibration=model.calibration())


def target_view_bytes(view: TargetView) -> bytes:
    path = scratch_file("seed-target.npz", b"")
    view.save(path)
    return path.read_bytes()


def bundled_texts(kind: str) -> list[bytes]:
    """The bundled YAML files: ``configs`` (config/*.yaml), ``scenarios``, ``campaigns``."""
    if kind == "configs":
        root = data_file("")
        return [f.read_bytes() for f in sorted(root.iterdir()) if f.name.endswith(".yaml")]
    root = data_file(kind)
    return [f.read_bytes() for f in sorted(root.iterdir()) if f.name.endswith(".yaml")]


def bundled_data(kind: str) -> list[dict]:
    """The bundled YAML files as mappings (`read_yaml`)."""
    out = []
    for text in bundled_texts(kind):
        out.append(yaml.safe_load(io.BytesIO(text)) or {})
    return out


def _sample_frame(n: int, seed: int) -> BearingFrame:
    rng = np.random.default_rng(seed)
    return BearingFrame.create(np.arange(n) * 3 + 1, rng.uniform(-3.0, 3.0, n), stamp=5.0,
                               seq=seed)


def _vehicle_stream() -> list[bytes]:
    m = mavlink
    msgs = [
        m.MAVLink_heartbeat_message(m.MAV_TYPE_GROUND_ROVER, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                    m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 4, 3),
        m.MAVLink_command_ack_message(m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, 0, 191, 191),
        m.MAVLink_attitude_message(10, 0.0, 0.0, 0.3, 0.0, 0.0, 0.1),
        m.MAVLink_local_position_ned_message(10, 1.0, 2.0, 0.0, 0.1, 0.0, 0.0),
        m.MAVLink_odometry_message(10, m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_BODY_FRD, 1.0, 2.0,
                                   0.0, [1.0, 0.0, 0.0, 0.0], 0.2, 0.0, 0.0, 0.0, 0.0, 0.1,
                                   [0.0] * 21, [0.0] * 21, 0, 0, 100),
        m.MAVLink_statustext_message(6, b"hello", 0, 0),
    ]
    return [vehicle_packet(msg) for msg in msgs]


def seed_corpus(target: str) -> list[bytes]:
    """Valid inputs of a target, the starting points of mutation."""
    if target == "bearing":
        return [encode_frame(_sample_frame(n, n), age=0.01 * n) for n in (0, 1, 5, 40)]
    if target == "can":
        heads = [arbitration_id(node, int(cmd)).to_bytes(4, "little")
                 for cmd in Cmd for node in (0, 1)]
        return [head + flags + data for head in heads for flags in (b"\0", b"\2")
                for data in (b"", b"\0" * 8, b"\1\0\0\0\x08\0\0\0", b"\0\0\x80\x7f" * 2)]
    if target in ("mavlink", "mavlink-driver"):
        stream = _vehicle_stream()
        return stream + [b"".join(stream)]
    if target == "config":
        return bundled_texts("configs")
    if target == "scenario":
        return bundled_texts("scenarios")
    if target == "campaign":
        return bundled_texts("campaigns")
    if target == "target-view":
        return [target_view_bytes(sample_target_view()),
                b'{"ids": [1, 2, 3], "bearings_rad": [0.1, -0.2, 3.0]}']
    raise KeyError(target)


# ----------------------------------------------------------------------------- targets
def _target_view_input(data: bytes) -> None:
    suffix = ".npz" if data[:2] == b"PK" else ".json"
    check_target_view(data, suffix)


TARGETS: dict[str, Callable[[bytes], object]] = {
    "bearing": lambda data: check_bearing(data, 100.0),
    "can": lambda data: (check_can(can_message(data), "0.6"),
                         check_can(can_message(data), "0.5")),
    "mavlink": lambda data: check_mavlink_datagrams([data[i:i + 300]
                                                     for i in range(0, len(data), 300)]),
    "mavlink-driver": lambda data: check_mavlink_driver([data[i:i + 64]
                                                         for i in range(0, len(data), 64)]),
    "config": check_config_text,
    "scenario": check_scenario_text,
    "campaign": check_campaign_text,
    "target-view": _target_view_input,
}


def mutate(data: bytes, rng: random.Random, corpus: list[bytes]) -> bytes:
    """One to eight random edits of ``data`` (flip, overwrite, insert, delete, truncate,
    duplicate, splice with another corpus entry, interesting bytes)."""
    buf = bytearray(data)
    interesting = [b"\0", b"\xff", b"\x7f", b"\x80", b"\0\0\0\0", b"\xff\xff\xff\xff",
                   b"\0\0\xc0\x7f", b"\0\0\x80\x7f", b".inf", b".nan", b"\\0", b"&a", b"*a",
                   b"-", b"e999", b"[", b"{", b":", b"\n", b"9" * 30]
    for _ in range(rng.randint(1, 8)):
        op = rng.randrange(8)
        pos = rng.randrange(len(buf) + 1)
        if op == 0 and buf:
            i = rng.randrange(len(buf))
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1 and buf:
            i = rng.randrange(len(buf))
            buf[i] = rng.randrange(256)
        elif op == 2:
            buf[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == 3 and buf:
            del buf[pos:pos + rng.randint(1, 16)]
        elif op == 4:
            del buf[pos:]
        elif op == 5 and buf:
            i = rng.randrange(len(buf))
            buf[pos:pos] = buf[i:i + rng.randint(1, 64)]
        elif op == 6 and corpus:
            other = rng.choice(corpus)
            j = rng.randrange(len(other) + 1)
            buf = buf[:pos] + bytearray(other[j:])
        else:
            chunk = rng.choice(interesting)
            buf[pos:pos + len(chunk)] = chunk
    return bytes(buf[:1 << 16])


def run_mutation(target: str, iterations: int, seed: int, out=sys.stdout) -> int:
    """Seeded random mutation of the target's corpus; 0: no finding, 1: a finding."""
    fn = TARGETS[target]
    rng = random.Random(f"{target}:{seed}")
    corpus = seed_corpus(target)
    for data in corpus:
        fn(data)
    t0 = time.monotonic()
    for i in range(iterations):
        data = mutate(rng.choice(corpus), rng, corpus)
        try:
            fn(data)
        except Exception as exc:  # noqa: BLE001 - every escape is a finding
            print(f"{target}: FINDING at iteration {i} (seed {seed}): "
                  f"{type(exc).__name__}: {exc}\n  input ({len(data)} bytes): {data[:400]!r}",
                  file=out)
            return 1
    dt = time.monotonic() - t0
    print(f"{target}: {iterations} inputs, no finding, {dt:.1f} s "
          f"({iterations / max(dt, 1e-9):.0f}/s, seed {seed})", file=out)
    return 0


def run_atheris(target: str, argv: list[str]) -> None:
    import atheris

    fn = TARGETS[target]
    atheris.instrument_all()
    atheris.Setup([sys.argv[0], *argv], fn)
    atheris.Fuzz()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 tests/fuzz_harness.py",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("target", choices=[*TARGETS, "all"])
    ap.add_argument("--no-atheris", action="store_true",
                    help="seeded random mutation of the seed corpus (no atheris needed)")
    ap.add_argument("--iterations", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    args, rest = ap.parse_known_args(argv)
    targets = list(TARGETS) if args.target == "all" else [args.target]
    if not args.no_atheris:
        try:
            import atheris  # noqa: F401
        except ImportError:
            print(f"atheris is not installed: running --no-atheris --iterations "
                  f"{args.iterations}" + (f" (ignoring {' '.join(rest)})" if rest else ""),
                  file=sys.stderr)
            args.no_atheris, rest = True, []
    if not args.no_atheris:
        if len(targets) != 1:
            ap.error("atheris fuzzes one target at a time")
        run_atheris(targets[0], rest)
        return 0
    if rest:
        ap.error(f"unknown arguments {rest} (atheris arguments need atheris)")
    return max(run_mutation(t, args.iterations, args.seed) for t in targets)


if __name__ == "__main__":
    sys.exit(main())
