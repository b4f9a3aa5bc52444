"""CANSimple encodings (drivers.cansimple + config/odrive-cansimple.dbc)."""

from __future__ import annotations

import math
import struct

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import cansimple as cs
from firmware_py.core.frames import BadFrameError

node_ids = st.integers(0, cs.MAX_NODE_ID)
f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
u32 = st.integers(0, 2**32 - 1)


def test_published_vector_set_input_vel_node_1():
    msg = cs.set_input_vel(1, -2.5, 0.25)
    assert msg.arbitration_id == 0x02D
    assert bytes(msg.data) == bytes.fromhex("00 00 20 c0 00 00 80 3e")
    assert msg.is_extended_id is False
    assert msg.dlc == 8


def test_dbc_defines_exactly_the_subset_with_cmd_ids():
    db = cs.database()
    assert {m.frame_id for m in db.messages} == {int(c) for c in cs.Cmd}
    for cmd, name in cs.MESSAGE_NAMES.items():
        assert db.get_message_by_name(name).frame_id == int(cmd)
        assert not db.get_message_by_name(name).is_extended_frame


@given(node_ids, st.integers(0, cs.MAX_CMD_ID))
def test_arbitration_id_layout(node, cmd):
    arb = cs.arbitration_id(node, cmd)
    assert arb == node * 32 + cmd and arb <= 0x7FF
    assert cs.split_id(arb) == (node, cmd)


@pytest.mark.parametrize("node,cmd", [(-1, 1), (64, 1), (0, 32), (0, -1)])
def test_arbitration_id_out_of_range(node, cmd):
    with pytest.raises(ValueError):
        cs.arbitration_id(node, cmd)


def _roundtrip(msg: can.Message) -> cs.CanSimpleMessage:
    assert msg.is_extended_id is False
    # what a receiver sees: a fresh frame from the raw bytes
    rx = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                     is_extended_id=False)
    return cs.decode(rx)


@given(node_ids, f32, f32)
def test_set_input_vel_roundtrip(node, vel, ff):
    d = _roundtrip(cs.set_input_vel(node, vel, ff))
    assert (d.node_id, d.cmd) == (node, cs.Cmd.SET_INPUT_VEL)
    assert d.signals == {"Input_Vel": vel, "Input_Torque_FF": ff}


@given(node_ids, f32, f32)
def test_encoder_estimates_roundtrip_and_layout(node, pos, vel):
    msg = cs.encoder_estimates(node, pos, vel)
    assert bytes(msg.data) == struct.pack("<ff", pos, vel)
    d = _roundtrip(msg)
    assert d.cmd == cs.Cmd.GET_ENCODER_ESTIMATES
    assert d.signals == {"Pos_Estimate": pos, "Vel_Estimate": vel}


@given(node_ids, u32, st.integers(0, 255), st.integers(0, 255), st.integers(0, 1))
def test_heartbeat_roundtrip_and_layout(node, err, state, proc, done):
    msg = cs.heartbeat(node, err, state, proc, done)
    assert bytes(msg.data) == struct.pack("<IBBBx", err, state, proc, done)
    d = _roundtrip(msg)
    assert d.cmd == cs.Cmd.HEARTBEAT
    assert d.signals == {"Axis_Error": err, "Axis_State": state, "Procedure_Result": proc,
                         "Trajectory_Done_Flag": done}


@given(node_ids, u32)
def test_set_axis_state_roundtrip(node, state):
    msg = cs.set_axis_state(node, state)
    assert bytes(msg.data) == struct.pack("<I", state)
    assert _roundtrip(msg).signals == {"Axis_Requested_State": state}


@given(node_ids, u32, u32)
def test_set_controller_mode_roundtrip(node, cm, im):
    msg = cs.set_controller_mode(node, cm, im)
    assert bytes(msg.data) == struct.pack("<II", cm, im)
    assert _roundtrip(msg).signals == {"Control_Mode": cm, "Input_Mode": im}


@given(node_ids)
def test_clear_errors_and_estop_roundtrip(node):
    c = cs.clear_errors(node)
    assert (c.arbitration_id, bytes(c.data)) == (node << 5 | 0x18, b"\x00")
    assert _roundtrip(c).cmd == cs.Cmd.CLEAR_ERRORS
    e = cs.estop(node)
    assert (e.arbitration_id, e.dlc) == (node << 5 | 0x02, 0)
    d = _roundtrip(e)
    assert (d.cmd, d.signals) == (cs.Cmd.ESTOP, {})


def test_velocity_control_mode_vector():
    msg = cs.set_controller_mode(3)
    assert msg.arbitration_id == 0x06B
    assert bytes(msg.data) == bytes.fromhex("02000000 02000000")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e39])
def test_encode_refuses_non_finite_or_overflowing_floats(bad):
    with pytest.raises(ValueError):
        cs.set_input_vel(0, bad)
    with pytest.raises(ValueError):
        cs.encoder_estimates(0, 0.0, bad)


@pytest.mark.parametrize("bad", [-1, 2**32])
def test_encode_refuses_out_of_range_integers(bad):
    with pytest.raises(ValueError):
        cs.set_axis_state(0, bad)


def _frame(arb, data, **kw):
    return can.Message(arbitration_id=arb, data=data, is_extended_id=kw.pop("ext", False), **kw)


@pytest.mark.parametrize("msg,reason", [
    (_frame(0x02D, bytes(7)), "dlc"),                           # Set_Input_Vel, short
    (_frame(0x02D, bytes(8)), None),                            # valid: control case
    (_frame(0x021, bytes(4)), "dlc"),                           # Heartbeat, short
    (_frame(0x038, b""), "dlc"),                                # Clear_Errors needs 1 byte
    (_frame(0x022, b"\x01"), "dlc"),                            # Estop has no payload
    (_frame(0x023, bytes(8)), "unknown_cmd"),                   # cmd 0x03
    (_frame(0x03F, bytes(8)), "unknown_cmd"),                   # cmd 0x1f
    (_frame(0x02D, struct.pack("<ff", math.nan, 0.0)), "non_finite"),
    (_frame(0x029, struct.pack("<ff", 0.0, math.inf)), "non_finite"),
    (_frame(0x02D, bytes(8), ext=True), "extended_id"),
    (_frame(0x02D, bytes(8), is_remote_frame=True), "remote_or_error"),
    (_frame(0x02D, bytes(8), is_error_frame=True), "remote_or_error"),
])
def test_decode_garbage_raises_with_reason(msg, reason):
    if reason is None:
        assert cs.decode(msg).cmd == cs.Cmd.SET_INPUT_VEL
        return
    with pytest.raises(cs.CanSimpleError) as info:
        cs.decode(msg)
    assert info.value.reason == reason
    assert isinstance(info.value, BadFrameError)


@settings(max_examples=300)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_decode_random_frames_never_raises_anything_else(arb, data):
    msg = _frame(arb, data)
    try:
        d = cs.decode(msg)
    except cs.CanSimpleError as exc:
        assert exc.reason in cs.GARBAGE_REASONS
        return
    assert d.node_id == arb >> 5
    for value in d.signals.values():
        assert math.isfinite(value)


def test_describe_axis_error_names_known_and_unknown_bits():
    assert cs.describe_axis_error(0) == "0x0 (NONE)"
    text = cs.describe_axis_error(0x800 | 0x10000)
    assert "WATCHDOG_TIMER_EXPIRED" in text and "0x10000" in text
