"""The bundled data of tt1d: this directory, installed as the package ``firmware_py.data``
(default configuration, scale presets, field examples, CANSimple DBC, HIL scenarios,
campaigns, systemd unit).

Read it through `data_file` (importlib.resources), never through a path relative to a
source file: an installed wheel has no checkout around it. `load_yaml` is the one loader
of the YAML files tt1d validates (configurations, HIL scenarios, campaign specs): a file,
or a bundled one named by its bare name.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from firmware_py.core.schema import ConfigError, read_yaml

if TYPE_CHECKING:  # Python >= 3.11 (3.10: importlib.abc.Traversable)
    from importlib.resources.abc import Traversable

M = TypeVar("M")


def data_file(*parts: str) -> Traversable:
    """The bundled file ``parts`` (e.g. ``data_file("scenarios", "room.yaml")``; an empty
    part is skipped: ``data_file("")`` is this directory)."""
    node = resources.files(__name__)
    for part in parts:
        if part:
            node = node.joinpath(part)
    return node


def bundled_names(folder: str) -> list[str]:
    """Names of the bundled YAML files in ``folder`` (``"scenarios"`` -> ``room``, ...;
    ``""``: this directory, ``default``, ``field-can``, ...)."""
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


def load_yaml(path, validate: Callable[[dict, str], M], *, folder: str | None = None,
              error: type[ConfigError] = ConfigError,
              resolve: Callable[[M, Path], M] | None = None) -> M:
    """A YAML file -> its validated model.

    path:     a file; with ``folder``, a bare name that is not a file here names the
              bundled ``folder/<name>.yaml`` (`bundled_yaml`); or a bundled file itself
              (a `data_file`).
    validate: (mapping, source) -> model; raises ``error`` with one line per problem,
              each naming its key path (`firmware_py.core.schema.validate`).
    error:    the `ConfigError` (sub)class raised for a file that cannot be read (missing,
              too large, not UTF-8, YAML syntax with line and column, duplicate keys).
    resolve:  (model, the file's directory) -> model: relative paths inside the file are
              relative to it.
    """
    if not isinstance(path, (str, os.PathLike)):   # a bundled file of a zipped package
        with resources.as_file(path) as file:
            return load_yaml(file, validate, error=error, resolve=resolve)
    bundled = bundled_yaml(path, folder) if folder is not None else None
    if bundled is not None:
        with resources.as_file(bundled) as file:
            return load_yaml(file, validate, error=error, resolve=resolve)
    p = Path(path)
    try:
        data = read_yaml(p)
    except ConfigError as exc:
        raise error(exc.source, exc.problems) from None
    model = validate(data, str(p))
    return model if resolve is None else resolve(model, p.parent)
