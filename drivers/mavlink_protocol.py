"""MAVLink encodings of the ArduPilot Rover link (pymavlink's default dialect, MAVLink 2):
Rover custom modes and the HEARTBEAT base_mode Rover sets for them, the "velocity + yaw
rate" setpoint mask, ArduPilot's telemetry stream groups and the message-interval
rules, result / enum names, the frame mapping between the paper and MAVLink, the
non-blocking receive (`drain`) and the UDP link pinned to one vehicle address (`UdpPeers`).
Shared by the driver (`drivers.mavlink_rover`) and the simulated vehicle
(`hil_sim.mavlink_vehicle`). MAVLink 2 is forced: MAVLINK20 is set before pymavlink is
imported here (its `mavutil` can be imported from this module), or the dialect is reloaded
by `ensure_mavlink2`.

Frame mapping (docs/mavlink.md, tested in tests/test_mavlink_rover.py):
* paper: v along the body forward axis (m/s); w = phi' > 0 turns counter-clockwise seen
  from above (NOTES §1, firmware_py.core.ports).
* MAVLink body frame FRD / NED: yaw rate > 0 turns clockwise seen from above (heading
  towards east from north). Hence vx = v, vy = 0, yaw_rate = -w.
* world: north = z, east = x, yaw = -phi (`pose_to_ned` / `ned_to_pose`).
"""

from __future__ import annotations

import math
import os
import time
from collections import OrderedDict
from collections.abc import Callable

from drivers.udp_drops import DropCountingReceiver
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
#: Rover modes that read the pilot's sticks (`has_manual_input`, Rover/mode.h).
ROVER_MANUAL_INPUT_MODES = frozenset(ROVER_MODES[m] for m in (
    "MANUAL", "ACRO", "STEERING", "INITIALISING"))
#: Rover modes that navigate by themselves (`is_autopilot_mode`, Rover/mode.h).
ROVER_AUTOPILOT_MODES = frozenset(ROVER_MODES[m] for m in (
    "LOITER", "FOLLOW", "DOCK", "CIRCLE", "AUTO", "RTL", "SMART_RTL", "GUIDED"))
#: Rover modes that refuse arming (`allows_arming` false, Rover/mode.h).
ROVER_UNARMABLE_MODES = frozenset(ROVER_MODES[m] for m in ("RTL", "SMART_RTL", "INITIALISING"))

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


#: ArduPilot's telemetry stream groups (SRn_* parameters, REQUEST_DATA_STREAM ids) of the
#: messages tt1d reads or the HIL vehicle sends (libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp).
STREAM_OF_MESSAGE: dict[str, int] = {
    "SYS_STATUS": mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,     # SRn_EXT_STAT
    "GLOBAL_POSITION_INT": mavlink.MAV_DATA_STREAM_POSITION,   # SRn_POSITION
    "LOCAL_POSITION_NED": mavlink.MAV_DATA_STREAM_POSITION,
    "ATTITUDE": mavlink.MAV_DATA_STREAM_EXTRA1,                # SRn_EXTRA1
}
#: The streams the driver reads and asks for (ODOMETRY is used when a vehicle sends it).
DRIVER_STREAMS = ("ATTITUDE", "LOCAL_POSITION_NED")
#: Longest and shortest message interval ArduPilot keeps, s (set_message_interval).
MAX_INTERVAL_S, MIN_INTERVAL_S = 60.0, 0.001
#: MAV_CMD_SET_MESSAGE_INTERVAL param2 values with a meaning of their own.
INTERVAL_DEFAULT, INTERVAL_DISABLED = 0, -1


def message_id(name: str) -> int:
    """MAVLink message id of a message name ('ATTITUDE' -> 30)."""
    return int(getattr(mavlink, f"MAVLINK_MSG_ID_{name}"))


def message_name(msg_id: int) -> str | None:
    """Message name of a MAVLink message id (None if the dialect has none)."""
    cls = mavlink.mavlink_map.get(int(msg_id))
    return cls.msgname if cls is not None else None


def interval_us(rate_hz: float) -> int:
    """SET_MESSAGE_INTERVAL param2 for a rate in Hz (> 0)."""
    return max(1, int(round(1e6 / float(rate_hz))))


def interval_period(param: float, default_s: float | None) -> tuple[bool, float | None]:
    """(valid, period s or None = off) of a SET_MESSAGE_INTERVAL param2 (us): 0 = the
    message's default period (`default_s`, None: it has none: not valid), -1 = off,
    other values clamped to 1 ms .. 60 s like ArduPilot; other negatives are not valid."""
    if not math.isfinite(param):
        return False, None
    value = int(param)
    if value == INTERVAL_DEFAULT:
        return default_s is not None, default_s
    if value == INTERVAL_DISABLED:
        return True, None
    if value < 0:
        return False, None
    return True, min(MAX_INTERVAL_S, max(MIN_INTERVAL_S, value * 1e-6))


def rover_base_mode(mode: int, armed: bool) -> int:
    """HEARTBEAT base_mode of ArduPilot Rover in custom mode `mode`
    (GCS_MAVLINK_Rover::base_mode, STICK_MIXING = 0)."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if mode in ROVER_MANUAL_INPUT_MODES:
        base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    if mode in ROVER_AUTOPILOT_MODES:
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed and mode != ROVER_MODES["INITIALISING"]:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return base


def rover_system_status(mode: int) -> int:
    """HEARTBEAT system_status of ArduPilot Rover without failsafes
    (GCS_MAVLINK_Rover::vehicle_system_status)."""
    if mode == ROVER_MODES["INITIALISING"]:
        return mavlink.MAV_STATE_CALIBRATING
    if mode == ROVER_MODES["HOLD"]:
        return mavlink.MAV_STATE_STANDBY
    return mavlink.MAV_STATE_ACTIVE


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
#: Addresses a UDP link writes to before it is pinned (the most recent senders), and how
#: long one is kept after its last datagram, s.
UNPINNED_PEERS, UNPINNED_PEER_TTL = 4, 5.0
#: Linux socket option: the kernel's count of datagrams dropped on a full receive buffer,
#: delivered with each datagram (not exported by the socket module).
_UDP_MAX_PACKET_LEN = 65535


class UdpPeers:
    """The addresses a pymavlink UDP connection reads from and writes to, pinned to
    one vehicle. pymavlink's udpin adds every sender to `conn.clients` and writes every
    message to all of them, so a flood from many source ports grows the fan-out without
    bound; this takes over the connection's receive path (`recv`, used by `drain`) and,
    on udpin, its client set:

    * unpinned: every datagram is parsed and handled; output goes to the
      `UNPINNED_PEERS` addresses heard from most recently, each for
      `UNPINNED_PEER_TTL` s after its last datagram.
    * pinned (the first HEARTBEAT of `system`/`component` came from an address, or
      `address` is fixed): datagrams from any other address are dropped unparsed and
      counted (`foreign_address`); output goes to the pinned address only.
    * re-pin: once the pinned address has sent no such HEARTBEAT for `repin_after` s,
      datagrams from other addresses are parsed, and the first carrying one moves the
      pin there (`repins`); the rest are dropped and counted. Never with a fixed
      `address`.

    `kernel_drops`: datagrams the kernel dropped because the receive buffer was full
    (Linux SO_RXQ_OVFL; stays 0 elsewhere). Times `now` are the caller's clock, s.
    """

    def __init__(self, conn, system: int, component: int, repin_after: float,
                 address: tuple[str, int] | None = None):
        self._conn = conn
        self._sock = conn.port
        self._server = bool(conn.udp_server)
        self._target = (int(system), int(component))
        self._repin_after = float(repin_after)
        self._fixed = address is not None
        self._pinned: tuple[str, int] | None = address
        self._pinned_hb = -math.inf
        self._recent: OrderedDict[tuple[str, int], float] = OrderedDict()
        self.foreign_address = 0
        self.repins = 0
        self.last_foreign: tuple[str, int] | None = None
        self._rx = DropCountingReceiver(self._sock)
        self._publish()

    @property
    def pinned(self) -> tuple[str, int] | None:
        """The vehicle's (host, port), None before the first heartbeat."""
        return self._pinned

    @property
    def fixed(self) -> bool:
        return self._fixed

    @property
    def kernel_drops(self) -> int:
        return self._rx.drops

    def recv(self) -> tuple[bytes, tuple[str, int] | None]:
        """The next datagram and its sender, (b"", None) when none is pending."""
        try:
            data, addr = self._rx.recvfrom(_UDP_MAX_PACKET_LEN)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b"", None
        return data, addr

    def admit(self, addr: tuple[str, int], now: float) -> bool:
        """Whether a datagram from `addr` is to be parsed (False: dropped, counted)."""
        if self._pinned is None or addr == self._pinned:
            return True
        if not self._fixed and now - self._pinned_hb > self._repin_after:
            return True
        self._drop(addr)
        return False

    def observe(self, addr: tuple[str, int], msgs: list, now: float) -> bool:
        """Note the parsed messages of a datagram `admit` let through; whether they are
        to be handled (False: dropped, counted)."""
        beat = any(m.get_type() == "HEARTBEAT"
                   and (m.get_srcSystem(), m.get_srcComponent()) == self._target for m in msgs)
        if addr == self._pinned:
            if beat:
                self._pinned_hb = now
            return True
        if self._pinned is None:
            self._recent[addr] = now
            self._recent.move_to_end(addr)
            while len(self._recent) > UNPINNED_PEERS:
                self._recent.popitem(last=False)
            if beat:
                self._pin(addr, now)
            else:
                self._publish(now)
            return True
        if beat:   # the pinned address has been silent past repin_after
            self.repins += 1
            self._pin(addr, now)
            return True
        self._drop(addr)
        return False

    def expire(self, now: float) -> None:
        """Forget unpinned peers silent for `UNPINNED_PEER_TTL` s."""
        if self._pinned is None and self._recent:
            stale = [a for a, t in self._recent.items() if now - t > UNPINNED_PEER_TTL]
            for a in stale:
                del self._recent[a]
            if stale:
                self._publish(now)

    def write_targets(self) -> set:
        """The addresses the connection writes to (udpin: its clients; udpout: its
        destination)."""
        return set(self._conn.clients) if self._server else {self._conn.destination_addr}

    def _drop(self, addr: tuple[str, int]) -> None:
        self.foreign_address += 1
        self.last_foreign = addr

    def _pin(self, addr: tuple[str, int], now: float) -> None:
        self._pinned, self._pinned_hb = addr, now
        self._recent.clear()
        self._publish()

    def _publish(self, now: float | None = None) -> None:
        if not self._server:
            return
        if self._pinned is not None:
            peers = [self._pinned]
        else:
            peers = [a for a, t in self._recent.items()
                     if now is None or now - t <= UNPINNED_PEER_TTL]
        wall = time.time()
        self._conn.clients = set(peers)
        self._conn.clients_last_alive = dict.fromkeys(peers, wall)


def _reset_parser(mav) -> int:
    """Drop whatever the parser holds (an incomplete packet); returns the bytes dropped."""
    dropped = mav.buf_len()
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    return dropped


def drain(conn, handle: Callable, limit: int = _MAX_MESSAGES_PER_POLL,
          peers: UdpPeers | None = None, now: float = 0.0) -> int:
    """Read the messages pending on `conn` without blocking, at most `limit` datagrams
    (UDP) or messages, and pass each to `handle(msg)` (BAD_DATA included); returns how
    many datagrams/messages were read (dropped ones included).

    UDP: a MAVLink packet never spans datagrams, so each datagram is parsed on its own
    and an incomplete packet left by one (garbage, truncation) is dropped instead of
    swallowing the next datagram's valid packets. With `peers` (a `UdpPeers` of this
    connection; `now` its clock, s) datagrams are read through it and only those it
    admits are parsed and handled; without, through pymavlink's `recv` (which adds every
    sender to a udpin connection's clients). Streams (TCP, serial) are parsed
    continuously by pymavlink's `recv_msg`.
    """
    count = 0
    if isinstance(conn, mavutil.mavudp):
        while count < limit:
            if peers is None:
                data, addr = conn.recv(), None
            else:
                data, addr = peers.recv()
            if not data:
                break
            count += 1
            if peers is not None and not peers.admit(addr, now):
                continue
            mav = conn.mav
            if mav.buf_len():
                _reset_parser(mav)
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - a corrupt packet must not kill the link
                _reset_parser(mav)
                continue
            if peers is not None and not peers.observe(addr, msgs, now):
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
