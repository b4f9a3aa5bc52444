"""Output paths checked before a command starts its work (``--record``, ``--plot``,
``--out``, ``--run-root`` of `tt1d hil`, `simulate`, `report`, `campaign`, `run`).

A path is writable when a file can be created and written in it now: the check creates
the missing directories, writes and removes a one-byte probe file, and removes the
directories it created. Permission bits alone do not say it (root may write
anywhere by the bits, yet not under /proc, on a full disk or below a regular file).
An unwritable path raises `OutputPathError` (a `UsageError`: exit code 2) naming the
option and the path.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from firmware_py.app.usage import UsageError

PROBE_PREFIX = ".tt1d-write-probe-"


class OutputPathError(UsageError):
    """An output path that cannot be written (the message names the option and path)."""


def _probe(directory: Path) -> None:
    """Create, write and remove a probe file in ``directory``; raises OSError."""
    path = directory / f"{PROBE_PREFIX}{os.getpid()}"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, b"\0")
        os.fsync(fd)
    finally:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(path)


def _writable_dir(directory: Path) -> None:
    """Raises OSError unless files can be written in ``directory`` (created for the
    probe if missing, and removed again)."""
    missing = []
    d = directory
    while not d.exists() and d != d.parent:
        missing.append(d)
        d = d.parent
    if d.exists() and not d.is_dir():
        raise NotADirectoryError(20, "not a directory", str(d))
    created = []
    try:
        for m in reversed(missing):
            m.mkdir()
            created.append(m)
        _probe(directory)
    finally:
        for m in reversed(created):
            with contextlib.suppress(OSError):
                m.rmdir()


def _reason(exc: OSError) -> str:
    """strerror, with the path it concerns unless that is the probe file."""
    name = str(exc.filename or "")
    where = f" ({name})" if name and PROBE_PREFIX not in name else ""
    return f"{exc.strerror or exc}{where}"


def check_output_dir(path, option: str) -> Path:
    """``path`` (a directory, existing or not) as an absolute Path, once a file could be
    written in it; raises `OutputPathError` ``"<option> <path>: cannot write there: ..."``."""
    p = Path(path).expanduser().absolute()
    try:
        _writable_dir(p)
    except OSError as exc:
        raise OutputPathError(f"{option} {path}: cannot write there: {_reason(exc)}") from None
    return p


def check_output_file(path, option: str) -> Path:
    """``path`` (a file to be written, existing or not) as an absolute Path, once a file
    could be written in its directory and it is not a directory itself; raises
    `OutputPathError`."""
    p = Path(path).expanduser().absolute()
    if p.is_dir():
        raise OutputPathError(f"{option} {path}: cannot write there: it is a directory")
    try:
        _writable_dir(p.parent)
        if p.exists():
            with open(p, "ab"):
                pass
    except OSError as exc:
        raise OutputPathError(f"{option} {path}: cannot write there: {_reason(exc)}") from None
    return p
