"""ODrive CANSimple encodings: the single home of the message layouts used by tt1d.

Every frame is an 11-bit standard frame with arbitration id ``node_id << 5 | cmd_id``
(node_id 0..63, cmd_id 0..31) and a little-endian payload. The payload layouts live in
``config/odrive-cansimple.dbc`` (message frame ids there are the cmd ids, i.e. node 0)
and all encoding/decoding goes through cantools.

Units: velocities in motor rev/s, positions in motor rev, torque in Nm.

Outside data never raises anything but `CanSimpleError` (a `firmware_py.core.frames.BadFrameError`)
from `decode`; its ``reason`` (one of `GARBAGE_REASONS`) lets callers count garbage by kind.
"""

from __future__ import annotations

import enum
import functools
import math
import struct
from dataclasses import dataclass

import can
import cantools

from drivers.config import MAX_NODE_ID
from firmware_py.core.frames import BadFrameError
from firmware_py.data import data_file

#: The bundled DBC file with the CANSimple subset (frame ids = cmd ids).
DBC_FILE = "odrive-cansimple.dbc"

MAX_CMD_ID = 0x1F
FLOAT32_MAX = 3.4028234663852886e38


class Cmd(enum.IntEnum):
    """CANSimple command ids (the low 5 bits of the arbitration id)."""

    HEARTBEAT = 0x01
    ESTOP = 0x02
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_VEL = 0x0D
    CLEAR_ERRORS = 0x18


#: DBC message name of each command.
MESSAGE_NAMES: dict[Cmd, str] = {
    Cmd.HEARTBEAT: "Heartbeat",
    Cmd.ESTOP: "Estop",
    Cmd.SET_AXIS_STATE: "Set_Axis_State",
    Cmd.GET_ENCODER_ESTIMATES: "Get_Encoder_Estimates",
    Cmd.SET_CONTROLLER_MODE: "Set_Controller_Mode",
    Cmd.SET_INPUT_VEL: "Set_Input_Vel",
    Cmd.CLEAR_ERRORS: "Clear_Errors",
}

#: Messages an axis sends (the others are host commands).
AXIS_TO_HOST = frozenset({Cmd.HEARTBEAT, Cmd.GET_ENCODER_ESTIMATES})


class AxisState(enum.IntEnum):
    """ODrive axis states (subset)."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    CLOSED_LOOP_CONTROL = 8


class ControlMode(enum.IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2


class AxisError(enum.IntFlag):
    """ODrive (0.5.x) axis error flags used by tt1d; other bits are reported numerically."""

    NONE = 0
    INVALID_STATE = 0x00000001
    MOTOR_FAILED = 0x00000040
    ENCODER_FAILED = 0x00000100
    CONTROLLER_FAILED = 0x00000200
    WATCHDOG_TIMER_EXPIRED = 0x00000800
    ESTOP_REQUESTED = 0x00004000


def describe_axis_error(code: int) -> str:
    """Human-readable axis error, e.g. ``0x800 (WATCHDOG_TIMER_EXPIRED)``."""
    code = int(code)
    names = [f.name for f in AxisError if int(f) and (code & int(f)) == int(f)]
    known = 0
    for f in AxisError:
        if f.name in names:
            known |= int(f)
    rest = code & ~known
    if rest:
        names.append(f"0x{rest:x}")
    return f"0x{code:x} ({'|'.join(names) or 'NONE'})"


#: Reasons `CanSimpleError` can carry.
GARBAGE_REASONS = ("extended_id", "remote_or_error", "unknown_cmd", "dlc", "non_finite",
                   "decode")


class CanSimpleError(BadFrameError):
    """A CAN frame that is not a valid CANSimple message of the tt1d subset."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class CanSimpleMessage:
    """A decoded CANSimple frame: node id, command and the DBC signal values."""

    node_id: int
    cmd: Cmd
    signals: dict


@functools.lru_cache(maxsize=1)
def database() -> cantools.database.can.Database:
    """The CANSimple DBC database (loaded once)."""
    return cantools.database.load_string(data_file(DBC_FILE).read_text(encoding="utf-8"),
                                         database_format="dbc")


def _message(cmd: Cmd):
    return database().get_message_by_frame_id(int(cmd))


def arbitration_id(node_id: int, cmd_id: int) -> int:
    """11-bit id ``node_id << 5 | cmd_id``; raises ValueError out of range."""
    if not 0 <= int(node_id) <= MAX_NODE_ID:
        raise ValueError(f"CANSimple node id must be 0..{MAX_NODE_ID}, got {node_id}")
    if not 0 <= int(cmd_id) <= MAX_CMD_ID:
        raise ValueError(f"CANSimple cmd id must be 0..{MAX_CMD_ID}, got {cmd_id}")
    return (int(node_id) << 5) | int(cmd_id)


def split_id(arb_id: int) -> tuple[int, int]:
    """(node_id, cmd_id) of an 11-bit arbitration id."""
    return (arb_id >> 5) & MAX_NODE_ID, arb_id & MAX_CMD_ID


def encode(node_id: int, cmd: Cmd, **signals) -> can.Message:
    """Encode one message as a standard-id `can.Message`.

    Raises ValueError for a bad node id, a non-finite float or an out-of-range value.
    """
    cmd = Cmd(cmd)
    msg_def = _message(cmd)
    for name, value in signals.items():
        if isinstance(value, float) and not (math.isfinite(value) and abs(value) <= FLOAT32_MAX):
            raise ValueError(f"{MESSAGE_NAMES[cmd]}.{name} must be a finite float32, got {value}")
    try:
        data = msg_def.encode(signals, strict=True) if msg_def.signals else b""
    except (cantools.database.EncodeError, KeyError, TypeError, OverflowError,
            struct.error) as exc:
        raise ValueError(f"cannot encode {MESSAGE_NAMES[cmd]}: {exc}") from None
    return can.Message(arbitration_id=arbitration_id(node_id, cmd), data=data,
                       is_extended_id=False, dlc=len(data))


def decode(msg: can.Message) -> CanSimpleMessage:
    """Decode a received frame; raises `CanSimpleError` (with ``reason``) on garbage."""
    if msg.is_extended_id:
        raise CanSimpleError("extended_id", f"0x{msg.arbitration_id:x} is a 29-bit id")
    if msg.is_remote_frame or msg.is_error_frame:
        raise CanSimpleError("remote_or_error", f"0x{msg.arbitration_id:x}")
    node_id, cmd_id = split_id(msg.arbitration_id)
    try:
        cmd = Cmd(cmd_id)
    except ValueError:
        raise CanSimpleError("unknown_cmd", f"cmd 0x{cmd_id:02x} (id 0x{msg.arbitration_id:03x})"
                             ) from None
    msg_def = _message(cmd)
    data = bytes(msg.data)
    if len(data) != msg_def.length:
        raise CanSimpleError("dlc", f"{MESSAGE_NAMES[cmd]} needs {msg_def.length} bytes, "
                             f"got {len(data)}")
    try:
        values = msg_def.decode(data, decode_choices=False) if msg_def.signals else {}
    except Exception as exc:  # noqa: BLE001 - cantools raises several types on bad data
        raise CanSimpleError("decode", f"{MESSAGE_NAMES[cmd]}: {exc}") from None
    for name, value in values.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise CanSimpleError("non_finite", f"{MESSAGE_NAMES[cmd]}.{name} = {value}")
    return CanSimpleMessage(node_id=node_id, cmd=cmd, signals=dict(values))


# Convenience encoders (host -> axis) --------------------------------------------------

def set_input_vel(node_id: int, vel: float, torque_ff: float = 0.0) -> can.Message:
    """Set_Input_Vel: motor velocity set-point (rev/s) and torque feed-forward (Nm)."""
    return encode(node_id, Cmd.SET_INPUT_VEL, Input_Vel=float(vel),
                  Input_Torque_FF=float(torque_ff))


def set_axis_state(node_id: int, state: int) -> can.Message:
    return encode(node_id, Cmd.SET_AXIS_STATE, Axis_Requested_State=int(state))


def set_controller_mode(node_id: int, control_mode: int = ControlMode.VELOCITY_CONTROL,
                        input_mode: int = InputMode.VEL_RAMP) -> can.Message:
    return encode(node_id, Cmd.SET_CONTROLLER_MODE, Control_Mode=int(control_mode),
                  Input_Mode=int(input_mode))


def clear_errors(node_id: int) -> can.Message:
    return encode(node_id, Cmd.CLEAR_ERRORS, Identify=0)


def estop(node_id: int) -> can.Message:
    return encode(node_id, Cmd.ESTOP)


# Convenience encoders (axis -> host) --------------------------------------------------

def heartbeat(node_id: int, axis_error: int, axis_state: int, procedure_result: int = 0,
              trajectory_done: int = 0) -> can.Message:
    return encode(node_id, Cmd.HEARTBEAT, Axis_Error=int(axis_error), Axis_State=int(axis_state),
                  Procedure_Result=int(procedure_result),
                  Trajectory_Done_Flag=int(trajectory_done))


def encoder_estimates(node_id: int, pos: float, vel: float) -> can.Message:
    """Get_Encoder_Estimates (cyclic): motor position (rev) and velocity (rev/s)."""
    return encode(node_id, Cmd.GET_ENCODER_ESTIMATES, Pos_Estimate=float(pos),
                  Vel_Estimate=float(vel))
