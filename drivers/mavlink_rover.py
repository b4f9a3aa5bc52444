"""MAVLink base driver for an ArduPilot Rover autopilot (pymavlink, MAVLink 2).

The controller is an onboard computer on the vehicle's MAVLink network. It sends its
own HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, 1 Hz), waits for the vehicle's
heartbeat, checks that the vehicle is an ArduPilot Rover, asks for the telemetry it
reads (MAV_CMD_SET_MESSAGE_INTERVAL for ATTITUDE and LOCAL_POSITION_NED at
`stream_rate`; REQUEST_DATA_STREAM for their stream groups when the vehicle refuses or
does not answer, as firmware before SET_MESSAGE_INTERVAL does), switches it to GUIDED
(COMMAND_LONG MAV_CMD_DO_SET_MODE, custom mode 15), arms it
(MAV_CMD_COMPONENT_ARM_DISARM), checking each COMMAND_ACK (with retries), then
streams one SET_POSITION_TARGET_LOCAL_NED per loop cycle in MAV_FRAME_BODY_NED with
the type mask "velocity + yaw rate" (1511 = 0x5E7). The asked streams must arrive within
`stream_timeout` and never fall silent that long; otherwise the driver faults.

Everything is non-blocking: `arm(now)` and `poll(now)` advance a small state machine
(wait heartbeat -> ask for streams -> set GUIDED -> arm -> confirm by heartbeat and
telemetry -> ready) on the loop's clock `now` (s); no call waits on I/O.

The encodings and the frame mapping (vx = v, yaw_rate = -w; north = z, east = x,
yaw = -phi) live in `drivers.mavlink_protocol`, the .tlog writer in
`drivers.mavlink_tlog`; this module holds the configuration section
(`MavlinkTransportConfig`), `open_connection` and the driver.

On UDP the link is pinned to the vehicle's address (`drivers.mavlink_protocol.UdpPeers`):
output goes to that address only, input from any other is dropped and counted, at most
`max_rx_per_poll` datagrams are read per poll, and a flood is logged (one line per
`FLOOD_LOG_INTERVAL` s at most) and counted.

Supported autopilot: ArduPilot Rover only (MAV_AUTOPILOT_ARDUPILOTMEGA with
MAV_TYPE_GROUND_ROVER). Any other vehicle is refused with a clear error: PX4's
differential rover ignores the yaw rate of offboard velocity setpoints, so the
control law's w would be lost.
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

from drivers.config import MavlinkTransportConfig
from drivers.mavlink_protocol import (
    DRIVER_STREAMS,
    STATUSTEXT_LEN,
    STREAM_OF_MESSAGE,
    TYPE_MASK_VELOCITY_YAW_RATE,
    UdpPeers,
    body_ned_command,
    drain,
    ensure_mavlink2,
    enum_name,
    interval_us,
    mavutil,  # pymavlink, imported there once MAVLINK20 is set
    message_id,
    mode_name,
    ned_to_pose,
    paper_velocity,
    result_name,
)
from drivers.mavlink_tlog import TlogWriter
from firmware_py.core.ports import NOTIFY_SEVERITY_INFO, BaseDriver, BaseFeedback, DriverError

mavlink = ensure_mavlink2()
log = logging.getLogger("tt1d.mavlink")

#: Shortest interval between two flood log lines, s (loop clock).
FLOOD_LOG_INTERVAL = 5.0
#: Counters whose growth is a flood (logged, rate-limited).
_FLOOD_COUNTERS = ("foreign_address", "rx_limited", "kernel_drops")

#: COMMAND_ACK results that end an attempt (no retry): the vehicle said no.
_REFUSALS = (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_FAILED,
             mavlink.MAV_RESULT_UNSUPPORTED)


def open_connection(config: MavlinkTransportConfig):
    """The single place that turns the configured transport string into a pymavlink
    connection. Raises `DriverError` when it cannot be opened."""
    ensure_mavlink2()
    try:
        conn = mavutil.mavlink_connection(
            config.connection, baud=config.baud, source_system=config.source_system,
            source_component=config.source_component, retries=1, reconnect_delay=0.2)
    except Exception as exc:  # noqa: BLE001 - socket, serial and pymavlink's own errors
        raise DriverError(f"cannot open MAVLink connection {config.connection!r}: {exc}") from None
    # this link speaks MAVLink 2 from the first byte (no auto-detection)
    conn.first_byte = False
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    if config.signing_secret is not None:
        conn.setup_signing(config.signing_secret, sign_outgoing=True,
                           allow_unsigned_callback=None, link_id=config.signing_link_id)
    return conn


# --------------------------------------------------------------------- driver
CLOSED, IDLE, WAIT_HEARTBEAT, STREAMS, SET_MODE, ARMING, CONFIRM, READY, STOPPED, FAULT = (
    "closed", "idle", "wait_heartbeat", "streams", "set_mode", "arming", "confirm", "ready",
    "stopped", "fault")
#: States in which the asked telemetry streams are checked.
_STREAM_CHECKED = (SET_MODE, ARMING, CONFIRM, READY)
#: States set up with one vehicle: a re-pin to another address is a lost link.
_LINK_IN_USE = (STREAMS, SET_MODE, ARMING, CONFIRM, READY)


@dataclass
class _Pending:
    """A COMMAND_LONG awaiting its COMMAND_ACK."""

    command: int
    params: tuple[float, ...]
    what: str
    sent_at: float
    attempts: int = 1


class MavlinkRoverDriver(BaseDriver):
    """ArduPilot Rover in GUIDED mode as a `BaseDriver` (see the module docstring).

    `connection_factory(config)` and `wall_clock()` (s since the epoch, tlog stamps only)
    can be injected for tests; `now` arguments are the loop clock (s).
    """

    def __init__(self, config: MavlinkTransportConfig | None = None, *,
                 connection_factory: Callable = open_connection,
                 wall_clock: Callable[[], float] = time.time):
        self.config = config or MavlinkTransportConfig()
        self._factory = connection_factory
        self._wall = wall_clock
        self._conn = None
        self._tlog: TlogWriter | None = None
        self._state = CLOSED
        self._error: str | None = None
        self._deadline = math.inf
        self._pending: _Pending | None = None
        self._last_hb_sent = -math.inf
        self._t0: float | None = None
        self._now = 0.0
        self._statustext_id = 0
        self._peers: UdpPeers | None = None
        self._flood_logged_at = -math.inf
        self._flood_base: dict[str, int] = {}
        self._reset_vehicle_state()

    def _reset_vehicle_state(self) -> None:
        self._hb_seen = False
        self._hb_after_ack = False
        self._last_hb_rx: float | None = None
        self._last_rx: float | None = None
        self._vehicle_type: int | None = None
        self._vehicle_autopilot: int | None = None
        self._mode: int | None = None
        self._armed = False
        self._yaw = math.nan
        self._yaw_rate = math.nan
        self._ned = (math.nan, math.nan, math.nan)
        self._ned_vel = (math.nan, math.nan)
        self._odom_v = math.nan
        self._odom_w = math.nan
        self._odom_t: float | None = None
        self._lpos_t: float | None = None
        self._streams = _StreamWatch()
        self.counters = {"rx": 0, "ignored_foreign": 0, "bad_data": 0, "tx_setpoints": 0,
                         "acks": 0, "foreign_address": 0, "repins": 0, "rx_limited": 0,
                         "kernel_drops": 0}

    # ------------------------------------------------------------------ properties
    @property
    def state(self) -> str:
        """Enabling state: closed, idle, wait_heartbeat, streams, set_mode, arming, confirm,
        ready, stopped or fault."""
        return self._state

    @property
    def connection(self):
        """The pymavlink connection (None before `open`)."""
        return self._conn

    @property
    def peers(self) -> UdpPeers | None:
        """The UDP link's pinned peer set (None: not UDP, or not open)."""
        return self._peers

    # ------------------------------------------------------------------ BaseDriver
    def open(self) -> None:
        if self._conn is not None:
            return
        self._conn = self._factory(self.config)
        if isinstance(self._conn, mavutil.mavudp):
            try:
                self._peers = UdpPeers(self._conn, self.config.target_system,
                                       self.config.target_component, self.config.link_timeout,
                                       address=self._fixed_address())
            except DriverError:
                with contextlib.suppress(Exception):
                    self._conn.close()
                self._conn = None
                raise
        if self.config.record_tlog:
            self._tlog = TlogWriter(self.config.record_tlog, self._wall)
        self._conn.mav.set_send_callback(self._on_send)
        self._state = IDLE

    def arm(self, now: float) -> None:
        if self._conn is None:
            raise DriverError("MAVLink driver: open() must be called before arm()")
        self._now = now
        if self._t0 is None:
            self._t0 = now
        if self._state in (IDLE, STOPPED):
            self._state = WAIT_HEARTBEAT
            self._deadline = now + self.config.heartbeat_timeout
        self._service(now)

    def send_velocity(self, v: float, w: float, now: float) -> None:
        if self._conn is None:
            return
        self._now = now
        self._send_heartbeat_if_due(now)
        if self._state != READY:
            return
        self._send_setpoint(*body_ned_command(v, w), now)

    def poll(self, now: float) -> BaseFeedback:
        if self._conn is not None:
            self._now = now
            if self._t0 is None:
                self._t0 = now
            self._service(now)
        return self.feedback()

    def stop(self) -> None:
        """Zero velocity, then ask for HOLD (fire and forget; never raises)."""
        if self._conn is None:
            return
        with contextlib.suppress(Exception):   # stop must never raise
            if self._hb_seen:
                self._send_setpoint(0.0, 0.0, self._now)
                self._send_command(mavlink.MAV_CMD_DO_SET_MODE,
                                   (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                                    float(self.config.hold_mode)), 0)
        self._pending = None
        if self._state != CLOSED:
            self._state = STOPPED
        if self._tlog is not None:
            self._tlog.flush()

    def close(self) -> None:
        if self._conn is None:
            return
        with contextlib.suppress(Exception):   # the transport is dropped either way
            self._conn.close()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        self._conn = None
        self._peers = None
        self._state = CLOSED

    # ------------------------------------------------------------------ extras
    def clear(self) -> None:
        """Clear a latched error; the next `arm` restarts the enabling sequence."""
        self._error = None
        self._pending = None
        if self._state in (FAULT, STOPPED):
            self._state = IDLE if self._conn is not None else CLOSED

    def notify(self, text: str, severity: int = NOTIFY_SEVERITY_INFO) -> None:
        """Send STATUSTEXT (e.g. a phase change) for the ground station; severity is
        MAV_SEVERITY (the syslog scale). Text longer than 50 bytes goes out in chunks
        (MAVLink 2 id / chunk_seq). Never raises."""
        if self._conn is None:
            return
        data = str(text).encode("ascii", "replace")
        chunks = [data[i:i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)] or [b""]
        msg_id = 0
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
            msg_id = self._statustext_id
        with contextlib.suppress(Exception):   # a notification must never stop the caller
            for seq, chunk in enumerate(chunks):
                self._conn.mav.statustext_send(int(severity), chunk, id=msg_id, chunk_seq=seq)

    def feedback(self) -> BaseFeedback:
        v, w = math.nan, math.nan
        if self._odom_t is not None and (self._lpos_t is None or self._odom_t >= self._lpos_t):
            v, w = self._odom_v, self._odom_w
        elif self._lpos_t is not None and math.isfinite(self._yaw):
            vn, ve = self._ned_vel
            v = vn * math.cos(self._yaw) + ve * math.sin(self._yaw)
            w = paper_velocity(0.0, self._yaw_rate)[1]
        extra = {
            "state": self._state,
            "mode": mode_name(self._mode) if self._mode is not None else None,
            "armed": bool(self._armed),
            "yaw_ned": self._yaw,
            "position_ned": self._ned,
            "pose_local": (ned_to_pose(self._ned[0], self._ned[1], self._yaw)
                           if math.isfinite(self._yaw) else (math.nan,) * 3),
            "stream_method": self._streams.method,
            "stream_rates_hz": self._streams.rates(),
            "vehicle_address": (_address_text(self._peers.pinned)
                                if self._peers is not None and self._peers.pinned else None),
            **self.counters,
        }
        return BaseFeedback(ready=self._state == READY, error=self._error,
                            last_rx=self._last_rx, v=v, w=w, extra=extra)

    # ------------------------------------------------------------------ internals
    def _fault(self, text: str) -> None:
        if self._error is None:
            self._error = text
        self._pending = None
        self._state = FAULT

    def _boot_ms(self, now: float) -> int:
        t0 = self._t0 if self._t0 is not None else now
        return int(max(0.0, now - t0) * 1000.0) & 0xFFFFFFFF

    def _on_send(self, msg) -> None:
        if self._tlog is not None:
            self._tlog.write(msg.get_msgbuf())

    def _send_heartbeat_if_due(self, now: float) -> None:
        if now - self._last_hb_sent < 1.0 / self.config.heartbeat_rate:
            return
        self._last_hb_sent = now
        self._conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                      mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                      mavlink.MAV_STATE_ACTIVE)
        if self._tlog is not None:
            self._tlog.flush()

    def _send_setpoint(self, vx: float, yaw_rate: float, now: float) -> None:
        c = self.config
        self._conn.mav.set_position_target_local_ned_send(
            self._boot_ms(now), c.target_system, c.target_component,
            mavlink.MAV_FRAME_BODY_NED, TYPE_MASK_VELOCITY_YAW_RATE,
            0.0, 0.0, 0.0, vx, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, yaw_rate)
        self.counters["tx_setpoints"] += 1

    def _send_command(self, command: int, params: tuple[float, ...], confirmation: int) -> None:
        p = (tuple(params) + (0.0,) * 7)[:7]
        self._conn.mav.command_long_send(self.config.target_system, self.config.target_component,
                                         command, confirmation & 0xFF, *p)

    def _start_command(self, command: int, params: tuple[float, ...], what: str,
                       now: float) -> None:
        self._pending = _Pending(command, params, what, now)
        self._send_command(command, params, 0)

    def _fixed_address(self) -> tuple[str, int] | None:
        if self.config.vehicle_address is None:
            return None
        host, _, port = self.config.vehicle_address.rpartition(":")
        try:
            return socket.gethostbyname(host), int(port)
        except OSError as exc:
            raise DriverError(f"cannot resolve vehicle_address "
                              f"{self.config.vehicle_address!r}: {exc}") from None

    def _service(self, now: float) -> None:
        self._send_heartbeat_if_due(now)
        peers = self._peers
        pinned = peers.pinned if peers is not None else None
        limit = self.config.max_rx_per_poll
        try:
            read = drain(self._conn, lambda m: self._handle(m, now), limit, peers, now)
        except OSError as exc:
            self._fault(f"MAVLink link I/O error: {exc}")
            read = 0
        if read >= limit:
            self.counters["rx_limited"] += 1
        if peers is not None:
            peers.expire(now)
            self._note_peers(peers, pinned, now)
        self._advance(now)

    def _note_peers(self, peers: UdpPeers, before, now: float) -> None:
        """Counters of the pinned link; one log line per pin, re-pin and (rate-limited)
        flood."""
        c = self.counters
        c["foreign_address"], c["kernel_drops"] = peers.foreign_address, peers.kernel_drops
        c["repins"] = peers.repins
        who = f"vehicle {self.config.target_system}/{self.config.target_component}"
        if peers.pinned != before and before is None:
            log.info("MAVLink link pinned to %s at %s", who, _address_text(peers.pinned))
        elif peers.pinned != before:
            log.warning("MAVLink link re-pinned: %s now at %s (was %s, no heartbeat there for "
                        "over %g s)", who, _address_text(peers.pinned), _address_text(before),
                        self.config.link_timeout)
            if self._state in _LINK_IN_USE:   # a restarted vehicle is not the one set up
                self._fault(f"MAVLink link lost: no heartbeat from {_address_text(before)} for "
                            f"over {self.config.link_timeout:g} s (link_timeout); {who} now "
                            f"sends from {_address_text(peers.pinned)}")
        if now - self._flood_logged_at < FLOOD_LOG_INTERVAL:
            return
        grown = {k: c[k] - self._flood_base.get(k, 0) for k in _FLOOD_COUNTERS}
        if not any(grown.values()):
            return
        since = ("" if math.isinf(self._flood_logged_at)
                 else f" in the last {now - self._flood_logged_at:.1f} s")
        last = _address_text(peers.last_foreign) if peers.last_foreign else "-"
        log.warning("MAVLink flood%s: %d datagrams from other addresses dropped (last from "
                    "%s), %d dropped by the kernel, input limit (%d per poll) reached in %d "
                    "polls; link pinned to %s", since, grown["foreign_address"], last,
                    grown["kernel_drops"], self.config.max_rx_per_poll, grown["rx_limited"],
                    _address_text(peers.pinned) if peers.pinned else "nobody yet")
        self._flood_logged_at = now
        self._flood_base = {k: c[k] for k in _FLOOD_COUNTERS}

    def _from_vehicle(self, msg) -> bool:
        return (msg.get_srcSystem() == self.config.target_system
                and msg.get_srcComponent() == self.config.target_component)

    def _handle(self, msg, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["bad_data"] += 1
            return
        if self._tlog is not None:
            self._tlog.write(msg.get_msgbuf())
        if not self._from_vehicle(msg):
            self.counters["ignored_foreign"] += 1
            return
        self.counters["rx"] += 1
        self._last_rx = now
        self._streams.arrived(mtype, now)
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, now)
        elif mtype == "COMMAND_ACK":
            self._on_ack(msg, now)
        elif mtype == "ATTITUDE":
            self._yaw, self._yaw_rate = float(msg.yaw), float(msg.yawspeed)
        elif mtype == "LOCAL_POSITION_NED":
            self._ned = (float(msg.x), float(msg.y), float(msg.z))
            self._ned_vel = (float(msg.vx), float(msg.vy))
            self._lpos_t = now
        elif mtype == "ODOMETRY" and msg.child_frame_id in (mavlink.MAV_FRAME_BODY_FRD,
                                                            mavlink.MAV_FRAME_BODY_NED):
            self._odom_v, self._odom_w = paper_velocity(msg.vx, msg.yawspeed)
            self._odom_t = now

    def _on_heartbeat(self, msg, now: float) -> None:
        self._hb_seen = True
        self._last_hb_rx = now
        self._vehicle_type = int(msg.type)
        self._vehicle_autopilot = int(msg.autopilot)
        self._mode = int(msg.custom_mode)
        self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if self._state == CONFIRM:
            self._hb_after_ack = True
        elif self._state == READY:
            if self._mode != self.config.guided_mode:
                self._fault(f"vehicle left GUIDED unexpectedly: now in {mode_name(self._mode)}")
            elif not self._armed:
                self._fault("vehicle disarmed unexpectedly")

    def _on_ack(self, msg, now: float) -> None:
        self.counters["acks"] += 1
        p = self._pending
        if p is None or msg.command != p.command:
            return
        tsys = getattr(msg, "target_system", 0)
        tcomp = getattr(msg, "target_component", 0)
        if (tsys not in (0, self.config.source_system)
                or tcomp not in (0, self.config.source_component)):
            return  # an answer to another system's command (e.g. a ground station's)
        result = int(msg.result)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self._pending = None
            self._command_done(now)
        elif result == mavlink.MAV_RESULT_IN_PROGRESS:
            p.sent_at = now
        elif result in _REFUSALS and self._state == STREAMS:
            self._fall_back_to_data_streams(result_name(result), now)
        elif result in _REFUSALS:
            self._fault(f"vehicle refused {p.what}: COMMAND_ACK {result_name(result)} "
                        f"(mode {mode_name(self._mode) if self._mode is not None else '?'}, "
                        f"{'armed' if self._armed else 'disarmed'})")
        else:  # TEMPORARILY_REJECTED and unknown results: retry after ack_timeout
            p.sent_at = min(p.sent_at, now - 0.5 * self.config.ack_timeout)

    def _vehicle_check(self) -> str | None:
        if self._vehicle_autopilot != mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            ap = enum_name("MAV_AUTOPILOT", self._vehicle_autopilot, "MAV_AUTOPILOT_")
            hint = (" PX4 differential rovers ignore the yaw rate of offboard velocity "
                    "setpoints, so the controller's w would be lost."
                    if self._vehicle_autopilot == mavlink.MAV_AUTOPILOT_PX4 else "")
            return (f"unsupported vehicle: autopilot {ap}; tt1d supports ArduPilot Rover "
                    f"only.{hint}")
        if self._vehicle_type != mavlink.MAV_TYPE_GROUND_ROVER:
            vt = enum_name("MAV_TYPE", self._vehicle_type, "MAV_TYPE_")
            return (f"unsupported vehicle: ArduPilot type {vt}; tt1d supports ArduPilot Rover "
                    "(MAV_TYPE_GROUND_ROVER) only")
        return None

    def _command_done(self, now: float) -> None:
        if self._state == STREAMS:
            self._streams.queue.pop(0)
            if self._streams.queue:
                self._ask_interval(now)
            else:
                self._streams.asked(now, "SET_MESSAGE_INTERVAL ACCEPTED")
                self._begin_set_mode(now)
        elif self._state == SET_MODE:
            self._begin_arming(now)
        elif self._state == ARMING:
            self._state = CONFIRM
            self._hb_after_ack = False
            self._deadline = now + self.config.link_timeout

    def _begin_streams(self, now: float) -> None:
        self._state = STREAMS
        self._streams = _StreamWatch(list(DRIVER_STREAMS), asked_at=now)
        self._ask_interval(now)

    def _ask_interval(self, now: float) -> None:
        name, rate = self._streams.queue[0], self.config.stream_rate
        self._start_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                            (float(message_id(name)), float(interval_us(rate))),
                            f"{name} at {rate:g} Hz (SET_MESSAGE_INTERVAL)", now)

    def _fall_back_to_data_streams(self, why: str, now: float) -> None:
        """REQUEST_DATA_STREAM for the stream groups of the streams read (no ACK exists)."""
        rate = max(1, round(self.config.stream_rate))
        c = self.config
        for group in sorted({STREAM_OF_MESSAGE[name] for name in DRIVER_STREAMS}):
            self._conn.mav.request_data_stream_send(c.target_system, c.target_component,
                                                    group, rate, 1)
        self._streams.asked(now, f"REQUEST_DATA_STREAM {rate} Hz (SET_MESSAGE_INTERVAL {why})")
        self._pending = None
        self._begin_set_mode(now)

    def _begin_set_mode(self, now: float) -> None:
        if self._mode == self.config.guided_mode:
            self._begin_arming(now)
            return
        self._state = SET_MODE
        self._start_command(mavlink.MAV_CMD_DO_SET_MODE,
                            (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                             float(self.config.guided_mode)),
                            f"GUIDED (DO_SET_MODE custom mode {self.config.guided_mode})", now)

    def _begin_arming(self, now: float) -> None:
        self._state = ARMING
        self._start_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,),
                            "to arm (COMPONENT_ARM_DISARM)", now)

    def _advance(self, now: float) -> None:
        s = self._state
        c = self.config
        if s in (SET_MODE, ARMING, CONFIRM, READY) and self._last_hb_rx is not None \
                and now - self._last_hb_rx > c.link_timeout:
            self._fault(f"MAVLink link lost: no vehicle heartbeat for "
                        f"{now - self._last_hb_rx:.1f} s (link_timeout {c.link_timeout:g} s)")
            return
        if s in _STREAM_CHECKED:
            problem = self._streams.problem(now, c.stream_timeout, c.stream_rate)
            if problem:
                self._fault(problem)
                return
        if s == WAIT_HEARTBEAT:
            if self._hb_seen:
                problem = self._vehicle_check()
                if problem:
                    self._fault(problem)
                else:
                    self._begin_streams(now)
            elif now > self._deadline:
                hint = " and that both sides use the same signing key" if c.signing_key else ""
                self._fault(f"no heartbeat from vehicle {c.target_system}/{c.target_component} "
                            f"on {c.connection} within {c.heartbeat_timeout:g} s (check the "
                            f"connection{hint})")
        elif s in (STREAMS, SET_MODE, ARMING):
            p = self._pending
            if p is not None and now - p.sent_at >= c.ack_timeout:
                if p.attempts > c.command_retries and s == STREAMS:
                    self._fall_back_to_data_streams("unanswered", now)
                    return
                if p.attempts > c.command_retries:
                    hint = " (check the signing key)" if c.signing_key else ""
                    self._fault(f"no COMMAND_ACK accepting {p.what} after {p.attempts} "
                                f"attempts{hint}")
                    return
                p.attempts += 1
                p.sent_at = now
                self._send_command(p.command, p.params, p.attempts - 1)
        elif s == CONFIRM:
            if self._hb_after_ack:
                if self._mode != c.guided_mode:
                    self._fault(f"vehicle accepted GUIDED but reports {mode_name(self._mode)}")
                elif not self._armed:
                    self._fault("vehicle acknowledged arming but reports disarmed")
                elif self._streams.all_arrived():
                    self._state = READY
            elif now > self._deadline:
                self._fault("no heartbeat confirming GUIDED and armed")


def _address_text(addr: tuple[str, int] | None) -> str:
    return f"{addr[0]}:{addr[1]}" if addr else "-"


class _StreamWatch:
    """The telemetry streams asked for and their arrivals since the asking began.

    queue:    streams whose SET_MESSAGE_INTERVAL is still to be accepted.
    method:   how they were asked for (None: not yet).
    asked_at: loop s when asking began, then when it was done (the arrival deadline
              counts from there).
    """

    def __init__(self, names: list[str] | None = None, asked_at: float | None = None):
        self.names = tuple(names or ())
        self.queue = list(self.names)
        self.asked_at = asked_at
        self.method: str | None = None
        self._first: dict[str, float] = {}
        self._last: dict[str, float] = {}
        self._count: dict[str, int] = {}

    def arrived(self, mtype: str, now: float) -> None:
        if mtype in self.names and self.asked_at is not None and now >= self.asked_at:
            self._first.setdefault(mtype, now)
            self._last[mtype] = now
            self._count[mtype] = self._count.get(mtype, 0) + 1

    def asked(self, now: float, method: str) -> None:
        """The request is done (accepted, or sent without an answer) at `now`."""
        self.method, self.asked_at = method, now

    def all_arrived(self) -> bool:
        return all(name in self._last for name in self.names)

    def rates(self) -> dict[str, float]:
        """Measured rate of each stream since it was asked for, Hz (nan: < 2 arrivals)."""
        out = {}
        for name in self.names:
            n, span = self._count.get(name, 0), self._last.get(name, 0.0) - self._first.get(
                name, 0.0)
            out[name] = (n - 1) / span if n > 1 and span > 0 else math.nan
        return out

    def problem(self, now: float, timeout: float, rate: float) -> str | None:
        """Why the asked streams are not good enough at `now` (None: they are)."""
        if self.asked_at is None or self.method is None:
            return None
        for name in self.names:
            last = self._last.get(name)
            if last is None and now - self.asked_at > timeout:
                group = enum_name("MAV_DATA_STREAM", STREAM_OF_MESSAGE[name], "MAV_DATA_STREAM_")
                return (f"no {name} from the vehicle within {timeout:g} s of asking for "
                        f"{rate:g} Hz ({self.method}); check the autopilot's stream rates "
                        f"(SRn_{group}) and the link")
            if last is not None and now - last > timeout:
                return (f"{name} stopped arriving: none for {now - last:.1f} s "
                        f"(stream_timeout {timeout:g} s; asked with {self.method})")
        return None
