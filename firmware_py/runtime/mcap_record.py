"""``run.mcap``: the run record as an MCAP file for Foxglove (docs/foxglove.md).

`McapRecord` is a `TelemetryPublisher` (`firmware_py.runtime.telemetry`) whose
`foxglove.Context` has foxglove-sdk's MCAP writer as a sink: zstd chunks compressed on
the calling thread (the record's writer thread), the resolved configuration as the
attachment ``config.yaml`` and the metadata record ``tt1d``. A live server
(`firmware_py.app.live`) is a second sink of the same `context`.

A file whose writer did not close (a crash) has no summary section; readers recover the
chunks written so far (`firmware_py.runtime.mcap_read`): `flush` ends the open chunk.

The writer writes through `_WatchedFile`, so a failed write (ENOSPC, EIO) is kept as the
`McapRecord.error` it was, as soon as it happens; foxglove-sdk itself only logs a warning
per message after a failed write (those warnings are dropped here: `error` reports them).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from pathlib import Path

import foxglove
import numpy as np
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from firmware_py.runtime.telemetry import TelemetryPublisher

MCAP_NAME = "run.mcap"
PROFILE = "tt1d"

#: foxglove-sdk's logger for sink errors, and the sink errors that follow a failed write
SINK_LOGGER = "foxglove.log_sink_set"
_WRITE_FAILURES = ("Io(", "OSError", "AttemptedWriteAfterFailure")


class _DropWriteFailures(logging.Filter):
    """Drops foxglove-sdk's per-message warnings after a failed MCAP write (an I/O error,
    then "attempted write after failure" for every message)."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not ("McapError(" in message and any(f in message for f in _WRITE_FAILURES))


logging.getLogger(SINK_LOGGER).addFilter(_DropWriteFailures())


class _WatchedFile:
    """A binary file for foxglove-sdk's writer (write, seek, flush) that keeps the first
    OSError in `error` (and re-raises it to the writer)."""

    def __init__(self, fh):
        self._fh = fh
        self.error: OSError | None = None

    def _watch(self, fn, *args):
        try:
            return fn(*args)
        except OSError as exc:
            if self.error is None:
                self.error = exc
            raise

    def write(self, data) -> int:
        return self._watch(self._fh.write, data)

    def seek(self, *args) -> int:
        return self._watch(self._fh.seek, *args)

    def tell(self) -> int:
        return self._fh.tell()

    def flush(self) -> None:
        self._watch(self._fh.flush)

    def close(self) -> None:
        try:
            self._fh.close()
        except OSError as exc:
            if self.error is None:
                self.error = exc


class McapRecord:
    """Writes ``path`` (must not exist). ``wall_ns``: the run's start, ns since the epoch
    (default now); ``config_yaml``: the resolved configuration to attach;
    ``image_encoder``: see `TelemetryPublisher`; ``opener(path, mode)`` opens the file
    (`open`; the run record passes its own). `error`: the OSError a write of the
    file raised (None: none so far); after one, nothing more reaches the file. A write
    error while the file is started raises that OSError."""

    def __init__(self, path, *, wall_ns: int | None = None, config_yaml: str | None = None,
                 metadata: dict[str, str] | None = None,
                 image_encoder: Callable[[np.ndarray], bytes] | None = None,
                 opener: Callable = open):
        self.path = Path(path)
        wall_ns = time.time_ns() if wall_ns is None else int(wall_ns)
        self.publisher = TelemetryPublisher(wall_ns=wall_ns, image_encoder=image_encoder)
        options = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_threads=0,
                                   profile=PROFILE)
        self._file = _WatchedFile(opener(self.path, "xb"))
        self.writer = foxglove.open_mcap(self._file, context=self.publisher.context,
                                         writer_options=options)
        self.closed = False
        try:
            self.writer.write_metadata("tt1d", {"start_wall_ns": str(wall_ns),
                                                **(metadata or {})})
            if config_yaml is not None:
                self.writer.attach(log_time=wall_ns, create_time=wall_ns, name="config.yaml",
                                   media_type="application/yaml", data=config_yaml.encode())
        except Exception:
            error = self._file.error
            with contextlib.suppress(Exception):
                self.close()
            if error is not None:   # the file's own error (ENOSPC...), not foxglove's wrapper
                raise error from None
            raise

    @property
    def context(self) -> foxglove.Context:
        return self.publisher.context

    @property
    def error(self) -> OSError | None:
        return self._file.error

    def flush(self) -> None:
        """End the open chunk and flush the file."""
        if not self.closed:
            self.writer.flush()

    def close(self) -> None:
        """Write the summary section and close the file and the channels."""
        if self.closed:
            return
        self.closed = True
        try:
            self.writer.close()
        finally:
            self.publisher.close()
            self._file.close()
