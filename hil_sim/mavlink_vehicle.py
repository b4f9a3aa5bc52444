"""A MAVLink vehicle that behaves like ArduPilot Rover where tt1d depends on it.

Two layers:

* `hil_sim.rover_model.RoverModel` — pure and clock-free (every method takes `now`, s):
  flight mode, armed state, COMMAND_LONG handling with MAV_RESULT codes, GUIDED
  velocity / yaw-rate targets and the GUIDED timeout (Rover's fixed 3 s: when targets
  stop arriving the rover stops and says so), integrating the shared plant.
* `MavlinkVehicle` — the endpoint: a pymavlink connection (MAVLink 2, optional
  signing) that heartbeats as MAV_TYPE_GROUND_ROVER / MAV_AUTOPILOT_ARDUPILOTMEGA,
  answers commands with COMMAND_ACK (COMMAND_LONG and COMMAND_INT), serves the
  telemetry services (MAV_CMD_REQUEST_MESSAGE, MAV_CMD_SET_MESSAGE_INTERVAL,
  MAV_CMD_GET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
  REQUEST_DATA_STREAM) and streams SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED,
  GLOBAL_POSITION_INT and HOME_POSITION on `hil_sim.mavlink_streams.MessageSchedule`,
  sends the model's STATUSTEXTs, can record a .tlog and can publish simulated bearing
  frames. `main()` runs it as a process (`python -m hil_sim.mavlink_vehicle --help`).

Rover semantics copied (ArduPilot Rover 4.6: GCS_MAVLink_Rover.cpp, mode.h,
mode_guided.cpp; libraries/GCS_MAVLink; docs/mavlink.md lists the differences):
* SET_POSITION_TARGET_LOCAL_NED is obeyed only in GUIDED and armed, and only when the
  acceleration fields are ignored (else STATUSTEXT "Ignoring ...; set ACC_IGNORE in
  mask"); with velocity and yaw rate given, speed = |(vx, vy)| with the sign of vx,
  turn rate = yaw_rate (rad/s, positive clockwise seen from above, NED). Other type
  masks (position, heading) are ignored here.
* A failed mode change or arming answers FAILED; arming fails in RTL, SMART_RTL and
  INITIALISING and can be made to fail for tests (`refuse_arm`, a failed pre-arm check).
* HEARTBEAT base_mode and system_status as Rover computes them
  (`drivers.mavlink_protocol.rover_base_mode`, `rover_system_status`).

Frames: the plant is in the paper's frame (x, z, phi); the vehicle reports NED with
north = z, east = x, yaw = -phi (drivers.mavlink_protocol.pose_to_ned).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import select
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from drivers.bearing_udp import BearingUdpSender
from drivers.config import MavlinkTransportConfig
from drivers.mavlink_protocol import (
    ROVER_MODES,
    drain,
    ensure_mavlink2,
    message_name,
    mode_name,
)
from drivers.mavlink_tlog import TlogWriter
from firmware_py.core.clock import MAX_TIME_SCALE, ScaledClock, check_time_scale
from firmware_py.core.config import REFERENCE_FRAMES
from firmware_py.core.views import average_frames
from firmware_py.vision.target_view import save_target_view
from hil_sim.cli_args import (
    count,
    geodetic,
    key_file,
    loopback_address,
    non_negative,
    positive,
)
from hil_sim.config import PAPER_SCENE, HomeConfig, SensorConfig
from hil_sim.events import emit
from hil_sim.handoff import Orphan, run_simulator
from hil_sim.handoff import add_arguments as add_harness_arguments
from hil_sim.mavlink_streams import MessageSchedule, global_position
from hil_sim.rover_model import MavlinkVehicleConfig, RoverModel
from hil_sim.scenario import Scenario, load_scenario
from hil_sim.sensor import BearingSensor
from hil_sim.truth_udp import TruthPoseSender
from hil_sim.world import LandmarkWorld

mavlink = ensure_mavlink2()
from pymavlink import mavutil  # noqa: E402

#: AUTOPILOT_VERSION capabilities: what this vehicle implements (Rover has more).
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
#: AUTOPILOT_VERSION flight_sw_version: ArduRover 4.6.0, official (major.minor.patch.type).
FLIGHT_SW_VERSION = (4 << 24) | (6 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
#: SYS_STATUS sensors present, enabled and healthy (a healthy SITL-like rover).
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS
           | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
#: Messages the vehicle can send on request (MAV_CMD_REQUEST_MESSAGE).
REQUESTABLE = ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "LOCAL_POSITION_NED",
               "GLOBAL_POSITION_INT", "HOME_POSITION", "AUTOPILOT_VERSION")
#: AUTOPILOT_VERSION uid: "tt1d" in the high bytes, the system id in the low byte.
UID_BASE = 0x7474316400000000


@dataclass
class _Link:
    """One MAVLink link of the vehicle: its connection, its telemetry schedule and the
    MESSAGE_INTERVAL answers it is owed (message ids)."""

    conn: object
    schedule: MessageSchedule
    intervals: list[int] = field(default_factory=list)


class MavlinkVehicle:
    """The MAVLink endpoint around a `RoverModel`: one link per configured connection
    (`connection`, then `gcs_connections`), each with its own `MessageSchedule`.

    clock:          the vehicle's time (model time, stream schedule): a `ScaledClock`,
                    whose `ScaledClock.wall_seconds` converts the waits of `run` (default:
                    scale 1 on the system monotonic clock, `process_clock`); in-process
                    tests may give a function of a fake time, s, instead (they drive
                    `spin_once` themselves; `run` would wait as at scale 1).
    wall_clock():   s since the epoch (tlog stamps).
    events(dict):   called for each notable event (acks, statustext, ignored messages).
    sensor, bearing_out: a `hil_sim.sensor.BearingSensor` and an object with
                    `send(frame, age)` (`drivers.bearing_udp.BearingUdpSender`): bearing
                    frames of the true pose at `bearing_rate` Hz.
    truth_out:      simulator only: an object with `send(t, pose)`
                    (`hil_sim.truth_udp.TruthPoseSender`) getting the true pose at
                    `truth_rate` Hz (the rendered camera of `tt1d hil --camera rendered`).
    """

    def __init__(self, config: MavlinkVehicleConfig | None = None, *,
                 clock: ScaledClock | Callable[[], float] | None = None,
                 wall_clock: Callable[[], float] = time.time,
                 tlog_path: str | None = None,
                 events: Callable[[dict], None] | None = None,
                 sensor=None, bearing_out=None, bearing_rate: float = 50.0,
                 truth_out=None, truth_rate: float = 100.0):
        self.config = config or MavlinkVehicleConfig()
        self.clock = clock if clock is not None else process_clock(1.0)
        if isinstance(self.clock, ScaledClock):
            self.now: Callable[[], float] = self.clock.now
            self._wall_seconds: Callable[[float], float] = self.clock.wall_seconds
        else:  # a function of a fake time (in-process tests)
            self.now, self._wall_seconds = self.clock, lambda dt: dt   # waits as at scale 1
        self.model = RoverModel(self.config, t0=self.now())
        self._wall = wall_clock
        self._tlog_path = tlog_path
        self._tlog: TlogWriter | None = None
        self._events = events or (lambda e: None)
        self.sensor = sensor
        self.bearing_out = bearing_out
        self.bearing_rate = float(bearing_rate)
        self.truth_out = truth_out
        self.truth_rate = float(truth_rate)
        self.links: list[_Link] = []
        self._t_boot = self.model.t
        self._next = {"bearing": -math.inf, "truth": -math.inf}
        self.setpoint_log: list[tuple[float, int, int]] | None = None
        self.counters = {"bad_data": 0, "ignored_foreign": 0, "commands": 0,
                         "setpoints": 0, "stream_requests": 0, "texts_sent": 0}

    @property
    def conn(self):
        """The first link's pymavlink connection (None before `open`)."""
        return self.links[0].conn if self.links else None

    @property
    def schedule(self) -> MessageSchedule:
        """The first link's telemetry schedule (`open` first)."""
        return self.links[0].schedule

    def _new_schedule(self) -> MessageSchedule:
        c = self.config

        def period(rate: float) -> float | None:
            return 1.0 / rate if rate > 0 else None

        schedule = MessageSchedule({
            "HEARTBEAT": period(c.heartbeat_rate), "SYS_STATUS": period(c.sr_ext_stat),
            "ATTITUDE": period(c.sr_extra1), "LOCAL_POSITION_NED": period(c.sr_position),
            "GLOBAL_POSITION_INT": period(c.sr_position), "HOME_POSITION": None})
        schedule.once("HOME_POSITION")   # Rover sends it when home is set
        return schedule

    def open(self) -> None:
        ensure_mavlink2()
        if self._tlog_path:
            self._tlog = TlogWriter(self._tlog_path, self._wall)
        for link_id, connection in enumerate([self.config.connection,
                                              *self.config.gcs_connections]):
            cfg = MavlinkTransportConfig(connection=connection,
                                         source_system=self.config.system_id,
                                         source_component=self.config.component_id,
                                         signing_key=self.config.signing_key,
                                         signing_link_id=link_id)
            conn = mavutil.mavlink_connection(cfg.connection, source_system=cfg.source_system,
                                              source_component=cfg.source_component)
            conn.first_byte = False
            conn.WIRE_PROTOCOL_VERSION = "2.0"
            if cfg.signing_secret is not None:
                conn.setup_signing(cfg.signing_secret, sign_outgoing=True,
                                   allow_unsigned_callback=None, link_id=link_id)
            conn.mav.set_send_callback(
                lambda m: self._tlog.write(m.get_msgbuf()) if self._tlog else None)
            self.links.append(_Link(conn, self._new_schedule()))

    def close(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        for link in self.links:
            with contextlib.suppress(OSError):
                link.conn.close()
        self.links = []

    # ------------------------------------------------------------------ one cycle
    def spin_once(self, now: float | None = None) -> None:
        """Handle every pending message, advance the model to `now` and send due streams."""
        now = self.now() if now is None else now
        for link in self.links:
            drain(link.conn, lambda m, link=link: self._handle(m, now, link))
        self.model.advance(now)
        self._send_streams(now)

    def _boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self._t_boot) * 1000.0) & 0xFFFFFFFF

    def _for_me(self, msg) -> bool:
        return (msg.target_system in (0, self.config.system_id)
                and msg.target_component in (0, self.config.component_id))

    def _handle(self, msg, now: float, link: _Link) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["bad_data"] += 1
            return
        if self._tlog is not None:
            self._tlog.write(msg.get_msgbuf())
        if mtype in ("COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED",
                     "REQUEST_DATA_STREAM") and not self._for_me(msg):
            self.counters["ignored_foreign"] += 1
            return
        if mtype == "COMMAND_LONG":
            self._command(msg, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                                msg.param6, msg.param7), now, link)
        elif mtype == "COMMAND_INT":
            self._command(msg, (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y,
                                msg.z), now, link)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self.counters["setpoints"] += 1
            if self.setpoint_log is not None:
                # the time it is read, not the cycle's `now` (taken before the read)
                self.setpoint_log.append((self.now(), msg.get_seq(), msg.get_srcSystem()))
            self.model.set_position_target(msg.coordinate_frame, msg.type_mask, msg.vx,
                                           msg.vy, msg.yaw_rate, now)
        elif mtype == "REQUEST_DATA_STREAM":
            self.counters["stream_requests"] += 1
            link.schedule.set_stream(msg.req_stream_id, msg.req_message_rate,
                                     bool(msg.start_stop))
        elif mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode("ascii", "replace")
            self._events({"event": "statustext", "text": text, "severity": int(msg.severity),
                          "src": [msg.get_srcSystem(), msg.get_srcComponent()]})

    def _command(self, msg, params, now: float, link: _Link) -> None:
        """A COMMAND_LONG / COMMAND_INT: the telemetry services here (for its link), the
        rest in the model; COMMAND_ACK to the sender, then whatever was requested."""
        self.counters["commands"] += 1
        command = int(msg.command)
        p = [float(x) if math.isfinite(float(x)) else 0.0 for x in params]
        result = self._telemetry_command(command, p, link)
        if result is None:
            result = self.model.command_long(command, p, now)
        link.conn.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(),
                                       msg.get_srcComponent())
        self._events({"event": "ack", "command": command, "result": int(result),
                      "mode": mode_name(self.model.mode), "armed": self.model.armed})

    def _telemetry_command(self, command: int, p: list[float], link: _Link) -> int | None:
        """MAV_RESULT of a telemetry service (None: not one). Answers needing a message
        are queued on the schedule, so they follow the COMMAND_ACK."""
        name = message_name(int(p[0])) if 0 <= p[0] < 2**24 else None
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return (mavlink.MAV_RESULT_ACCEPTED if name and link.schedule.set_interval(name, p[1])
                    else mavlink.MAV_RESULT_FAILED)
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            link.intervals.append(int(p[0]))
            return mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if name == "MESSAGE_INTERVAL":
                link.intervals.append(int(p[1]))
                return mavlink.MAV_RESULT_ACCEPTED
            if name not in REQUESTABLE:
                return mavlink.MAV_RESULT_FAILED
            link.schedule.once(name)
            return mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if p[0] != 1.0:
                return mavlink.MAV_RESULT_FAILED
            link.schedule.once("AUTOPILOT_VERSION")
            return mavlink.MAV_RESULT_ACCEPTED
        return None

    def _due(self, name: str, rate: float, now: float) -> bool:
        if rate <= 0.0 or now < self._next[name]:
            return False
        # keep the schedule (no drift) but never burst after a stall
        self._next[name] = max(self._next[name] + 1.0 / rate, now - 0.5 / rate) \
            if math.isfinite(self._next[name]) else now + 1.0 / rate
        return True

    def _send_streams(self, now: float) -> None:
        texts = self.model.pop_texts()
        self.counters["texts_sent"] += len(texts)
        for link in self.links:
            for severity, text in texts:
                link.conn.mav.statustext_send(severity, text.encode("ascii", "replace")[:50])
            for msg_id in link.intervals:
                name = message_name(msg_id)
                link.conn.mav.message_interval_send(
                    msg_id, link.schedule.interval_us(name) if name else 0)
            link.intervals = []
            for name in link.schedule.due(now):
                self._send(link.conn.mav, name, now)
                if name == "HEARTBEAT" and self._tlog is not None:
                    self._tlog.flush()
        if (self.bearing_out is not None and self.sensor is not None
                and self._due("bearing", self.bearing_rate, now)):
            frame = self.sensor.measure(self.model.plant.pose, stamp=now)
            self.bearing_out.send(frame, age=max(0.0, self.now() - now))
        if self.truth_out is not None and self._due("truth", self.truth_rate, now):
            self.truth_out.send(now, self.model.plant.pose)

    def _send(self, mav, name: str, now: float) -> None:
        """Send one telemetry message of the current state on `mav` (a link's)."""
        c, boot = self.config, self._boot_ms(now)
        if name == "HEARTBEAT":
            base, custom, status = self.model.heartbeat_fields()
            mav.heartbeat_send(mavlink.MAV_TYPE_GROUND_ROVER,
                               mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, custom, status)
        elif name == "ATTITUDE":
            yaw, yaw_rate = self.model.attitude()
            mav.attitude_send(boot, 0.0, 0.0, yaw, 0.0, 0.0, yaw_rate)
        elif name == "LOCAL_POSITION_NED":
            n, e, vn, ve = self.model.local_position()
            mav.local_position_ned_send(boot, n, e, 0.0, vn, ve, 0.0)
        elif name == "GLOBAL_POSITION_INT":
            n, e, vn, ve = self.model.local_position()
            lat, lon, alt = global_position(c.home, n, e)
            yaw = self.model.attitude()[0]
            hdg = int(round(math.degrees(yaw) * 100.0)) % 36000
            mav.global_position_int_send(boot, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                         int(round(alt * 1000.0)), 0, int(round(vn * 100.0)),
                                         int(round(ve * 100.0)), 0, hdg)
        elif name == "HOME_POSITION":
            h = c.home
            mav.home_position_send(int(round(h.latitude * 1e7)), int(round(h.longitude * 1e7)),
                                   int(round(h.altitude * 1000.0)), 0.0, 0.0, 0.0,
                                   [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                   int(round(self._wall() * 1e6)))
        elif name == "SYS_STATUS":
            health = SENSORS | (mavlink.MAV_SYS_STATUS_PREARM_CHECK
                                if self.model.armed or not c.refuse_arm else 0)
            present = SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
            mav.sys_status_send(present, present, health, 0,
                                int(round(c.battery_voltage * 1000.0)), -1,
                                c.battery_remaining, 0, 0, 0, 0, 0, 0)
        elif name == "AUTOPILOT_VERSION":
            mav.autopilot_version_send(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8,
                                       [0] * 8, [0] * 8, 0, 0, UID_BASE + c.system_id)

    def next_deadline(self) -> float:
        """Earliest time a stream is due (s; inf when none is). Streams that are off
        (rate 0, no output) do not count: their -inf would make `run` spin."""
        due = [link.schedule.next_deadline() for link in self.links] or [math.inf]
        if self.bearing_out is not None and self.sensor is not None and self.bearing_rate > 0:
            due.append(self._next["bearing"])
        if self.truth_out is not None and self.truth_rate > 0:
            due.append(self._next["truth"])
        return min(due)

    def run(self, duration: float, status_rate: float = 0.0,
            status: Callable[[dict], None] | None = None,
            should_stop: Callable[[], bool] = lambda: False) -> None:
        """Serve for `duration` s of the clock (bounded); wakes on every received packet."""
        start = self.now()
        next_status = start
        fds = [fd for link in self.links if (fd := getattr(link.conn, "fd", None)) is not None]
        max_wait = 1.0 / self.config.physics_rate
        while not should_stop():
            now = self.now()
            if now - start >= duration:
                break
            self.spin_once(now)
            if status is not None and status_rate > 0 and now >= next_status:
                next_status = now + 1.0 / status_rate
                status(self.model.status())
            wait = self._wall_seconds(max(0.0, min(max_wait, self.next_deadline() - self.now())))
            if fds:
                try:
                    select.select(fds, [], [], wait)
                except (OSError, ValueError):
                    time.sleep(wait)
            else:
                time.sleep(wait)


# --------------------------------------------------------------------- process
def simulated_scene(seed: int, noise_deg: float = 0.0, *, world_config=None,
                    sensor_config=None, path=None, teach_frames: int = REFERENCE_FRAMES):
    """(sensor, target view) of the HIL scene: a `LandmarkWorld` drawn from `seed` (at the
    paper's scale unless `world_config` is given; landmarks kept `clearance` away from
    `path`, vertices (x, z) m) and a `BearingSensor` (Gaussian noise `noise_deg`, or
    `sensor_config` with outliers/dropouts); the target view is the average
    (`views.average_frames`) of `teach_frames` frames of the still camera at the origin,
    heading 0, with the sensor's noise and dropouts but no wrong matches (noise-free when
    the sensor is; drawn from a stream of its own, so the run's frames do not depend on
    `teach_frames`). The controller side of the bench calls this with the same seed to
    get the taught target view (`tt1d hil` reads ``--target-view`` instead)."""
    world_ss, noise_ss, teach_ss = np.random.SeedSequence(int(seed)).spawn(3)
    world = LandmarkWorld.random(np.random.default_rng(world_ss), world_config or PAPER_SCENE,
                                 path=path)
    config = sensor_config or SensorConfig(noise_deg=noise_deg)
    teach = BearingSensor(world, config, rng=np.random.default_rng(teach_ss))
    target = average_frames(teach.measure_still((0.0, 0.0, 0.0), teach_frames, 0.0,
                                                outliers=False))
    sensor = BearingSensor(world, config, rng=np.random.default_rng(noise_ss))
    return sensor, target


def process_clock(time_scale: float) -> ScaledClock:
    """The vehicle process's clock at ``time_scale`` (`check_time_scale`). At scale 1 it
    is the system monotonic clock itself, so that its stamps (``status`` ``t``, the
    ``--setpoint-log``) compare with other processes' (bench/mavlink_path.py,
    tests/test_mavlink_hil.py); at any other scale it counts simulated s from 0, like the
    CAN node's."""
    t0 = time.monotonic()
    return ScaledClock(time_scale, start=t0 if time_scale == 1.0 else 0.0, origin=t0)


class _LoggingSender:
    """drivers.bearing_udp sender that also logs (send time, seq) of each frame (bench)."""

    def __init__(self, sender, clock, log: list | None):
        self.sender, self.clock, self.log = sender, clock, log

    def send(self, frame, age: float = 0.0) -> bool:
        ok = self.sender.send(frame, age)
        if self.log is not None:
            self.log.append((self.clock(), int(frame.seq)))
        return ok

    def close(self) -> None:
        self.sender.close()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m hil_sim.mavlink_vehicle",
                                 description=main.__doc__)
    ap.add_argument("--connection", default=MavlinkVehicleConfig().connection)
    ap.add_argument("--gcs-connection", action="append", default=[], metavar="CONN",
                    help="a further link, e.g. a ground station (repeatable)")
    ap.add_argument("--system-id", type=int, default=1)
    ap.add_argument("--signing-key", default=None)
    ap.add_argument("--initial-mode", default="MANUAL", help="Rover mode name or number")
    ap.add_argument("--refuse-mode", action="append", default=[], metavar="MODE",
                    help="DENY DO_SET_MODE to this mode (repeatable)")
    ap.add_argument("--forbid-arm-in", action="append", default=None, metavar="MODE",
                    help="DENY arming in this mode (repeatable; default INITIALISING)")
    ap.add_argument("--refuse-arm", action="store_true", help="every arm request FAILS")
    ap.add_argument("--guided-timeout", type=float, default=3.0,
                    help="s without a target before the rover stops (Rover: fixed 3 s)")
    ap.add_argument("--heartbeat-rate", type=non_negative, default=1.0, help="Hz")
    ap.add_argument("--sr-ext-stat", type=non_negative, default=1.0, metavar="HZ",
                    help="default SYS_STATUS rate (Rover SRn_EXT_STAT, default 1)")
    ap.add_argument("--sr-position", type=non_negative, default=1.0, metavar="HZ",
                    help="default GLOBAL_POSITION_INT and LOCAL_POSITION_NED rate "
                         "(SRn_POSITION, default 1)")
    ap.add_argument("--sr-extra1", type=non_negative, default=1.0, metavar="HZ",
                    help="default ATTITUDE rate (SRn_EXTRA1, default 1)")
    ap.add_argument("--home", type=geodetic, default=None, metavar="LAT,LON,ALT",
                    help="WGS-84 home at the local origin: deg, deg, m above sea level "
                         "(default ArduPilot SITL's)")
    ap.add_argument("--pose", type=float, nargs=3, default=(0.0, -2.0, 0.0),
                    metavar=("X", "Z", "PHI_DEG"), help="initial pose, m m deg")
    ap.add_argument("--record-mavlink", default=None, metavar="FILE", help=".tlog to write")
    ap.add_argument("--status-rate", type=float, default=0.0,
                    help="status events, Hz (simulated)")
    ap.add_argument("--setpoint-log", default=None, metavar="FILE",
                    help="at exit, write 'setpoint RX_TIME SEQ SRC' per SET_POSITION_TARGET and "
                         "'bearing TX_TIME SEQ' per bearing frame (monotonic s; bench)")
    ap.add_argument("--bearings-out", default=None, metavar="HOST:PORT")
    ap.add_argument("--bearing-rate", type=float, default=50.0)
    ap.add_argument("--bearing-key-file", dest="bearing_key", type=key_file, metavar="PATH",
                    help="tag bearing frames with the HMAC-SHA256 key in this file")
    ap.add_argument("--bearing-noise-deg", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=positive, default=600.0,
                    help="s (simulated) before exiting")
    ap.add_argument("--time-scale", type=float, default=None,
                    help=f"simulated seconds per wall second, at most {MAX_TIME_SCALE:g} "
                         "(default 1; or the scenario's)")
    ap.add_argument("--scenario", default=None, metavar="FILE",
                    help="hil_sim.scenario YAML: replaces --pose, --seed, --bearing-rate, "
                         "--bearing-noise-deg and --guided-timeout, sets the landmark world, "
                         "the sensor (outliers), the plant limits, the time scale and the "
                         "refusals of its inject section")
    ap.add_argument("--truth-udp", default=None, metavar="HOST:PORT", type=loopback_address,
                    help="simulator only: stream the true pose (hil_sim.truth_udp) for the "
                         "rendered camera of `tt1d hil --camera rendered`")
    ap.add_argument("--truth-rate", type=positive, default=100.0,
                    help="Hz (simulated) of the --truth-udp stream")
    ap.add_argument("--target-view", default=None, metavar="FILE",
                    help="write the target view of the scene (at the origin, heading 0, "
                         "no wrong matches) as a tt1d target view JSON file (the teach "
                         "step)")
    ap.add_argument("--teach-frames", type=count, default=REFERENCE_FRAMES, metavar="N",
                    help="frames of the still camera averaged into the --target-view "
                         "(firmware_py.core.views.average_frames; default 10)")
    add_harness_arguments(ap)
    return ap


def _mode(text: str) -> int:
    """A Rover mode by name or number."""
    t = str(text).upper()
    return ROVER_MODES[t] if t in ROVER_MODES else int(t)


@dataclass
class VehicleSetup:
    """The process's arguments resolved (the scenario over the flags).

    config:       the vehicle's configuration.
    time_scale:   simulated s per wall s (`check_time_scale`).
    scenario:     the `hil_sim.scenario.Scenario` of ``--scenario`` (None: flags only).
    seed:         seed of the landmark world and the sensor noise.
    bearing_rate: Hz (simulated) of the published bearing frames.
    """

    config: MavlinkVehicleConfig
    time_scale: float
    scenario: Scenario | None
    seed: int
    bearing_rate: float


def load_setup(args: argparse.Namespace) -> VehicleSetup:
    """The vehicle's configuration of the command line ``args`` (``--scenario`` replaces
    the flags it names); raises ValueError (ScenarioError and pydantic's ValidationError
    included)."""
    scenario = load_scenario(args.scenario) if args.scenario else None
    refuse_modes = [_mode(m) for m in args.refuse_mode]
    refuse_arm = args.refuse_arm
    pose = (args.pose[0], args.pose[1], math.radians(args.pose[2]))
    seed, bearing_rate, guided_timeout = args.seed, args.bearing_rate, args.guided_timeout
    time_scale = 1.0
    extra = {}
    if scenario is not None:
        pose, seed = scenario.initial_rad, scenario.seed
        bearing_rate, guided_timeout = scenario.bearing_rate, scenario.guided_timeout
        time_scale = scenario.time_scale
        if scenario.inject.refuse_mode:
            refuse_modes.append(ROVER_MODES["GUIDED"])
        refuse_arm = refuse_arm or scenario.inject.refuse_arm
        if scenario.plant is not None:
            extra["plant"] = scenario.plant
    if args.home is not None:
        extra["home"] = HomeConfig(latitude=args.home[0], longitude=args.home[1],
                                   altitude=args.home[2])
    if args.time_scale is not None:
        try:
            time_scale = check_time_scale(args.time_scale)
        except ValueError as exc:
            raise ValueError(f"--time-scale: {exc} (got {args.time_scale:g})") from None
    forbid = ([_mode(m) for m in args.forbid_arm_in] if args.forbid_arm_in is not None
              else [ROVER_MODES["INITIALISING"]])
    config = MavlinkVehicleConfig(
        connection=args.connection, gcs_connections=args.gcs_connection,
        system_id=args.system_id, signing_key=args.signing_key,
        initial_mode=_mode(args.initial_mode),
        refuse_modes=refuse_modes, arm_forbidden_modes=forbid,
        refuse_arm=refuse_arm, guided_timeout=guided_timeout,
        heartbeat_rate=args.heartbeat_rate, sr_ext_stat=args.sr_ext_stat,
        sr_position=args.sr_position, sr_extra1=args.sr_extra1, initial_pose=pose, **extra)
    return VehicleSetup(config, time_scale, scenario, seed, bearing_rate)


def _scene_outputs(args: argparse.Namespace, setup: VehicleSetup, clock: ScaledClock,
                   stack: contextlib.ExitStack, bearing_log: list | None):
    """The teach step (``--target-view``) and the vehicle's simulator outputs: (bearing
    sensor or None, bearing frame sender or None, true-pose sender or None); the senders
    close with ``stack``."""
    sensor = sender = truth_out = None
    if args.bearings_out or args.target_view:
        sc = setup.scenario
        if sc is not None:
            sensor, target = simulated_scene(
                setup.seed, world_config=sc.world, sensor_config=sc.sensor,
                path=[setup.config.initial_pose[:2], (0.0, 0.0)],
                teach_frames=args.teach_frames)
        else:
            sensor, target = simulated_scene(setup.seed, args.bearing_noise_deg,
                                             teach_frames=args.teach_frames)
        if args.target_view:
            save_target_view(args.target_view, target)
    if args.bearings_out:
        host, port = args.bearings_out.rsplit(":", 1)
        sender = _LoggingSender(BearingUdpSender(host, int(port), key=args.bearing_key),
                                clock.now, bearing_log)
        stack.callback(sender.close)
    if args.truth_udp:
        truth_out = TruthPoseSender(*args.truth_udp)
        stack.callback(truth_out.close)
    return sensor, sender, truth_out


def main(argv=None) -> int:
    """Run the simulated ArduPilot Rover as a process. Prints the event protocol of
    hil_sim.events on stdout (ready, status at --status-rate Hz, ack, statustext, exit);
    exits after --duration s, on SIGTERM/SIGINT or --orphan-timeout s after its stdout was
    lost (`hil_sim.handoff`). Time runs --time-scale times faster than the wall (every
    duration and rate is simulated); at scale 1 it is the system monotonic clock."""
    return run_simulator(build_parser(), _main, argv)


def _main(args: argparse.Namespace, orphan: Orphan) -> int:
    try:
        setup = load_setup(args)
    except ValueError as exc:  # ScenarioError and pydantic's ValidationError included
        emit("bad_config", error=str(exc))
        return 2
    clock = process_clock(setup.time_scale)
    bearing_log = [] if args.setpoint_log else None
    with contextlib.ExitStack() as stack:
        sensor, sender, truth_out = _scene_outputs(args, setup, clock, stack, bearing_log)
        vehicle = MavlinkVehicle(setup.config, clock=clock, tlog_path=args.record_mavlink,
                                 events=lambda record: emit(**record),
                                 sensor=sensor, bearing_out=sender,
                                 bearing_rate=setup.bearing_rate, truth_out=truth_out,
                                 truth_rate=args.truth_rate)
        stack.callback(vehicle.close)
        signalled = _stop_on_signals()

        def should_stop() -> bool:
            return signalled() or orphan.expired(clock.now())

        try:
            vehicle.open()
        except Exception as exc:  # noqa: BLE001 - any failure to open the link ends the process
            emit("fault", error=f"cannot open {setup.config.connection}: {exc}")
            return 1
        return _serve(args, vehicle, setup.time_scale, bearing_log, should_stop)


def _stop_on_signals() -> Callable[[], bool]:
    """SIGTERM and SIGINT ask the process to stop; returns whether one came."""
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return lambda: stop["flag"]


def _serve(args: argparse.Namespace, vehicle: MavlinkVehicle, time_scale: float,
           bearing_log: list | None, should_stop: Callable[[], bool]) -> int:
    """Serve until ``should_stop()`` or ``--duration`` (simulated s); the ``exit`` event
    (and the ``--setpoint-log``) in every case. Returns the exit code."""
    if args.setpoint_log:
        vehicle.setpoint_log = []
    emit("ready", connection=vehicle.config.connection, time_scale=time_scale)
    try:
        vehicle.run(args.duration, status_rate=args.status_rate,
                    status=lambda status: emit("status", **status), should_stop=should_stop)
    finally:
        emit("exit", **vehicle.model.status(), **vehicle.counters)
        if args.setpoint_log:
            _write_setpoint_log(args.setpoint_log, vehicle.setpoint_log, bearing_log)
    return 0


def _write_setpoint_log(path: str, setpoints, bearings) -> None:
    """The bench's log: ``setpoint RX_TIME SEQ SRC`` and ``bearing TX_TIME SEQ`` lines."""
    with open(path, "w") as fh:
        for t, seq, src in setpoints or []:
            fh.write(f"setpoint {t:.9f} {seq} {src}\n")
        for t, seq in bearings or []:
            fh.write(f"bearing {t:.9f} {seq}\n")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
