"""The transports' configuration sections (pydantic; no protocol library is imported, so
reading a configuration loads neither python-can, cantools, pymavlink nor OpenCV).

* `CanTransportConfig`: section ``transport.can`` (`drivers.odrive_can`);
* `MavlinkTransportConfig`: section ``transport.mavlink`` (`drivers.mavlink_rover`);
* `BearingUdpConfig`: section ``transport.bearing_udp`` (`drivers.bearing_udp`);
* `CanTransport`, `MavlinkTransport`: the ``transport`` section of kind ``can`` and
  ``mavlink`` (the transport registry's, `firmware_py.app.transports`);
* `CaptureConfig`: section ``capture`` (`drivers.camera`).
"""

from __future__ import annotations

import re
from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

from firmware_py.core.schema import STRICT, SafePath

#: CANSimple node ids are 6 bits (the arbitration id is node_id << 5 | cmd_id).
MAX_NODE_ID = 0x3F
#: The bearing frames' default UDP port.
BEARING_UDP_PORT = 29537
#: Rover custom modes the driver uses by default (ArduPilot Rover: GUIDED 15, HOLD 4).
GUIDED_MODE, HOLD_MODE = 15, 4


class CanTransportConfig(BaseModel):
    """The CAN transport to the ODrive base (YAML section ``can``).

    interface:          python-can interface: ``socketcand`` (TCP, the simulator's
                        endpoint), ``socketcan`` (kernel vcan0/can0), ``virtual``
                        (in-process, tests) or any other python-can interface name.
    channel:            CAN channel (``vcan0``, ``can0``; the socketcand bus name).
    firmware:           ODrive firmware of the axes: ``"0.6"`` (ODrive Pro, S1, Micro) or
                        ``"0.5"`` (ODrive v3.x); selects the CANSimple layouts and error
                        flags (`drivers.cansimple.protocol`, docs/can.md).
    bitrate:            bit/s, passed to interfaces that set it (None: not passed;
                        SocketCAN's is set with ``ip link``).
    host, port:         socketcand server (127.0.0.1:29536 for the simulator).
    tcp_tune:           socketcand: TCP_NODELAY/QUICKACK (low latency).
    left_node_id,
    right_node_id:      CANSimple node ids of the two axes (0..63, distinct).
    input_mode:         ODrive input mode for velocity control.
    heartbeat_timeout:  s without a heartbeat from an axis -> fault; at least two
                        heartbeat periods plus a loop period, more to ride out a late one
                        (ODrive default period 100 ms: 0.4 s).
    startup_timeout:    s for the start-up sequence to be confirmed -> else fault.
    startup_retry:      s between re-sends of unconfirmed start-up requests.
    reconnect_interval: s between reconnection attempts after the bus was lost.
    connect_timeout:    s for one TCP connect/handshake probe (socketcand).
    max_rx_per_poll:    frames processed per `poll` at most (bounds the cycle time).
    """

    model_config = STRICT

    interface: str = Field(default="socketcand", min_length=1)
    channel: str = Field(default="vcan0", min_length=1)
    firmware: Literal["0.6", "0.5"] = "0.6"
    bitrate: int | None = Field(default=None, gt=0, le=8_000_000)
    host: str = Field(default="127.0.0.1", min_length=1)
    port: int = Field(default=29536, ge=1, le=65535)
    tcp_tune: bool = True
    left_node_id: int = Field(default=0, ge=0, le=MAX_NODE_ID)
    right_node_id: int = Field(default=1, ge=0, le=MAX_NODE_ID)
    input_mode: Literal["passthrough", "vel_ramp"] = "vel_ramp"
    heartbeat_timeout: float = Field(default=0.4, gt=0.0, le=60.0)
    startup_timeout: float = Field(default=3.0, gt=0.0, le=600.0)
    startup_retry: float = Field(default=0.25, gt=0.0, le=60.0)
    reconnect_interval: float = Field(default=1.0, gt=0.0, le=600.0)
    connect_timeout: float = Field(default=1.0, gt=0.0, le=60.0)
    max_rx_per_poll: int = Field(default=500, ge=1, le=100_000)

    @field_validator("firmware", mode="before")
    @classmethod
    def _firmware_number(cls, value):
        # YAML reads an unquoted 0.6 as a number
        return f"{value:g}" if isinstance(value, float) else value

    @model_validator(mode="after")
    def _distinct_nodes(self) -> "CanTransportConfig":
        if self.left_node_id == self.right_node_id:
            raise ValueError("left_node_id and right_node_id must differ")
        return self


# --------------------------------------------------------------------- configuration
_CONN_RE = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):([A-Za-z0-9_.\-]+):(\d{1,5})$")


class MavlinkTransportConfig(BaseModel):
    """MAVLink link to an ArduPilot Rover (the `mavlink` transport section).

    connection:         pymavlink connection string: `udpin:HOST:PORT` (listen; default,
                        where SITL/MAVProxy send), `udpout:HOST:PORT`, `tcp:HOST:PORT`,
                        `tcpin:HOST:PORT`, or a serial device (`/dev/ttyACM0`, `COM3`).
    baud:               serial baud rate, bit/s (serial devices only).
    source_system:      our system id (a companion computer normally shares the vehicle's).
    source_component:   our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).
    target_system:      the vehicle's system id; messages from other systems are ignored.
    target_component:   the autopilot's component id (1 = MAV_COMP_ID_AUTOPILOT1).
    heartbeat_rate:     our HEARTBEAT rate, Hz.
    heartbeat_timeout:  s to wait for the first vehicle heartbeat after `arm`.
    link_timeout:       s without a vehicle heartbeat before the link is declared lost.
    ack_timeout:        s to wait for a COMMAND_ACK before resending the command.
    command_retries:    resends of an unanswered or temporarily rejected command.
    stream_rate:        Hz asked for ATTITUDE and LOCAL_POSITION_NED once the vehicle is
                        seen (SET_MESSAGE_INTERVAL; REQUEST_DATA_STREAM when refused).
    stream_timeout:     s within which the asked streams must arrive, and the longest
                        silence of either while the link is up; longer is a fault.
    guided_mode:        custom mode number of GUIDED (Rover: 15).
    hold_mode:          custom mode number asked for on stop (Rover HOLD: 4).
    signing_key:        MAVLink 2 signing secret, 64 hex digits (32 bytes); None: unsigned.
    signing_link_id:    link id put in our signatures (0..255).
    record_tlog:        path of a .tlog recording every message sent and received; None: off.
    vehicle_address:    UDP only: `HOST:PORT` the vehicle sends from; the link is pinned
                        to it from the start and never moves. None: pinned to the address
                        of the target's first HEARTBEAT, moved only after `link_timeout`
                        without one (docs/mavlink.md, "Link pinning and floods").
    max_rx_per_poll:    datagrams (UDP) or messages (TCP, serial) read per `poll` at most
                        (bounds the cycle time under a flood).
    """

    model_config = STRICT

    connection: SafePath = "udpin:127.0.0.1:14550"
    baud: int = Field(default=115200, ge=1200, le=12_000_000)
    source_system: int = Field(default=1, ge=1, le=255)
    source_component: int = Field(default=191, ge=1, le=255)
    target_system: int = Field(default=1, ge=1, le=255)
    target_component: int = Field(default=1, ge=1, le=255)
    heartbeat_rate: float = Field(default=1.0, gt=0.0, le=50.0)
    heartbeat_timeout: float = Field(default=10.0, gt=0.0, le=600.0)
    link_timeout: float = Field(default=3.0, gt=0.0, le=60.0)
    ack_timeout: float = Field(default=1.0, gt=0.0, le=30.0)
    command_retries: int = Field(default=3, ge=0, le=20)
    stream_rate: float = Field(default=10.0, ge=1.0, le=50.0)
    stream_timeout: float = Field(default=3.0, gt=0.0, le=60.0)
    guided_mode: int = Field(default=GUIDED_MODE, ge=0, le=255)
    hold_mode: int = Field(default=HOLD_MODE, ge=0, le=255)
    signing_key: str | None = None
    signing_link_id: int = Field(default=1, ge=0, le=255)
    record_tlog: SafePath | None = None
    vehicle_address: str | None = None
    max_rx_per_poll: int = Field(default=256, ge=1, le=100_000)

    @field_validator("connection")
    @classmethod
    def _connection(cls, value: str) -> str:
        value = value.strip()
        m = _CONN_RE.match(value)
        if m:
            if not 0 < int(m.group(3)) < 65536:
                raise ValueError(f"port out of range in {value!r}")
            return value
        if re.match(r"^(/dev/\S+|COM\d+)$", value):
            return value
        raise ValueError(
            f"connection {value!r} is not udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
            "tcpin:HOST:PORT or a serial device (/dev/..., COMn)")

    @field_validator("signing_key")
    @classmethod
    def _key(cls, value: str | None) -> str | None:
        if value is None:
            return None
        value = value.strip()
        if not re.fullmatch(r"[0-9a-fA-F]{64}", value):
            raise ValueError("signing_key must be 64 hex digits (a 32-byte secret)")
        return value.lower()

    @field_validator("vehicle_address")
    @classmethod
    def _vehicle_address(cls, value: str | None) -> str | None:
        if value is None:
            return None
        value = value.strip()
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+):(\d{1,5})", value)
        if not m or not 0 < int(m.group(2)) < 65536:
            raise ValueError(f"vehicle_address {value!r} is not HOST:PORT (port 1..65535)")
        return value

    @model_validator(mode="after")
    def _address_needs_udp(self) -> "MavlinkTransportConfig":
        if self.vehicle_address is not None and not self.connection.startswith("udp"):
            raise ValueError("vehicle_address applies to udpin/udpout connections only")
        return self

    @property
    def signing_secret(self) -> bytes | None:
        return bytes.fromhex(self.signing_key) if self.signing_key else None


class BearingUdpConfig(BaseModel):
    """Bearing frames received over UDP (YAML section ``bearing_udp``).

    host, port:           address to listen on (127.0.0.1; port 0: ephemeral).
    max_packets_per_poll: datagrams read per `poll` at most (bounds the cycle time).
    sender:               ``"A.B.C.D:PORT"``, the only sender accepted (the IPv4 address
                          the receiver sees); None: the first sender is pinned, replaced
                          by another after ``sender_timeout`` s of silence.
    sender_timeout:       s of silence of the pinned sender after which a new sender (or,
                          from the same address, a restarted sequence) is accepted.
    reject_window,
    max_rejected:         the source holds (hands out no frame, status "rejecting") while
                          ``max_rejected`` or more datagrams (malformed, unauthenticated,
                          foreign, out of order) were dropped in the last
                          ``reject_window`` s.
    auth_key_file:        file of the HMAC-SHA256 key (hex digits or raw bytes, at least
                          16 bytes; relative: to the working directory); every frame must
                          then carry a valid tag. None: no authentication. Read when the
                          configuration is validated; the key is never logged.
    """

    model_config = STRICT

    host: str = Field(default="127.0.0.1", min_length=1, max_length=253)
    port: int = Field(default=BEARING_UDP_PORT, ge=0, le=65535)
    max_packets_per_poll: int = Field(default=256, ge=1, le=100_000)
    sender: str | None = Field(default=None, max_length=64)
    sender_timeout: float = Field(default=1.0, gt=0.0, le=60.0)
    reject_window: float = Field(default=1.0, gt=0.0, le=60.0)
    max_rejected: int = Field(default=10, ge=1, le=1_000_000)
    auth_key_file: SafePath | None = None
    _auth_key: bytes | None = None

    @field_validator("host")
    @classmethod
    def _host(cls, value: str) -> str:
        if "\0" in value:
            raise ValueError("host must not contain a NUL character")
        return value

    @field_validator("sender")
    @classmethod
    def _sender(cls, value: str | None) -> str | None:
        if value is None:
            return None
        m = re.fullmatch(r"(\d{1,3})\.(\d{1,3})\.(\d{1,3})\.(\d{1,3}):(\d{1,5})", value.strip())
        if not (m and all(int(g) <= 255 for g in m.groups()[:4])
                and 1 <= int(m.group(5)) <= 65535):
            raise ValueError("sender must be A.B.C.D:PORT (an IPv4 address, port 1-65535)")
        return ".".join(str(int(g)) for g in m.groups()[:4]) + f":{int(m.group(5))}"

    @field_validator("auth_key_file")
    @classmethod
    def _key_file(cls, value: str | None) -> str | None:
        if value is not None:  # KeyFileError (a ValueError) names the problem
            from drivers.datagram_guard import read_key_file  # only when configured
            read_key_file(value)
        return value

    @model_validator(mode="after")
    def _read_key(self) -> "BearingUdpConfig":
        if self.auth_key_file is not None:
            from drivers.datagram_guard import read_key_file
            self._auth_key = read_key_file(self.auth_key_file)
        return self

    @property
    def sender_address(self) -> tuple[str, int] | None:
        """``sender`` as (host, port); None: not configured."""
        if self.sender is None:
            return None
        host, port = self.sender.rsplit(":", 1)
        return host, int(port)

    @property
    def auth_key(self) -> bytes | None:
        """The key read from ``auth_key_file`` (None: no authentication)."""
        return self._auth_key


# ------------------------------------------------------------- transport sections
class CanTransport(BaseModel):
    """The ``transport`` section of kind ``can`` (transport registry,
    `firmware_py.app.transports`): an ODrive CANSimple base over CAN, ``can`` the
    driver's section (`CanTransportConfig`, `drivers.odrive_can`); bearing frames arrive
    over UDP (``bearing_udp``: `BearingUdpConfig`, `drivers.bearing_udp`).

    hil:  the peer is the HIL simulator (`tt1d hil`): allows ``loop.time_scale`` (the
          simulator runs its plant at the same scale) and a target view taken from the
          simulator at start-up. Never set it on a real robot.
    seed: seeds the estimator's RANSAC (None: from the OS, the field default).
    """

    model_config = STRICT

    kind: Literal["can"]
    can: CanTransportConfig = CanTransportConfig()
    bearing_udp: BearingUdpConfig = BearingUdpConfig()
    hil: bool = False
    seed: int | None = Field(default=None, ge=0)


class MavlinkTransport(BaseModel):
    """The ``transport`` section of kind ``mavlink``: an ArduPilot Rover over MAVLink,
    ``mavlink`` the driver's section (`MavlinkTransportConfig`, `drivers.mavlink_rover`);
    bearing frames arrive over UDP (``bearing_udp``); ``hil`` and ``seed`` as in
    `CanTransport`."""

    model_config = STRICT

    kind: Literal["mavlink"]
    mavlink: MavlinkTransportConfig = MavlinkTransportConfig()
    bearing_udp: BearingUdpConfig = BearingUdpConfig()
    hil: bool = False
    seed: int | None = Field(default=None, ge=0)


class CaptureConfig(BaseModel):
    """Capture section (YAML ``capture``).

    source:       device index (int), video file, stream URL, or directory of images.
    fps:          pacing of files and directories, frames/s (None: the file's rate, 10 for
                  directories); for devices a requested rate (0/None: leave as is).
    loop:         rewind a file / directory at its end (else the source ends: error).
    width, height: requested device resolution, px (None: leave as is).
    open_timeout: s to wait for the first frame in `open()`.
    """

    model_config = STRICT

    source: int | SafePath = 0
    fps: float | None = Field(None, ge=0.0, le=1000.0)
    loop: bool = False
    width: int | None = Field(None, ge=1)
    height: int | None = Field(None, ge=1)
    open_timeout: float = Field(3.0, gt=0.0, le=60.0)
