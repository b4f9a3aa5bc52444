"""The bundled data of tt1d: this directory, installed as the package ``firmware_py.data``
(default configuration, field examples, CANSimple DBC, HIL scenarios, systemd unit).

Read it through `data_file` (importlib.resources), never through a path relative to a
source file: an installed wheel has no checkout around it.
"""

from __future__ import annotations

from importlib import resources
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # Python >= 3.11 (3.10: importlib.abc.Traversable)
    from importlib.resources.abc import Traversable


def data_file(*parts: str) -> Traversable:
    """The bundled file ``parts`` (e.g. ``data_file("scenarios", "room.yaml")``)."""
    node = resources.files(__name__)
    for part in parts:
        node = node.joinpath(part)
    return node
