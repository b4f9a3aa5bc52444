"""The .tlog recording of a MAVLink link: each record is an 8-byte big-endian time (us
since the epoch) followed by one raw MAVLink packet, the format mavlogdump.py, MAVExplorer
and `pymavlink.mavutil.mavlink_connection(path)` read."""

from __future__ import annotations

import struct
import time
from collections.abc import Callable

from firmware_py.core.ports import DriverError


class TlogWriter:
    """Writes a .tlog at `path`; `wall_clock()` (s since the epoch) stamps the records.
    Raises `DriverError` when the file cannot be created."""

    def __init__(self, path: str, wall_clock: Callable[[], float] = time.time):
        try:
            self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise DriverError(f"cannot write tlog {path!r}: {exc}") from None
        self._clock = wall_clock
        self.records = 0

    def write(self, packet: bytes) -> None:
        """Append one packet (ignored when empty or after `close`)."""
        if self._file is None or not packet:
            return
        usec = int(self._clock() * 1.0e6) & ~3
        self._file.write(struct.pack(">Q", usec) + bytes(packet))
        self.records += 1

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
