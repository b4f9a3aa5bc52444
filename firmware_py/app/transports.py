"""The transport registry: every transport kind (``transport.kind`` of the configuration
file), its configuration section and what builds it, in one table (`TRANSPORTS`, after
python-can's ``BACKENDS``). Every front end learns the kinds from here:

* the configuration's ``transport`` union (`firmware_py.app.config.TransportConfig`,
  `config_union`), hence the ``transport.kind`` error message of a bad file;
* `firmware_py.app.wiring.build_transport`, which calls the kind's `builder`;
* the kinds `tt1d hil`, `tt1d sim` and ``transport: hil`` campaigns run (`hil_kinds`):
  the registered kinds whose far side the HIL simulator plays
  (`hil_sim.scenario.SIMULATORS`, the simulator's own table of its processes; the
  scenario's ``transport`` field and the ``--transport`` choices are those kinds).

Entries hold module paths as strings and are imported only when used: reading a
configuration imports each kind's section model (light modules, no protocol library,
simulator or OpenCV: `tests/test_architecture.py`), building a transport imports only
that kind's builder and, through it, its driver.

Adding a transport (docs/design.md, "Adding a transport"): its driver module, its
section model (``kind: Literal["<name>"]``), its builder, and one entry here.
Entries must be in place before `firmware_py.app.config` is imported (the union is
built then).
"""

from __future__ import annotations

import importlib
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Union

from pydantic import BaseModel, Field


@dataclass(frozen=True)
class TransportKind:
    """One transport kind.

    config:  ``"module:Model"``: the pydantic model of its ``transport:`` section, whose
             ``kind`` field is ``Literal["<name>"]``. Imported whenever a configuration
             is read, so its module must be light.
    builder: ``"module:function"``: ``function(cfg, clock, target) -> Transport`` builds
             it from a validated `firmware_py.app.config.Tt1dConfig` on the loop clock,
             with the taught target view (`firmware_py.core.frames.BearingFrame`, None
             when ``target.view_file`` is not set); returns a
             `firmware_py.app.wiring.Transport`, raises `DriverError` or `ConfigError`.
             Imported only when this kind is built.
    summary: one line for help texts and docs.
    """

    config: str
    builder: str
    summary: str


#: The transport kinds, in the order help texts and error messages list them.
TRANSPORTS: dict[str, TransportKind] = {
    "sim": TransportKind(
        config="firmware_py.app.config:SimTransport",
        builder="firmware_py.app.wiring:build_sim",
        summary="the in-process simulator (plant, landmark world, bearing sensor)"),
    "can": TransportKind(
        config="drivers.config:CanTransport",
        builder="firmware_py.app.field_transports:build_can",
        summary="an ODrive CANSimple base over CAN (python-can), bearing frames over UDP"),
    "mavlink": TransportKind(
        config="drivers.config:MavlinkTransport",
        builder="firmware_py.app.field_transports:build_mavlink",
        summary="an ArduPilot Rover over MAVLink (pymavlink), bearing frames over UDP"),
}


def kinds() -> tuple[str, ...]:
    """Every registered kind, in registry order."""
    return tuple(TRANSPORTS)


def hil_kinds() -> tuple[str, ...]:
    """The registered kinds the HIL simulator plays the far side of (`tt1d hil`,
    `tt1d sim`, campaigns with ``transport: hil``), in registry order."""
    from hil_sim.scenario import SIMULATORS

    return tuple(k for k in TRANSPORTS if k in SIMULATORS)


def _resolve(path: str):
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def config_model(kind: str) -> type[BaseModel]:
    """The section model of ``kind`` (KeyError: not registered; TypeError: its ``kind``
    field is not ``Literal[kind]``)."""
    model = _resolve(TRANSPORTS[kind].config)
    field = model.model_fields.get("kind")
    if field is None or typing.get_args(field.annotation) != (kind,):
        raise TypeError(f"{TRANSPORTS[kind].config}: the section of transport {kind!r} needs "
                        f"a field kind: Literal[{kind!r}]")
    return model


def config_union():
    """The ``transport`` section's type: the registered section models, told apart by
    ``kind`` (a pydantic discriminated union)."""
    models = tuple(config_model(k) for k in TRANSPORTS)
    return Annotated[Union[models], Field(discriminator="kind")]


def builder(kind: str) -> Callable:
    """The builder of ``kind`` (imports its module; KeyError: not registered)."""
    return _resolve(TRANSPORTS[kind].builder)
