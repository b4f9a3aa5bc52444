"""A scripted MAVLink vehicle for driver tests: a raw UDP socket on its own source port
speaking MAVLink 2 to the driver's udpin port (tests/test_mavlink_rover.py,
tests/test_mavlink_flood.py)."""

from __future__ import annotations

import socket

from drivers.mavlink_protocol import mavlink


class Peer:
    """A scripted vehicle: a raw UDP socket speaking MAVLink 2 to the driver's udpin port."""

    def __init__(self, port, sysid=1, compid=1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink.MAVLink(None)

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send(self, msg, mav=None):
        self.sock.sendto(msg.pack(mav or self.mav), self.dest)

    def heartbeat(self, mode=0, armed=False, autopilot=None, vtype=None, mav=None):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.send(self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_GROUND_ROVER if vtype is None else vtype,
            mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA if autopilot is None else autopilot,
            base, mode, mavlink.MAV_STATE_STANDBY), mav)

    def ack(self, command, result, target=(1, 191), mav=None):
        self.send(self.mav.command_ack_encode(command, result, 0, 0, *target), mav)

    def accept_streams(self, d, t):
        """Acknowledge the driver's two SET_MESSAGE_INTERVAL commands at time t."""
        for _ in range(2):
            self.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED)
            d.poll(t)

    def telemetry(self):
        self.send(self.mav.attitude_encode(0, 0, 0, 0, 0, 0, 0))
        self.send(self.mav.local_position_ned_encode(0, 0, 0, 0, 0, 0, 0))

    def received(self, mtype=None):
        out = []
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                break
            out += [m for m in self.rx.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        return [m for m in out if mtype is None or m.get_type() == mtype]

    def close(self):
        self.sock.close()
