"""Strict YAML and readable validation errors for every file tt1d reads (the
configuration, HIL scenarios, simulation sections).

* `parse_yaml`: YAML text -> mapping with a SafeLoader that refuses duplicate keys;
  syntax errors carry line and column. Hostile input is refused before it is built:
  text over `MAX_YAML_BYTES`, nesting deeper than `MAX_YAML_DEPTH`, more than
  `MAX_YAML_NODES` nodes once aliases are expanded (billion laughs), and values Python
  cannot hold (a 5000-digit integer); the message never echoes the input.
* `read_yaml`: the same from a file (too large, unreadable or non-UTF-8 files are
  errors too; the size is checked before the file is read).
* `validate`: mapping -> pydantic model, or `ConfigError` with one line per problem,
  each naming the key path (``robot.wheel_radius: must be > 0 (got -0.1)``), unknown
  keys with the closest known key, the tag of a discriminated union (a ``kind`` key)
  checked against its allowed values, a NUL character in any string.
* `STRICT`: the pydantic config of every model of those files (unknown keys refused,
  every float finite, strings at most `MAX_STRING_CHARS`); `SafePath`: the type of
  every path field (`check_path`: no NUL, bounded length). docs/fuzzing.md.
"""

from __future__ import annotations

import difflib
import types
import typing
from pathlib import Path
from typing import Annotated, Union

import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, ValidationError


class ConfigError(Exception):
    """A file that cannot be used; ``problems``: one line per problem."""

    def __init__(self, source: str, problems: list[str]):
        self.source = str(source)
        self.problems = list(problems)
        super().__init__("\n".join(f"{self.source}: {p}" for p in self.problems))


# ----------------------------------------------------------------------------- models
MAX_STRING_CHARS = 4096
"""Longest string any field of a tt1d file accepts, characters."""
MAX_PATH_BYTES = 4095
"""Longest path accepted, bytes of UTF-8 (Linux PATH_MAX less the terminating NUL)."""
MAX_NAME_BYTES = 255
"""Longest component of a path accepted, bytes of UTF-8 (Linux NAME_MAX)."""

STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, str_max_length=MAX_STRING_CHARS)
"""The pydantic config of every model of a file tt1d reads: unknown keys are errors,
every float is finite (``.inf`` and ``.nan`` are refused; "no limit" is spelled None),
every string is bounded."""


def check_path(value: str) -> str:
    """A path from a file tt1d reads: not empty, no NUL (the OS would refuse it, and
    `pathlib.Path.exists` then answers False for ever), at most `MAX_PATH_BYTES` in all and
    `MAX_NAME_BYTES` per component; raises ValueError."""
    if not value:
        raise ValueError("a path cannot be empty")
    if "\0" in value:
        raise ValueError("a path cannot contain a NUL character")
    size = len(value.encode("utf-8", "surrogatepass"))
    if size > MAX_PATH_BYTES:
        raise ValueError(f"a path is at most {MAX_PATH_BYTES} bytes long ({size} bytes)")
    if any(len(part.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES
           for part in value.split("/")):
        raise ValueError(f"a path component is at most {MAX_NAME_BYTES} bytes long")
    return value


#: The type of every path field (`check_path`).
SafePath = Annotated[str, AfterValidator(check_path)]


# ----------------------------------------------------------------------------- YAML
MAX_YAML_BYTES = 1 << 20
"""Largest YAML text accepted, bytes (tt1d's files are a few kB)."""
MAX_YAML_DEPTH = 64
"""Deepest nesting of mappings and sequences accepted."""
MAX_YAML_NODES = 200_000
"""Most nodes accepted with every alias expanded (the document as the program sees it)."""


class _Refused(Exception):
    """A document refused by a resource limit (message for the user)."""


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys (PyYAML silently keeps the last one) and
    nesting deeper than MAX_YAML_DEPTH while it composes (before any recursion limit)."""

    _depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                mark = self.peek_event().start_mark
                raise _Refused(f"nested deeper than {MAX_YAML_DEPTH} levels "
                               f"(line {mark.line + 1})")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def _check_expanded_size(root) -> None:
    """Count nodes as the constructed data would hold them (an alias counts again at
    every use); stop at MAX_YAML_NODES without building anything."""
    budget = MAX_YAML_NODES
    stack = [root]
    while stack:
        node = stack.pop()
        budget -= 1
        if budget < 0:
            raise _Refused(f"more than {MAX_YAML_NODES} values once aliases are expanded "
                           "(an alias bomb?)")
        if isinstance(node, yaml.SequenceNode):
            stack.extend(node.value)
        elif isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                stack.append(key)
                stack.append(value)


def _construct_mapping(loader, node, deep=False):
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, f"unhashable key {key!r}", key_node.start_mark) from None
        if key in seen:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping", node.start_mark,
                f"duplicate key {key!r} (first at line {seen[key] + 1})", key_node.start_mark)
        seen[key] = key_node.start_mark.line
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _load(text: str):
    loader = _StrictLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_expanded_size(node)
        return loader.construct_document(node)
    finally:
        loader.dispose()


def parse_yaml(text: str, source: str = "<config>") -> dict:
    """YAML text -> mapping; raises ConfigError (with line:column) on bad YAML and on
    input over the limits above."""
    if len(text) > MAX_YAML_BYTES:
        raise ConfigError(source, [f"larger than {MAX_YAML_BYTES} bytes "
                                   f"({len(text)} characters): not a tt1d file"])
    try:
        data = _load(text)
    except _Refused as exc:
        raise ConfigError(source, [f"refused: {exc}"]) from None
    except (ValueError, RecursionError) as exc:
        raise ConfigError(source, [f"YAML value: {type(exc).__name__}: "
                                   f"{_short_message(exc)}"]) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        raise ConfigError(source, [f"YAML syntax: {where}{exc.problem or exc}"]) from None
    except yaml.YAMLError as exc:
        raise ConfigError(source, [f"YAML syntax: {exc}"]) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(source, [f"(top level): must be a mapping of sections, got "
                                   f"{type(data).__name__}"])
    return data


def _short_message(exc: Exception) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return text if len(text) <= 120 else text[:117] + "..."


def read_yaml(path) -> dict:
    """A YAML file -> mapping; raises ConfigError (too large, unreadable, not UTF-8, bad
    YAML)."""
    p = Path(path)
    try:
        if "\0" in str(p):
            raise OSError("the path contains a NUL character")
        size = p.stat().st_size
        if size > MAX_YAML_BYTES:
            raise ConfigError(str(p), [f"larger than {MAX_YAML_BYTES} bytes ({size} bytes): "
                                       "not a tt1d file"])
        with p.open("rb") as f:
            raw = f.read(MAX_YAML_BYTES + 1)
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(str(p), [f"cannot read the file: not UTF-8 text (byte "
                                   f"{exc.start}: {exc.reason})"]) from None
    except (OSError, ValueError) as exc:
        raise ConfigError(str(p), [f"cannot read the file: {exc}"]) from None
    return parse_yaml(text, str(p))


# ----------------------------------------------------------------------------- messages
def _union_models(annotation) -> list[type[BaseModel]]:
    """The BaseModel classes inside an annotation (Optional, Annotated, Union)."""
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _union_models(typing.get_args(annotation)[0])
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    if origin in (Union, types.UnionType):
        return [m for a in typing.get_args(annotation) for m in _union_models(a)]
    return []


def _tag_of(model: type[BaseModel]) -> tuple[str, ...]:
    kind = model.model_fields.get("kind")
    return typing.get_args(kind.annotation) if kind is not None else ()


def _tags(annotation) -> tuple[str, ...]:
    """The ``kind`` tags of a discriminated union (empty: not one)."""
    return tuple(t for m in _union_models(annotation) for t in _tag_of(m))


def _members(annotation) -> list:
    """The alternatives of a union annotation other than None (Annotated unwrapped);
    [annotation] when it is not a union."""
    if typing.get_origin(annotation) is Annotated:
        return _members(typing.get_args(annotation)[0])
    if typing.get_origin(annotation) in (Union, types.UnionType):
        return [m for a in typing.get_args(annotation) if a is not type(None)
                for m in _members(a)]
    return [annotation]


def _type_name(annotation) -> str:
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}
    if typing.get_origin(annotation) is Annotated:
        return _type_name(typing.get_args(annotation)[0])
    return names.get(annotation, getattr(annotation, "__name__", str(annotation)))


def _display_loc(root: type[BaseModel], loc: tuple):
    """Key path for display (union tags dropped), the model owning the last key, the
    annotation of the last field and whether the error is one alternative's of a plain
    union (``int | str``: pydantic adds the alternative's name to the path)."""
    out: list = []
    model: type[BaseModel] | None = root
    owner, annotation = root, None
    member = False
    i = 0
    while i < len(loc):
        part = loc[i]
        out.append(part)
        owner, annotation, member = model, None, False
        if model is not None and isinstance(part, str) and part in model.model_fields:
            annotation = model.model_fields[part].annotation
            models = _union_models(annotation)
            tags = _tags(annotation)
            nxt = loc[i + 1] if i + 1 < len(loc) else None
            if tags and nxt in tags:
                model = next(m for m in models if nxt in _tag_of(m))
                i += 1  # the discriminator element pydantic adds
            elif not tags and len(_members(annotation)) > 1 and isinstance(nxt, str):
                model, member = None, True
                i += 1  # the alternative's name pydantic adds
            else:
                model = models[0] if len(models) == 1 else None
        else:
            model = None
        i += 1
    return out, owner, annotation, member


def _fmt_path(parts: list) -> str:
    s = ""
    for p in parts:
        s += f"[{p}]" if isinstance(p, int) else (f".{p}" if s else str(p))
    return s or "(top level)"


def _short(value) -> str:
    r = repr(value)
    return r if len(r) <= 60 else r[:57] + "..."


def format_errors(exc: ValidationError, root: type[BaseModel]) -> list[str]:
    """One readable line per pydantic error of validating ``root``, naming the key path."""
    lines: list[str] = []
    alternatives: dict[str, list] = {}  # path -> its errors, one per alternative of a union
    for err in exc.errors(include_url=False):
        parts, owner, annotation, member = _display_loc(root, tuple(err["loc"]))
        path = _fmt_path(parts)
        kind = err["type"]
        if member:
            if path not in alternatives:
                lines.append(path)  # placeholder, keeps the order
                alternatives[path] = [annotation]
            alternatives[path].append(err)
            continue
        tags = ", ".join(_tags(annotation)) if annotation is not None else ""
        if kind == "extra_forbidden":
            key = parts[-1] if parts else "?"
            known = sorted(owner.model_fields) if owner is not None else []
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            allowed = f" (known keys: {', '.join(known)})" if known and not close else ""
            lines.append(f"{path}: unknown key{hint}{allowed}")
        elif kind == "missing":
            what = "value is missing (too few items)" if parts and isinstance(parts[-1], int) \
                else "required key is missing"
            lines.append(f"{path}: {what}")
        elif kind in ("model_type", "model_attributes_type", "dict_type"):
            lines.append(f"{path}: must be a mapping of keys (got {_short(err.get('input'))})")
        elif kind == "union_tag_invalid":
            lines.append(f"{path}.kind: must be one of {tags} "
                         f"(got {_short(err.get('ctx', {}).get('tag'))})")
        elif kind == "union_tag_not_found":
            lines.append(f"{path}.kind: required key is missing (one of {tags})")
        else:
            lines.append(_message(path, err))
    return [_one_of(line, *alternatives[line]) if line in alternatives else line
            for line in lines]


def _one_of(path: str, annotation, *errors) -> str:
    """One line for a value no alternative of a plain union accepts: the error of an
    alternative whose type the value has (a NUL in a path), else the types allowed."""
    fitting = [e for e in errors if not e["type"].endswith(("_type", "_parsing"))]
    if fitting:
        return _message(path, fitting[0])
    names = " or ".join(_type_name(a) for a in _members(annotation))
    return f"{path}: must be {names} (got {_short(errors[0].get('input'))})"


def error_message(err) -> str:
    """The text of one pydantic error (an item of ``ValidationError.errors()``) as every
    tt1d message shows it: without pydantic's "Value error, " prefix, lower case first."""
    msg = err["msg"]
    for prefix in ("Value error, ", "Assertion failed, "):
        msg = msg[len(prefix):] if msg.startswith(prefix) else msg
    return msg[0].lower() + msg[1:] if msg else msg


def _message(path: str, err) -> str:
    return f"{path}: {error_message(err)} (got {_short(err.get('input'))})"


M = typing.TypeVar("M", bound=BaseModel)


def nul_problems(data, path: tuple = ()) -> list[str]:
    """One line per string (key or value) holding a NUL character, naming its key path:
    no tt1d file has a use for one, and the OS refuses it in names, paths and hosts."""
    found = []
    stack = [(path, data)]
    while stack:
        where, node = stack.pop()
        if isinstance(node, str) and "\0" in node:
            found.append(f"{_fmt_path(list(where))}: a NUL character is not allowed "
                         f"(got {_short(node)})")
        elif isinstance(node, dict):
            for key, value in node.items():
                if isinstance(key, str) and "\0" in key:
                    found.append(f"{_fmt_path(list(where))}: a key holds a NUL character "
                                 f"(got {_short(key)})")
                stack.append(((*where, key), value))
        elif isinstance(node, (list, tuple)):
            stack.extend(((*where, i), v) for i, v in enumerate(node))
    return sorted(found)


def validate(model: type[M], data, source: str, error: type[ConfigError] = ConfigError) -> M:
    """Mapping -> ``model``, or ``error`` (a ConfigError) listing every problem (a NUL in
    any string is one: `nul_problems`)."""
    if not isinstance(data, dict):
        raise error(source, [f"(top level): must be a mapping, got {type(data).__name__}"])
    nul = nul_problems(data)
    try:
        out = model.model_validate(data)
    except ValidationError as exc:
        where = {line.split(": ", 1)[0] for line in nul}
        raise error(source, nul + [line for line in format_errors(exc, model)
                                   if line.split(": ", 1)[0] not in where]) from None
    if nul:
        raise error(source, nul)
    return out
