"""Command-line argument types shared by the simulator processes (`hil_sim.can_node`,
`hil_sim.mavlink_vehicle`) and the `tt1d` commands (``simulate``, ``paper-table``,
``hil``, ``sim``).

Each is an argparse ``type=``: it returns the parsed value or raises `BadArgument`, which
argparse reports as ``argument --x: <message>`` (exit 2) and which is also a ValueError
for callers outside argparse. `field_type` makes one from a field of a pydantic model,
so that a flag is checked exactly as the same key in a file is, with the same message.
"""

from __future__ import annotations

import argparse
import math
import typing
from collections.abc import Callable
from typing import Annotated, Literal

from pydantic import BaseModel, TypeAdapter, ValidationError

from firmware_py.core.schema import error_message

#: Hosts of the loopback interface accepted by `loopback_address`.
LOOPBACK = ("127.0.0.1", "localhost")


class BadArgument(argparse.ArgumentTypeError, ValueError):
    """A command-line value that cannot be used (the message says why)."""


def pose_deg(text: str) -> tuple[float, float, float]:
    """'x,z,phi_deg' (m, m, deg; spaces allowed) -> (x, z, phi_deg)."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3:
        raise BadArgument(f"pose must be 'x,z,phi_deg' (three comma-separated numbers), "
                          f"got {text!r}")
    try:
        x, z, phi = (float(p) for p in parts)
    except ValueError:
        raise BadArgument(f"pose must be 'x,z,phi_deg' with numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, z, phi)):
        raise BadArgument(f"pose must be finite, got {text!r}")
    return x, z, phi


def parse_pose(text: str) -> tuple[float, float, float]:
    """'x,z,phi_deg' (m, m, deg) -> (x m, z m, phi rad)."""
    x, z, phi = pose_deg(text)
    return x, z, math.radians(phi)


def number(text: str, lo: float | None = None, lo_open: bool = False,
           hi: float | None = None, hi_open: bool = False) -> float:
    """A finite number within [lo, hi] (``lo_open`` / ``hi_open``: the bound excluded)."""
    try:
        v = float(text)
    except ValueError:
        raise BadArgument(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise BadArgument(f"must be finite, got {text!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise BadArgument(f"must be {'>' if lo_open else '>='} {lo:g}, got {text}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise BadArgument(f"must be {'<' if hi_open else '<='} {hi:g}, got {text}")
    return v


def positive(text: str) -> float:
    """A finite number > 0 (rates in Hz, durations in s)."""
    return number(text, 0.0, True)


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    return number(text, 0.0, False)


def ratio(text: str) -> float:
    """A probability in [0, 1)."""
    return number(text, 0.0, False, 1.0, True)


def fraction(text: str) -> float:
    """A fraction in [0, 1]."""
    return number(text, 0.0, False, 1.0, False)


def integer(text: str, lo: int) -> int:
    """An integer >= lo."""
    try:
        v = int(text)
    except ValueError:
        raise BadArgument(f"not an integer: {text!r}") from None
    if v < lo:
        raise BadArgument(f"must be >= {lo}, got {text}")
    return v


def count(text: str) -> int:
    """An integer >= 1."""
    return integer(text, 1)


def seed(text: str) -> int:
    """A random seed: an integer >= 0."""
    return integer(text, 0)


def loopback_address(text: str) -> tuple[str, int]:
    """'HOST:PORT' with a loopback host (127.0.0.1 or localhost; empty = 127.0.0.1) and a
    port 1-65535 -> (host, port)."""
    host, sep, port = str(text).rpartition(":")
    host = host or "127.0.0.1"
    if not sep or host not in LOOPBACK:
        raise BadArgument(f"expected 127.0.0.1:PORT (loopback only), got {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise BadArgument(f"port must be an integer, got {port!r}") from None
    if not 1 <= p <= 65535:
        raise BadArgument(f"port must be 1-65535, got {p}")
    return host, p


def geodetic(text: str) -> tuple[float, float, float]:
    """'lat,lon,alt' (deg, deg, m) -> (lat, lon, alt), latitude within +-90 deg and
    longitude within +-180 deg."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3:
        raise BadArgument(f"expected 'lat,lon,alt' (deg, deg, m), got {text!r}")
    lat, lon, alt = (number(p) for p in parts)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise BadArgument(f"latitude must be within +-90 deg and longitude within +-180 deg, "
                          f"got {text!r}")
    return lat, lon, alt


def host_port(text: str) -> tuple[str, int]:
    """'HOST:PORT' (any host name or address, port 1-65535) -> (host, port)."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host:
        raise BadArgument(f"expected HOST:PORT, got {text!r}")
    p = integer(port, 1)
    if p > 65535:
        raise BadArgument(f"port must be 1-65535, got {p}")
    return host, p


def key_file(text: str) -> bytes:
    """The path of a key file (hex digits or raw bytes, `drivers.datagram_guard`) -> the
    key. The key itself never goes on a command line."""
    from drivers.datagram_guard import KeyFileError, read_key_file

    try:
        return read_key_file(text)
    except KeyFileError as exc:
        raise BadArgument(str(exc)) from None


# ----------------------------------------------------------------------------- models
def model_field(model: type[BaseModel], key: str):
    """(the model owning the field, its `FieldInfo`) of the dotted ``key`` of ``model``
    (``"sensor.noise_deg"``: the field ``noise_deg`` of the ``sensor`` section); KeyError
    when there is no such field."""
    owner = model
    *sections, name = key.split(".")
    for part in sections:
        members = [a for a in (typing.get_args(owner.model_fields[part].annotation)
                               or (owner.model_fields[part].annotation,))
                   if isinstance(a, type) and issubclass(a, BaseModel)]
        if len(members) != 1:
            raise KeyError(f"{key}: {part} is not a section")
        owner = members[0]
    return owner, owner.model_fields[name]


def field_choices(model: type[BaseModel], key: str) -> tuple | None:
    """The values of a ``Literal`` field (None: any value of its type)."""
    _, info = model_field(model, key)
    ann = info.annotation
    return typing.get_args(ann) if typing.get_origin(ann) is Literal else None


def field_type(model: type[BaseModel], key: str,
               parse: Callable[[str], object] | None = None) -> Callable[[str], object]:
    """An argparse ``type=`` for the field ``key`` of ``model`` (dotted for a section's
    field): ``parse`` turns the text into a value (default: the text, converted by
    pydantic as a YAML string would be), then the field's type and constraints (the
    owning model's config: finite numbers, bounded strings) check it. A refused value is
    a `BadArgument` with the model's message, ``key: message (got TEXT)``; the checks of
    the model as a whole (between fields) are left to validating the model."""
    owner, info = model_field(model, key)
    adapter = TypeAdapter(Annotated[(info.annotation, info)], config=owner.model_config)

    def check(text: str):
        value = parse(text) if parse is not None else text
        try:
            return adapter.validate_python(value)
        except ValidationError as exc:
            err = exc.errors(include_url=False)[0]
            where = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"])
            raise BadArgument(f"{key}{where}: {error_message(err)} (got {text})") from None

    check.__name__ = key.rsplit(".", 1)[-1]   # argparse names the type in some messages
    return check
