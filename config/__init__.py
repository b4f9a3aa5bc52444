"""The bundled data of tt1d: this directory, installed as the package ``firmware_py.data``
(default configuration, scale presets, field examples, CANSimple DBC, HIL scenarios,
systemd unit).

Read it through `data_file` (importlib.resources), never through a path relative to a
source file: an installed wheel has no checkout around it.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # Python >= 3.11 (3.10: importlib.abc.Traversable)
    from importlib.resources.abc import Traversable


def data_file(*parts: str) -> Traversable:
    """The bundled file ``parts`` (e.g. ``data_file("scenarios", "room.yaml")``)."""
    node = resources.files(__name__)
    for part in parts:
        node = node.joinpath(part)
    return node


def bundled_names(folder: str) -> list[str]:
    """Names of the bundled YAML files in ``folder`` (``"scenarios"`` -> ``room``, ...)."""
    return sorted(f.name[:-5] for f in data_file(folder).iterdir() if f.name.endswith(".yaml"))


def bundled_yaml(path, folder: str) -> Traversable | None:
    """The bundled ``folder/<path>.yaml`` when ``path`` is a bare bundled name that is not
    a file on disk; None when ``path`` is to be read as given."""
    text = str(path)
    if Path(text).exists() or Path(text).name != text or text not in bundled_names(folder):
        return None
    return data_file(folder, f"{text}.yaml")


#: The scale presets (``presets/<name>.yaml``): each a partial configuration (robot,
#: controller gains, loop rate, the simulated scene) that a file, a campaign or a
#: simulator starts from (`firmware_py.app.config.with_preset`).
PRESET_NAMES = ("paper", "room")


def preset(name: str) -> dict:
    """The bundled scale preset ``name`` (one of `PRESET_NAMES`) as a fresh mapping."""
    from firmware_py.core.schema import parse_yaml

    if name not in PRESET_NAMES:
        raise ValueError(f"unknown preset {name!r}; one of {', '.join(PRESET_NAMES)}")
    source = f"<preset {name}>"
    return parse_yaml(data_file("presets", f"{name}.yaml").read_text(encoding="utf-8"), source)
