"""Property tests for every parser of outside data: garbage in -> the documented error
or a valid value, never another exception (issue 15, fuzzing).

Parsers: bearing frames (`drivers.bearing_udp.decode_frame`), CANSimple frames
(`drivers.cansimple.CanSimple.decode`), the MAVLink receive path
(`drivers.mavlink_protocol.drain` and the Rover driver reading a stream link), the
configuration (`firmware_py.app.config.load_config`), HIL scenarios, campaign specs and
target-view files. Each gets raw bytes and structured input (valid input with mutated
values). The checks live in `tests/fuzz_harness.py`, which also runs them for long local
runs (docs/fuzzing.md). Derandomized, no example database: CI runs the same examples
every time (about 60 s in all).
"""

from __future__ import annotations

import copy
import io
import json
import math
import struct

import can
import numpy as np
import yaml
from fuzz_harness import (
    assert_frame,
    bundled_data,
    bundled_texts,
    check_bearing,
    check_campaign_data,
    check_campaign_text,
    check_can,
    check_config_data,
    check_config_text,
    check_mavlink_datagrams,
    check_mavlink_driver,
    check_scenario_data,
    check_scenario_text,
    check_target_view,
    mutate,
    sample_target_view,
    seed_corpus,
    target_view_bytes,
    vehicle_packet,
)
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from drivers.bearing_udp import HEADER, MAGIC, VERSION
from drivers.cansimple import Cmd, arbitration_id
from drivers.mavlink_protocol import mavlink
from firmware_py.app.config import load_config, resolved
from hil_sim.scenario import Scenario


def fuzz_settings(examples: int):
    return settings(max_examples=examples, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


def outcome(value) -> None:
    event("accepted" if value is not None else "rejected")


# ----------------------------------------------------------------------------- values
_SPECIAL_FLOATS = [math.inf, -math.inf, math.nan, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e39]
_SPECIAL_STRINGS = ["", "\0", "a\0b", "/tmp/x\0", "x" * 5000, "/" + "d" * 300,
                    "/".join(["d" * 200] * 25), ".inf", "nan", "1e999", "\udcff"]


def garbage(original=None):
    """Values a hostile or careless file could hold in place of ``original``: mostly
    the near misses of its own type (inf, NaN, a NUL, a long string), else anything."""
    anything = st.one_of(
        st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(),
        st.text(max_size=12), st.lists(st.floats(), max_size=4),
        st.dictionaries(st.text(max_size=4), st.integers(), max_size=2))
    near = None
    if isinstance(original, (int, float)) and not isinstance(original, bool):
        near = st.sampled_from([*_SPECIAL_FLOATS, -original, 2 * original, original + 1,
                                original * 1e6, 10**30])
    elif isinstance(original, str):
        near = st.sampled_from([*_SPECIAL_STRINGS, original + "\0", original * 2000])
    elif isinstance(original, list) and original and not isinstance(original[0], list):
        near = st.lists(garbage(original[0]), min_size=len(original), max_size=len(original))
    elif isinstance(original, list):
        near = st.lists(st.lists(st.sampled_from(_SPECIAL_FLOATS + [1.0, -2.0]), min_size=3,
                                 max_size=3), min_size=1, max_size=3)
    return anything if near is None else st.one_of(near, near, near, anything)


def _paths(node, prefix=()):
    if prefix:
        yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


def _at(node, path):
    for key in path:
        node = node[key]
    return node


@st.composite
def mutated(draw, bases: list[dict]):
    """One of ``bases`` with one to three values replaced, keys removed or added."""
    data = copy.deepcopy(draw(st.sampled_from(bases)))
    for _ in range(draw(st.sampled_from([1, 1, 1, 2, 3]))):
        paths = list(_paths(data))
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent, key = _at(data, path[:-1]), path[-1]
        op = draw(st.sampled_from(("set",) * 8 + ("delete", "add")))
        if op == "set":
            parent[key] = draw(garbage(parent[key]))
        elif op == "delete":
            del parent[key]
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=8))] = draw(garbage())
    return data


def mutated_bytes(corpus: list[bytes]):
    """A corpus entry after a few random byte edits (`fuzz_harness.mutate`)."""
    return st.builds(lambda data, rng: mutate(data, rng, corpus),
                     st.sampled_from(corpus), st.randoms(use_true_random=False))


# ----------------------------------------------------------------------------- bearing
@fuzz_settings(1500)
@given(st.binary(max_size=700), st.floats())
def test_bearing_frames_raw(data, arrival):
    outcome(check_bearing(data, arrival))


@st.composite
def bearing_datagrams(draw):
    n = draw(st.integers(0, 12))
    ids = draw(st.lists(st.integers(-2**63, 2**63 - 1), min_size=n, max_size=n))
    bearings = draw(st.lists(st.floats(), min_size=n, max_size=n))
    count = draw(st.one_of(st.just(n), st.integers(0, 0xFFFF)))
    header = HEADER.pack(draw(st.sampled_from([MAGIC, b"TT1C", b"\0\0\0\0"])),
                         draw(st.sampled_from([VERSION, VERSION, 0, 2, 255])),
                         draw(st.sampled_from([0, 0, 1, 0x80])), count,
                         draw(st.integers(0, 2**32 - 1)), draw(st.floats()),
                         draw(st.floats(width=32)))
    body = (np.asarray(ids, dtype="<i8").tobytes()
            + np.asarray(bearings, dtype="<f8").tobytes())
    data = header + body
    cut = draw(st.one_of(st.none(), st.integers(0, len(data))))
    return data[:cut] + draw(st.binary(max_size=4)) if cut is not None else data


@fuzz_settings(500)
@given(bearing_datagrams(), st.floats(-1e9, 1e9))
def test_bearing_frames_structured(data, arrival):
    outcome(check_bearing(data, arrival))


@fuzz_settings(400)
@given(mutated_bytes(seed_corpus("bearing")))
def test_bearing_frames_mutated(data):
    outcome(check_bearing(data))


# ----------------------------------------------------------------------------- CAN
@fuzz_settings(1500)
@given(st.integers(0, 0x1FFFFFFF), st.booleans(), st.booleans(), st.booleans(),
       st.binary(max_size=8), st.sampled_from(["0.6", "0.5"]))
def test_can_frames_raw(arb, extended, remote, error, data, firmware):
    msg = can.Message(arbitration_id=arb if extended else arb & 0x7FF, is_extended_id=extended,
                      is_remote_frame=remote, is_error_frame=error, data=data, dlc=len(data))
    outcome(check_can(msg, firmware))


@st.composite
def cansimple_frames(draw):
    cmd = draw(st.sampled_from(list(Cmd)))
    node = draw(st.integers(0, 0x3F))
    words = draw(st.lists(st.one_of(
        st.floats(width=32).map(lambda f: struct.pack("<f", f)),
        st.integers(0, 2**32 - 1).map(lambda i: struct.pack("<I", i))), max_size=2))
    data = b"".join(words)[:draw(st.integers(0, 8))]
    return can.Message(arbitration_id=arbitration_id(node, int(cmd)), is_extended_id=False,
                       is_remote_frame=draw(st.booleans()) and not data, data=data,
                       dlc=len(data))


@fuzz_settings(1500)
@given(cansimple_frames(), st.sampled_from(["0.6", "0.5"]))
def test_can_frames_structured(msg, firmware):
    outcome(check_can(msg, firmware))


# ----------------------------------------------------------------------------- MAVLink
_MESSAGE_CLASSES = sorted(mavlink.mavlink_map.values(), key=lambda c: c.id)
_DRIVER_MESSAGES = [mavlink.mavlink_map[mavlink.__dict__[f"MAVLINK_MSG_ID_{n}"]] for n in (
    "HEARTBEAT", "COMMAND_ACK", "ATTITUDE", "LOCAL_POSITION_NED", "ODOMETRY", "STATUSTEXT",
    "SYS_STATUS")]
_INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-2**15, 2**15 - 1),
               "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1),
               "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
               "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255)}


def _field(kind: str, length: int):
    if kind == "char":
        return st.binary(max_size=length) if length else st.binary(min_size=1, max_size=1)
    one = (st.floats(width=32) if kind == "float" else st.floats() if kind == "double"
           else st.integers(*_INT_RANGES[kind]))
    return st.lists(one, min_size=length, max_size=length) if length else one


@st.composite
def mavlink_message(draw, classes):
    cls = draw(st.sampled_from(classes))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values = [draw(_field(kind, lengths[name]))
              for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
    return cls(*values)


@st.composite
def vehicle_datagrams(draw, classes, signed):
    """Packets of random messages from the vehicle (or another system), some damaged."""
    out = []
    for _ in range(draw(st.integers(1, 6))):
        system = draw(st.sampled_from([1, 1, 1, 2, 255]))
        packet = vehicle_packet(draw(mavlink_message(classes)), system,
                                draw(st.sampled_from([1, 1, 0])), signed and draw(st.booleans()))
        damage = draw(st.sampled_from(("none", "none", "flip", "cut", "join")))
        if damage == "flip" and packet:
            i = draw(st.integers(0, len(packet) - 1))
            packet = packet[:i] + bytes([packet[i] ^ draw(st.integers(1, 255))]) + packet[i + 1:]
        elif damage == "cut":
            packet = packet[:draw(st.integers(0, len(packet)))]
        elif damage == "join" and out:
            packet = out.pop() + packet
        out.append(packet)
    return out


@fuzz_settings(700)
@given(st.lists(st.binary(max_size=300), max_size=8), st.booleans())
def test_mavlink_datagrams_raw(datagrams, signed):
    event(f"messages handled: {min(check_mavlink_datagrams(datagrams, signed), 3)}+")


@fuzz_settings(500)
@given(st.booleans().flatmap(lambda s: st.tuples(
    vehicle_datagrams(_MESSAGE_CLASSES, s), st.just(s))))
def test_mavlink_datagrams_structured(args):
    datagrams, signed = args
    event(f"messages handled: {min(check_mavlink_datagrams(datagrams, signed), 3)}+")


@fuzz_settings(250)
@given(st.booleans().flatmap(lambda s: st.tuples(
    st.lists(st.one_of(st.binary(max_size=120),
                       vehicle_datagrams(_DRIVER_MESSAGES, s).map(b"".join)), max_size=10),
    st.just(s))))
def test_mavlink_driver_reads_garbage_and_hostile_telemetry(args):
    chunks, signed = args
    fb = check_mavlink_driver(chunks, signed)
    event(f"driver state: {fb.extra['state']}")


# ----------------------------------------------------------------------------- YAML files
_CONFIGS = bundled_data("configs") + [resolved(load_config())]
_SCENARIOS = bundled_data("scenarios") + [Scenario().resolved()]
_CAMPAIGNS = bundled_data("campaigns")


def _yaml(data) -> bytes:
    try:
        return yaml.safe_dump(data, allow_unicode=False).encode()
    except (yaml.YAMLError, ValueError, RecursionError):
        return b"{}"


@fuzz_settings(600)
@given(st.one_of(st.binary(max_size=400), mutated_bytes(bundled_texts("configs"))))
def test_config_files_raw(data):
    outcome(check_config_text(data))


@fuzz_settings(1000)
@given(mutated(_CONFIGS))
def test_config_structured(data):
    outcome(check_config_data(data))


@fuzz_settings(200)
@given(mutated(_CONFIGS))
def test_config_structured_through_yaml(data):
    outcome(check_config_text(_yaml(data)))


@fuzz_settings(350)
@given(st.one_of(st.binary(max_size=400), mutated_bytes(bundled_texts("scenarios"))))
def test_scenario_files_raw(data):
    outcome(check_scenario_text(data))


@fuzz_settings(900)
@given(mutated(_SCENARIOS))
def test_scenario_structured(data):
    outcome(check_scenario_data(data))


@fuzz_settings(350)
@given(st.one_of(st.binary(max_size=400), mutated_bytes(bundled_texts("campaigns"))))
def test_campaign_files_raw(data):
    outcome(check_campaign_text(data))


@fuzz_settings(900)
@given(mutated(_CAMPAIGNS))
def test_campaign_structured(data):
    outcome(check_campaign_data(data))


# ----------------------------------------------------------------------------- target views
_VIEW = sample_target_view()
_VIEW_NPZ = target_view_bytes(_VIEW)
_VIEW_JSON = json.dumps({"ids": [1, 2, 3], "bearings_rad": [0.1, -0.2, 3.0]}).encode()


@fuzz_settings(300)
@given(st.one_of(st.binary(max_size=300).map(lambda b: (b, ".npz")),
                 st.binary(max_size=300).map(lambda b: (b, ".json")),
                 mutated_bytes([_VIEW_NPZ]).map(lambda b: (b, ".npz")),
                 mutated_bytes([_VIEW_JSON]).map(lambda b: (b, ".json"))))
def test_target_view_files_raw(args):
    data, suffix = args
    outcome(check_target_view(data, suffix))


_MEMBER_ARRAYS = st.one_of(
    st.sampled_from(["uv", "size", "bearings", "descriptors", "image", "octave"]).map(
        lambda name: getattr(_VIEW, name)[:3]),
    st.lists(st.floats(), max_size=6).map(np.asarray),
    st.just(np.zeros((0, 2))), st.just(np.array(["a", "b"])), st.just(np.array(1.0)),
    st.just(np.zeros((2, 2, 2), np.complex64)), st.just(np.array([True, False])))


@st.composite
def target_view_archives(draw):
    """A valid archive with members replaced by arrays of other shapes and dtypes, or a
    header with mutated values."""
    members = {m: getattr(_VIEW, m) for m in ("uv", "size", "angle", "response", "octave",
                                             "descriptors", "bearings", "image")}
    with np.load(io.BytesIO(_VIEW_NPZ), allow_pickle=False) as z:
        header = json.loads(bytes(z["header"]).decode())
    for name in draw(st.lists(st.sampled_from(sorted(members)), max_size=2, unique=True)):
        members[name] = draw(_MEMBER_ARRAYS)
    header = draw(st.one_of(st.just(header), mutated([header])))
    if draw(st.booleans()) and members:
        members.pop(draw(st.sampled_from(sorted(members))))
    buf = io.BytesIO()
    try:
        text = json.dumps(header).encode()
    except (TypeError, ValueError):
        text = b"{"
    np.savez_compressed(buf, header=np.frombuffer(text, np.uint8), **members)
    return buf.getvalue()


@fuzz_settings(250)
@given(target_view_archives())
def test_target_view_archives_structured(data):
    outcome(check_target_view(data, ".npz"))


@fuzz_settings(300)
@given(mutated([{"ids": [1, 2, 3], "bearings_rad": [0.1, -0.2, 3.0]}]))
def test_target_view_json_structured(data):
    try:
        text = json.dumps(data).encode()
    except (TypeError, ValueError):
        text = b"[]"
    outcome(check_target_view(text, ".json"))


def test_the_seed_inputs_are_accepted():
    """The strategies start from valid input: each seed parses to a value."""
    assert_frame(check_bearing(seed_corpus("bearing")[-1]))
    assert check_target_view(_VIEW_NPZ, ".npz") is not None
    assert check_target_view(_VIEW_JSON, ".json") is not None
    assert all(check_config_data(d) is not None for d in _CONFIGS)
    assert all(check_scenario_data(d) is not None for d in _SCENARIOS)
    assert all(check_campaign_data(d) is not None for d in _CAMPAIGNS)
    assert check_mavlink_datagrams(seed_corpus("mavlink")) >= 6
