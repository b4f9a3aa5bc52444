"""ODrive CANSimple encodings: the single home of the message layouts used by tt1d.

Two firmware versions, each with its DBC (the subset tt1d uses, layouts as in the
vendor's DBC; tests/test_cansimple.py compares them) and its error flags:

* ``"0.6"``: firmware 0.6.x (ODrive Pro, S1, Micro), ``config/odrive-cansimple.dbc``,
  errors `ODriveError` (``ODrive.Error``);
* ``"0.5"``: firmware 0.5.x (ODrive v3.x), ``config/odrive-cansimple-0.5.dbc``, errors
  `AxisError` (``Axis.Error``).

`protocol` returns the `CanSimple` of a version. Every frame is an 11-bit standard frame
with arbitration id ``node_id << 5 | cmd_id`` (node_id 0..63, cmd_id 0..31) and a
little-endian payload; frame ids in the DBCs are the cmd ids (node 0). Encoding goes
through cantools and always yields the DBC length.

Decoding reads frames the way the firmware does (0.5.6 source, can_simple.cpp): a
remote or zero-length frame of a message the axis sends is a request for it; other
frames must hold every byte their signals use (extra bytes are ignored; Clear_Errors may
be empty). Outside data never raises anything but `CanSimpleError` (a
`firmware_py.core.frames.BadFrameError`) whose ``reason`` (a
`firmware_py.core.reasons.BadFrameReason`, one of `GARBAGE_REASONS`) lets callers count
garbage by kind.

Units: velocities in motor rev/s, positions in motor rev, torque in Nm.
"""

from __future__ import annotations

import enum
import functools
import math
import struct
from dataclasses import dataclass, field

import can
import cantools

from drivers.config import MAX_NODE_ID
from firmware_py.core.frames import BadFrameError
from firmware_py.core.reasons import BadFrameReason
from firmware_py.data import data_file

#: The DBC of each firmware version (frame ids = cmd ids).
DBC_FILES = {"0.6": "odrive-cansimple.dbc", "0.5": "odrive-cansimple-0.5.dbc"}
DBC_FILE = DBC_FILES["0.6"]

MAX_CMD_ID = 0x1F
FLOAT32_MAX = 3.4028234663852886e38


class Cmd(enum.IntEnum):
    """CANSimple command ids (the low 5 bits of the arbitration id) tt1d knows."""

    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_ERROR = 0x03              # 0.6 only (0.5: Get_Motor_Error, not used)
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_VEL = 0x0D
    CLEAR_ERRORS = 0x18


#: DBC message name of each command.
MESSAGE_NAMES: dict[Cmd, str] = {
    Cmd.HEARTBEAT: "Heartbeat",
    Cmd.ESTOP: "Estop",
    Cmd.GET_ERROR: "Get_Error",
    Cmd.SET_AXIS_STATE: "Set_Axis_State",
    Cmd.GET_ENCODER_ESTIMATES: "Get_Encoder_Estimates",
    Cmd.SET_CONTROLLER_MODE: "Set_Controller_Mode",
    Cmd.SET_INPUT_VEL: "Set_Input_Vel",
    Cmd.CLEAR_ERRORS: "Clear_Errors",
}

#: Messages an axis sends (cyclically or on request); the others are host commands.
AXIS_TO_HOST = frozenset({Cmd.HEARTBEAT, Cmd.GET_ERROR, Cmd.GET_ENCODER_ESTIMATES})

#: Shortest payload, bytes, where it is not the bytes the signals use.
_MIN_LENGTH = {Cmd.CLEAR_ERRORS: 0}


class AxisState(enum.IntEnum):
    """ODrive axis states (``AxisState``; 0.5.x lacks 5 and 14)."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    SENSORLESS_CONTROL = 5
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13
    ANTICOGGING_CALIBRATION = 14


class ControlMode(enum.IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class ODriveError(enum.IntFlag):
    """Firmware 0.6.x error flags (``ODrive.Error``): the heartbeat's Axis_Error, Get_Error's
    Active_Errors and Disarm_Reason."""

    NONE = 0
    INITIALIZING = 0x00000001
    SYSTEM_LEVEL = 0x00000002
    TIMING_ERROR = 0x00000004
    MISSING_ESTIMATE = 0x00000008
    BAD_CONFIG = 0x00000010
    DRV_FAULT = 0x00000020
    MISSING_INPUT = 0x00000040
    DC_BUS_OVER_VOLTAGE = 0x00000100
    DC_BUS_UNDER_VOLTAGE = 0x00000200
    DC_BUS_OVER_CURRENT = 0x00000400
    DC_BUS_OVER_REGEN_CURRENT = 0x00000800
    CURRENT_LIMIT_VIOLATION = 0x00001000
    MOTOR_OVER_TEMP = 0x00002000
    INVERTER_OVER_TEMP = 0x00004000
    VELOCITY_LIMIT_VIOLATION = 0x00008000
    POSITION_LIMIT_VIOLATION = 0x00010000
    WATCHDOG_TIMER_EXPIRED = 0x01000000
    ESTOP_REQUESTED = 0x02000000
    SPINOUT_DETECTED = 0x04000000
    BRAKE_RESISTOR_DISARMED = 0x08000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


class AxisError(enum.IntFlag):
    """Firmware 0.5.x axis error flags (``Axis.Error``): the heartbeat's Axis_Error."""

    NONE = 0
    INVALID_STATE = 0x00000001
    MOTOR_FAILED = 0x00000040
    SENSORLESS_ESTIMATOR_FAILED = 0x00000080
    ENCODER_FAILED = 0x00000100
    CONTROLLER_FAILED = 0x00000200
    WATCHDOG_TIMER_EXPIRED = 0x00000800
    MIN_ENDSTOP_PRESSED = 0x00001000
    MAX_ENDSTOP_PRESSED = 0x00002000
    ESTOP_REQUESTED = 0x00004000
    HOMING_WITHOUT_ENDSTOP = 0x00020000
    OVER_TEMP = 0x00040000
    UNKNOWN_POSITION = 0x00080000


#: Reasons `CanSimpleError` can carry.
GARBAGE_REASONS = (BadFrameReason.EXTENDED_ID, BadFrameReason.REMOTE_OR_ERROR,
                   BadFrameReason.UNKNOWN_CMD, BadFrameReason.DLC, BadFrameReason.NON_FINITE,
                   BadFrameReason.DECODE)


class CanSimpleError(BadFrameError):
    """A CAN frame that is not a valid CANSimple message of the tt1d subset: ``reason``
    (one of `GARBAGE_REASONS`), message ``"<reason>: <detail>"``."""

    def __init__(self, reason: BadFrameReason, detail: str):
        super().__init__(f"{reason.value}: {detail}", reason)


@dataclass(frozen=True)
class CanSimpleMessage:
    """A decoded CANSimple frame: node id, command, the DBC signal values; ``request``:
    a remote or zero-length frame asking the axis for this message (no signals)."""

    node_id: int
    cmd: Cmd
    signals: dict = field(default_factory=dict)
    request: bool = False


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


class CanSimple:
    """The CANSimple of one firmware version (``"0.6"`` or ``"0.5"``): its DBC, its error
    flags (`errors`), encoders and the decoder. Build it with `protocol`."""

    def __init__(self, firmware: str):
        if firmware not in DBC_FILES:
            raise ValueError(f"firmware must be one of {sorted(DBC_FILES)}, got {firmware!r}")
        self.firmware = firmware
        self.database = cantools.database.load_string(
            data_file(DBC_FILES[firmware]).read_text(encoding="utf-8"), database_format="dbc")
        self.errors: type[enum.IntFlag] = ODriveError if firmware == "0.6" else AxisError
        self._messages = {Cmd(m.frame_id): m for m in self.database.messages}
        self.commands = frozenset(self._messages)
        self._min_length = {cmd: _MIN_LENGTH.get(cmd, _bytes_used(m))
                            for cmd, m in self._messages.items()}

    def message(self, cmd: Cmd) -> cantools.database.can.Message:
        """The DBC message of a command (KeyError when this version has none)."""
        return self._messages[Cmd(cmd)]

    # encoding ------------------------------------------------------------------------

    def encode(self, node_id: int, cmd: Cmd, **signals) -> can.Message:
        """One message as a standard-id `can.Message` of the DBC length.

        Raises ValueError for a bad node id, a command this version lacks, a missing,
        non-finite or out-of-range value.
        """
        cmd = Cmd(cmd)
        if cmd not in self._messages:
            raise ValueError(f"firmware {self.firmware} has no {MESSAGE_NAMES[cmd]}")
        msg_def = self._messages[cmd]
        for name, value in signals.items():
            if isinstance(value, float) and not (math.isfinite(value)
                                                 and abs(value) <= FLOAT32_MAX):
                raise ValueError(f"{MESSAGE_NAMES[cmd]}.{name} must be a finite float32, "
                                 f"got {value}")
        try:
            data = msg_def.encode(signals, strict=True) if msg_def.signals else b""
        except (cantools.database.EncodeError, KeyError, TypeError, OverflowError,
                struct.error) as exc:
            raise ValueError(f"cannot encode {MESSAGE_NAMES[cmd]}: {exc}") from None
        return can.Message(arbitration_id=arbitration_id(node_id, cmd), data=data,
                           is_extended_id=False, dlc=len(data))

    def heartbeat(self, node_id: int, axis_error: int, axis_state: int,
                  trajectory_done: bool = True) -> can.Message:
        """Heartbeat: error flags, axis state; the other fields as an axis without
        procedures or trajectories reports them (0.6: Procedure_Result SUCCESS; 0.5: no
        motor, encoder or controller error)."""
        fields = {"Axis_Error": int(axis_error), "Axis_State": int(axis_state),
                  "Trajectory_Done_Flag": int(bool(trajectory_done))}
        if self.firmware == "0.6":
            fields["Procedure_Result"] = 0
        else:
            fields.update(Motor_Error_Flag=0, Encoder_Error_Flag=0, Controller_Error_Flag=0)
        return self.encode(node_id, Cmd.HEARTBEAT, **fields)

    def encoder_estimates(self, node_id: int, pos: float, vel: float) -> can.Message:
        """Get_Encoder_Estimates: motor position (rev) and velocity (rev/s)."""
        return self.encode(node_id, Cmd.GET_ENCODER_ESTIMATES, Pos_Estimate=float(pos),
                           Vel_Estimate=float(vel))

    def get_error(self, node_id: int, active_errors: int, disarm_reason: int) -> can.Message:
        """Get_Error (0.6): active error flags and the reason of the last disarm."""
        return self.encode(node_id, Cmd.GET_ERROR, Active_Errors=int(active_errors),
                           Disarm_Reason=int(disarm_reason))

    def set_input_vel(self, node_id: int, vel: float, torque_ff: float = 0.0) -> can.Message:
        """Set_Input_Vel: motor velocity set-point (rev/s), torque feed-forward (Nm)."""
        return self.encode(node_id, Cmd.SET_INPUT_VEL, Input_Vel=float(vel),
                           Input_Torque_FF=float(torque_ff))

    def set_axis_state(self, node_id: int, state: int) -> can.Message:
        return self.encode(node_id, Cmd.SET_AXIS_STATE, Axis_Requested_State=int(state))

    def set_controller_mode(self, node_id: int,
                            control_mode: int = ControlMode.VELOCITY_CONTROL,
                            input_mode: int = InputMode.VEL_RAMP) -> can.Message:
        return self.encode(node_id, Cmd.SET_CONTROLLER_MODE, Control_Mode=int(control_mode),
                           Input_Mode=int(input_mode))

    def clear_errors(self, node_id: int) -> can.Message:
        """Clear_Errors (0.6: identify byte 0; 0.5: no payload)."""
        if self._messages[Cmd.CLEAR_ERRORS].signals:
            return self.encode(node_id, Cmd.CLEAR_ERRORS, Identify=0)
        return self.encode(node_id, Cmd.CLEAR_ERRORS)

    def estop(self, node_id: int) -> can.Message:
        return self.encode(node_id, Cmd.ESTOP)

    # decoding ------------------------------------------------------------------------

    def decode(self, msg: can.Message) -> CanSimpleMessage:
        """Decode a received frame; raises `CanSimpleError` (with ``reason``) on garbage."""
        if msg.is_extended_id:
            raise CanSimpleError(BadFrameReason.EXTENDED_ID,
                                 f"0x{msg.arbitration_id:x} is a 29-bit id")
        if msg.is_error_frame:
            raise CanSimpleError(BadFrameReason.REMOTE_OR_ERROR,
                                 f"error frame 0x{msg.arbitration_id:x}")
        node_id, cmd_id = split_id(msg.arbitration_id)
        msg_def = self._messages.get(cmd_id)
        if msg_def is None:
            raise CanSimpleError(BadFrameReason.UNKNOWN_CMD,
                                 f"cmd 0x{cmd_id:02x} (id 0x{msg.arbitration_id:03x}, "
                                 f"firmware {self.firmware})")
        cmd = Cmd(cmd_id)
        data = bytes(msg.data) if not msg.is_remote_frame else b""
        if cmd in AXIS_TO_HOST and (msg.is_remote_frame or not data):
            return CanSimpleMessage(node_id=node_id, cmd=cmd, request=True)
        if msg.is_remote_frame:
            raise CanSimpleError(BadFrameReason.REMOTE_OR_ERROR, f"remote {MESSAGE_NAMES[cmd]}")
        if len(data) < self._min_length[cmd]:
            raise CanSimpleError(BadFrameReason.DLC, f"{MESSAGE_NAMES[cmd]} needs "
                                 f"{self._min_length[cmd]} bytes, got {len(data)}")
        data = data[:msg_def.length].ljust(msg_def.length, b"\0")
        try:
            values = msg_def.decode(data, decode_choices=False) if msg_def.signals else {}
        except Exception as exc:  # noqa: BLE001 - cantools raises several types on bad data
            raise CanSimpleError(BadFrameReason.DECODE,
                                 f"{MESSAGE_NAMES[cmd]}: {exc}") from None
        for name, value in values.items():
            if isinstance(value, float) and not math.isfinite(value):
                raise CanSimpleError(BadFrameReason.NON_FINITE,
                                     f"{MESSAGE_NAMES[cmd]}.{name} = {value}")
        return CanSimpleMessage(node_id=node_id, cmd=cmd, signals=dict(values))

    def describe_error(self, code: int) -> str:
        """Human-readable error flags, e.g. ``0x1000000 (WATCHDOG_TIMER_EXPIRED)``."""
        code = int(code)
        known = [f for f in self.errors if int(f) and code & int(f) == int(f)]
        names = [f.name for f in known]
        rest = code & ~sum(int(f) for f in known)
        if rest:
            names.append(f"0x{rest:x}")
        return f"0x{code:x} ({'|'.join(names) or 'NONE'})"


def _bytes_used(msg_def) -> int:
    """Bytes a little-endian message's signals occupy."""
    return max(((s.start + s.length + 7) // 8 for s in msg_def.signals), default=0)


def protocol(firmware: str = "0.6") -> CanSimple:
    """The `CanSimple` of a firmware version (loaded once)."""
    return _protocol(firmware)


@functools.cache
def _protocol(firmware: str) -> CanSimple:
    return CanSimple(firmware)
