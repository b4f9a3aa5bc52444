"""A UDP socket's kernel receive-queue drops (Linux ``SO_RXQ_OVFL``): the datagrams the
kernel discarded because the socket's buffer was full, reported with each datagram read.
One reader for the bearing source (`drivers.bearing_udp`) and the MAVLink link
(`drivers.mavlink_protocol.UdpPeers`)."""

from __future__ import annotations

import socket
import struct

SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)


class DropCountingReceiver:
    """Reads datagrams from ``sock`` and keeps `drops`, the kernel's running count of the
    datagrams it dropped for that socket (stays 0 where the option is not supported)."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.drops = 0
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            self._ancillary = socket.CMSG_SPACE(4)
        except (OSError, AttributeError):  # not Linux: no drop count
            self._ancillary = 0

    def recvfrom(self, bufsize: int):
        """(data, sender address), as `socket.recvfrom` (and its exceptions)."""
        if not self._ancillary:
            return self.sock.recvfrom(bufsize)
        data, ancdata, _flags, address = self.sock.recvmsg(bufsize, self._ancillary)
        for level, kind, value in ancdata:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= 4:
                self.drops = max(self.drops, struct.unpack_from("=I", value)[0])
        return data, address
