"""MAVLink encodings of the ArduPilot Rover link (pymavlink's default dialect, MAVLink 2):
Rover custom modes, the "velocity + yaw rate" setpoint mask, result / enum names, the
frame mapping between the paper and MAVLink, and the non-blocking receive (`drain`).
Shared by the driver (`drivers.mavlink_rover`) and the simulated vehicle
(`hil_sim.mavlink_vehicle`). MAVLink 2 is forced: MAVLINK20 is set before pymavlink is
imported here (its `mavutil` can be imported from this module), or the dialect is reloaded
by `ensure_mavlink2`.

Frame mapping (docs/mavlink.md, tested in tests/test_mavlink_rover.py):
* paper: v along the body forward axis (m/s); w = phi' > 0 turns counter-clockwise seen
  from above (NOTES §1, drivers.base).
* MAVLink body frame FRD / NED: yaw rate > 0 turns clockwise seen from above (heading
  towards east from north). Hence vx = v, vy = 0, yaw_rate = -w.
* world: north = z, east = x, yaw = -phi (`pose_to_ned` / `ned_to_pose`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable

from firmware_py.core.angles import wrap

os.environ.setdefault("MAVLINK20", "1")   # before pymavlink is imported
from pymavlink import mavutil


def ensure_mavlink2():
    """Make pymavlink's active dialect MAVLink 2 (even if imported earlier without
    MAVLINK20) and return the dialect module."""
    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        os.environ["MAVLINK20"] = "1"
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil.mavlink


mavlink = ensure_mavlink2()

#: ArduPilot Rover custom modes (ArduPilot Rover/mode.h).
ROVER_MODES: dict[str, int] = {
    "MANUAL": 0, "ACRO": 1, "STEERING": 3, "HOLD": 4, "LOITER": 5, "FOLLOW": 6,
    "SIMPLE": 7, "DOCK": 8, "CIRCLE": 9, "AUTO": 10, "RTL": 11, "SMART_RTL": 12,
    "GUIDED": 15, "INITIALISING": 16,
}
ROVER_MODE_NAMES: dict[int, str] = {v: k for k, v in ROVER_MODES.items()}

#: POSITION_TARGET_TYPEMASK "velocity + yaw rate": ignore x, y, z, vz, afx, afy, afz, yaw
#: (1 + 2 + 4 + 32 + 64 + 128 + 256 + 1024 = 1511 = 0x5E7; Rover's documented "Vel+Yaw Rate").
TYPE_MASK_VELOCITY_YAW_RATE = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)

#: Bytes of text in one STATUSTEXT (longer text goes out in chunks).
STATUSTEXT_LEN = 50
_MAX_MESSAGES_PER_POLL = 2000


def result_name(result: int) -> str:
    """'DENIED' for MAV_RESULT_DENIED, etc."""
    entry = mavlink.enums["MAV_RESULT"].get(int(result))
    return entry.name.replace("MAV_RESULT_", "") if entry else f"result {result}"


def enum_name(enum: str, value: int, prefix: str) -> str:
    entry = mavlink.enums[enum].get(int(value))
    return entry.name.replace(prefix, "") if entry else str(value)


def mode_name(custom_mode: int) -> str:
    """Rover mode name of a custom mode number ('GUIDED' for 15, 'mode 42' if unknown)."""
    return ROVER_MODE_NAMES.get(int(custom_mode), f"mode {custom_mode}")


# --------------------------------------------------------------------- frame mapping
def body_ned_command(v: float, w: float) -> tuple[float, float]:
    """Paper (v m/s, w rad/s CCW from above) -> MAVLink BODY_NED (vx m/s, yaw_rate rad/s,
    clockwise from above). Non-finite values mean zero."""
    v = float(v) if math.isfinite(v) else 0.0
    w = float(w) if math.isfinite(w) else 0.0
    return v, -w


def paper_velocity(vx_forward: float, yaw_rate: float) -> tuple[float, float]:
    """Inverse of `body_ned_command`: MAVLink (forward m/s, yaw rate rad/s) -> (v, w)."""
    return float(vx_forward), -float(yaw_rate)


def pose_to_ned(x: float, z: float, phi: float) -> tuple[float, float, float]:
    """Paper pose (x m, z m, phi rad) -> (north m, east m, yaw rad in (-pi, pi])."""
    yaw = -phi
    return float(z), float(x), wrap(yaw)


def ned_to_pose(north: float, east: float, yaw: float) -> tuple[float, float, float]:
    """(north m, east m, yaw rad) -> paper pose (x m, z m, phi rad)."""
    return float(east), float(north), -float(yaw)


# --------------------------------------------------------------------- receiving
def _reset_parser(mav) -> int:
    """Drop whatever the parser holds (an incomplete packet); returns the bytes dropped."""
    dropped = mav.buf_len()
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    return dropped


def drain(conn, handle: Callable, limit: int = _MAX_MESSAGES_PER_POLL) -> int:
    """Read every message pending on `conn` without blocking and pass each to
    `handle(msg)` (BAD_DATA included); returns how many datagrams/messages were read.

    UDP: a MAVLink packet never spans datagrams, so each datagram is parsed on its own
    and an incomplete packet left by one (garbage, truncation) is dropped instead of
    swallowing the next datagram's valid packets. Streams (TCP, serial) are parsed
    continuously by pymavlink's `recv_msg`.
    """
    count = 0
    if isinstance(conn, mavutil.mavudp):
        while count < limit:
            data = conn.recv()
            if not data:
                break
            count += 1
            mav = conn.mav
            if mav.buf_len():
                _reset_parser(mav)
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - a corrupt packet must not kill the link
                _reset_parser(mav)
                continue
            for msg in msgs:
                if msg.get_type() != "BAD_DATA":
                    conn.post_message(msg)
                handle(msg)
        return count
    while count < limit:
        try:
            msg = conn.recv_msg()
        except Exception:  # noqa: BLE001 - a corrupt packet must not kill the link
            _reset_parser(conn.mav)
            break
        if msg is None:
            break
        count += 1
        handle(msg)
    return count
