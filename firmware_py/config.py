"""The tt1d configuration: one YAML file, validated (pydantic v2) before anything moves.

Sections (each model lives with the code it configures; this module composes them):

=============  =================================================================
robot          `firmware_py.supervisor.RobotConfig` (geometry, limits)
controller     `firmware_py.control.ControllerConfig`
estimation     `firmware_py.tensor.EstimationConfig`
loop           `firmware_py.loop.LoopConfig` (rate, staleness)
supervisor     `firmware_py.supervisor.SupervisorConfig`
transport      one of `SimTransport` (kind: sim), `CanTransport` (kind: can),
               `MavlinkTransport` (kind: mavlink), chosen by ``kind``
target         `TargetConfig` (the taught target view)
logging        `LoggingConfig` (run records, log level, lock file)
camera, vision, capture, render, scene
               the vision engineer's sections (`tt1d teach`, rendered camera)
=============  =================================================================

`load_config(path)` returns a `Tt1dConfig` or raises `ConfigError`, whose ``problems``
are one readable line per problem, each naming the key path (``robot.wheel_radius:
must be > 0 (got -0.1)``): unknown keys (with the closest known key), wrong types,
out-of-range values, duplicate keys, YAML syntax errors with line and column, and
cross-section inconsistencies. ``tt1d`` exits with code 2 on any of them.
"""

from __future__ import annotations

import difflib
import json
import math
import typing
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from drivers.base import BadFrameError, BearingFrame
from drivers.bearing_udp import BearingUdpConfig
from drivers.camera import CaptureConfig
from drivers.mavlink_rover import MavlinkTransportConfig
from drivers.odrive_can import CanTransportConfig
from firmware_py.control import ControllerConfig
from firmware_py.loop import LoopConfig
from firmware_py.supervisor import RobotConfig, SupervisorConfig
from firmware_py.tensor import EstimationConfig
from firmware_py.vision.camera_model import CameraConfig
from firmware_py.vision.frontend import FrontendConfig
from hil_sim.plant import PlantConfig
from hil_sim.render import RenderConfig, SceneConfig
from hil_sim.sensor import SensorConfig
from hil_sim.world import ROOM_SCENE, WorldConfig

#: The embedded default configuration (the in-process simulator).
DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "default.yaml"


class ConfigError(Exception):
    """A configuration that cannot be used; ``problems``: one line per problem."""

    def __init__(self, source: str, problems: list[str]):
        self.source = str(source)
        self.problems = list(problems)
        super().__init__("\n".join(f"{self.source}: {p}" for p in self.problems))


# ----------------------------------------------------------------------------- sections
class SimTransport(BaseModel):
    """In-process simulator (`kind: sim`): a `drivers.fakes.FakeBase` moving a
    `hil_sim.plant.Unicycle`, seen by a `hil_sim.sensor.BearingSensor` in a seeded
    `hil_sim.world.LandmarkWorld`.

    initial_pose:   start pose (x m, z m, phi deg); the target is the origin, heading 0.
    seed:           seeds the world, the sensor and the estimator.
    world, sensor, plant: the simulation engineer's sections.
    frame_rate_hz:  bearing frames per (simulated) second.
    frame_latency:  capture-to-delivery delay of a frame, s.
    tensor:         "bearings" (estimated from the sensor) or "metric" (ground truth, eq. 3).
    arm_polls:      polls the simulated base takes to become ready.
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["sim"] = "sim"
    initial_pose: tuple[float, float, float] = (-0.55, -1.35, -35.0)
    seed: int = Field(default=0, ge=0)
    world: WorldConfig = ROOM_SCENE
    sensor: SensorConfig = SensorConfig(noise_deg=0.1, outlier_ratio=0.1)
    plant: PlantConfig = PlantConfig()
    frame_rate_hz: float = Field(default=30.0, gt=0.0, le=1000.0)
    frame_latency: float = Field(default=0.0, ge=0.0, le=1.0)
    tensor: Literal["bearings", "metric"] = "bearings"
    arm_polls: int = Field(default=3, ge=1, le=10_000)

    @field_validator("initial_pose")
    @classmethod
    def _finite_pose(cls, v):
        if not all(math.isfinite(p) for p in v):
            raise ValueError("initial_pose must be finite (x m, z m, phi deg)")
        if math.hypot(v[0], v[1]) < 1e-6:
            raise ValueError("initial_pose coincides with the target (the origin)")
        return v


class CanTransport(BaseModel):
    """ODrive CANSimple base over CAN (`kind: can`): ``can`` is the driver's section
    (`drivers.odrive_can.CanTransportConfig`); bearing frames arrive over UDP
    (``bearing_udp``: `drivers.bearing_udp.BearingUdpConfig`).

    hil:  the peer is the HIL simulator (`tt1d hil`): allows ``loop.time_scale`` (the
          simulator runs its plant at the same scale) and a target view taken from the
          simulator at start-up. Never set it on a real robot.
    seed: seeds the estimator's RANSAC (None: from the OS, the field default).
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["can"]
    can: CanTransportConfig = CanTransportConfig()
    bearing_udp: BearingUdpConfig = BearingUdpConfig()
    hil: bool = False
    seed: int | None = Field(default=None, ge=0)


class MavlinkTransport(BaseModel):
    """ArduPilot Rover over MAVLink (`kind: mavlink`): ``mavlink`` is the driver's section
    (`drivers.mavlink_rover.MavlinkTransportConfig`); bearing frames arrive over UDP
    (``bearing_udp``); ``hil`` and ``seed`` as in `CanTransport`."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["mavlink"]
    mavlink: MavlinkTransportConfig = MavlinkTransportConfig()
    bearing_udp: BearingUdpConfig = BearingUdpConfig()
    hil: bool = False
    seed: int | None = Field(default=None, ge=0)


TransportConfig = Annotated[Union[SimTransport, CanTransport, MavlinkTransport],
                            Field(discriminator="kind")]
TRANSPORT_KINDS = ("sim", "can", "mavlink")


class TargetConfig(BaseModel):
    """The taught target view (view 3).

    view_file: a target view taught by `tt1d teach` (``.npz``,
               `firmware_py.vision.target_view`) or a JSON file ``{"ids": [int...],
               "bearings_rad": [float...]}``; relative paths are relative to the config
               file. None: the simulator measures it at the origin (sim only).
    """

    model_config = ConfigDict(extra="forbid")

    view_file: str | None = None


class LoggingConfig(BaseModel):
    """Logs and run records.

    root_dir:       run records go to <root_dir>/<date-time>-run/ (relative: to the cwd).
    record:         write run records at all.
    level:          log level on stderr.
    flush_interval: telemetry flushed (and fsynced) at least this often, s (<= 1).
    lock_file:      one `tt1d run` at a time holds an exclusive lock on this file.
    """

    model_config = ConfigDict(extra="forbid")

    root_dir: str = "runs"
    record: bool = True
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    flush_interval: float = Field(default=1.0, gt=0.0, le=1.0)
    lock_file: str = "/tmp/tt1d.lock"


class Tt1dConfig(BaseModel):
    """The whole configuration file (see the module docstring)."""

    model_config = ConfigDict(extra="forbid")

    robot: RobotConfig = RobotConfig()
    controller: ControllerConfig = ControllerConfig()
    estimation: EstimationConfig = EstimationConfig()
    loop: LoopConfig = LoopConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    transport: TransportConfig = SimTransport()
    target: TargetConfig = TargetConfig()
    logging: LoggingConfig = LoggingConfig()
    # vision sections (read by `tt1d teach` and the camera path; see docs/vision.md)
    camera: CameraConfig = CameraConfig()
    vision: FrontendConfig = FrontendConfig()
    capture: CaptureConfig = CaptureConfig()
    render: RenderConfig = RenderConfig()
    scene: SceneConfig = SceneConfig()


# ----------------------------------------------------------------------------- YAML
class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys (PyYAML silently keeps the last one)."""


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


def parse_yaml(text: str, source: str = "<config>") -> dict:
    """YAML text -> mapping; raises ConfigError (with line:column) on bad YAML."""
    try:
        data = yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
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


# ----------------------------------------------------------------------------- messages
def _model_of(annotation, tag=None):
    """The BaseModel class inside an annotation (Optional, Annotated union by tag)."""
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _model_of(typing.get_args(annotation)[0], tag)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if origin in (Union, getattr(__import__("types"), "UnionType", Union)):
        models = [_model_of(a) for a in typing.get_args(annotation)]
        models = [m for m in models if m is not None]
        if tag is not None:
            for m in models:
                kind = m.model_fields.get("kind")
                if kind is not None and tag in typing.get_args(kind.annotation):
                    return m
        return models[0] if len(models) == 1 else None
    return None


def _display_loc(loc: tuple) -> tuple[list, BaseModel | None]:
    """Key path for display (the union tag dropped) and the model owning the last key."""
    out: list = []
    model = Tt1dConfig
    i = 0
    while i < len(loc):
        part = loc[i]
        out.append(part)
        owner = model
        if model is not None and isinstance(part, str) and part in model.model_fields:
            ann = model.model_fields[part].annotation
            tag = loc[i + 1] if (i + 1 < len(loc) and part == "transport") else None
            model = _model_of(ann, tag)
            if tag is not None and tag in TRANSPORT_KINDS:
                i += 1  # skip the discriminator element pydantic adds
        else:
            model = None
        i += 1
        if i == len(loc):
            return out, owner
    return out, model


def _fmt_path(parts: list) -> str:
    s = ""
    for p in parts:
        s += f"[{p}]" if isinstance(p, int) else (f".{p}" if s else str(p))
    return s or "(top level)"


def _short(value) -> str:
    r = repr(value)
    return r if len(r) <= 60 else r[:57] + "..."


def format_errors(exc: ValidationError) -> list[str]:
    """One readable line per pydantic error, naming the key path."""
    lines = []
    for err in exc.errors(include_url=False):
        parts, owner = _display_loc(tuple(err["loc"]))
        path = _fmt_path(parts)
        kind = err["type"]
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
            lines.append(f"{path}.kind: must be one of {', '.join(TRANSPORT_KINDS)} "
                         f"(got {_short(err.get('ctx', {}).get('tag'))})")
        elif kind == "union_tag_not_found":
            lines.append(f"{path}.kind: required key is missing (one of "
                         f"{', '.join(TRANSPORT_KINDS)})")
        else:
            msg = err["msg"]
            for prefix in ("Value error, ", "Assertion failed, "):
                msg = msg[len(prefix):] if msg.startswith(prefix) else msg
            msg = msg[0].lower() + msg[1:] if msg else msg
            lines.append(f"{path}: {msg} (got {_short(err.get('input'))})")
    return lines


def cross_check(cfg: Tt1dConfig) -> list[str]:
    """Consistency between sections (each problem names the keys involved)."""
    problems = []
    sim = cfg.transport.kind == "sim"
    hil = bool(getattr(cfg.transport, "hil", False))
    if cfg.loop.time_scale != 1.0 and not (sim or hil):
        problems.append(f"loop.time_scale: only the sim transport can run faster or slower "
                        f"than real time (got {cfg.loop.time_scale:g} with transport.kind "
                        f"{cfg.transport.kind!r}; a HIL simulator peer: transport.hil: true)")
    if cfg.controller.phi1_mode == "known" and not sim:
        problems.append("controller.phi1_mode: 'known' needs the true initial heading, which "
                        "only the sim transport has")
    if cfg.target.view_file is None and not (sim or hil):
        problems.append(f"target.view_file: required with transport.kind "
                        f"{cfg.transport.kind!r} (only the simulator can measure the target)")
    if cfg.loop.min_triplets < cfg.estimation.min_inliers:
        problems.append(f"loop.min_triplets: must be >= estimation.min_inliers "
                        f"({cfg.loop.min_triplets} < {cfg.estimation.min_inliers})")
    if cfg.supervisor.min_inliers < cfg.estimation.min_inliers:
        problems.append(f"supervisor.min_inliers: must be >= estimation.min_inliers "
                        f"({cfg.supervisor.min_inliers} < {cfg.estimation.min_inliers})")
    if cfg.loop.max_frame_age < 1.0 / cfg.loop.rate_hz:
        problems.append(f"loop.max_frame_age: shorter than one cycle "
                        f"({cfg.loop.max_frame_age:g} s < {1.0 / cfg.loop.rate_hz:g} s)")
    return problems


def validate_config(data: dict, source: str = "<config>") -> Tt1dConfig:
    """Mapping -> Tt1dConfig, or ConfigError listing every problem."""
    try:
        cfg = Tt1dConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, format_errors(exc)) from None
    problems = cross_check(cfg)
    if problems:
        raise ConfigError(source, problems)
    return cfg


def load_config(path=None) -> Tt1dConfig:
    """Load and validate a YAML file (None: the embedded default, config/default.yaml).
    Relative paths inside (target.view_file) are resolved against the file's directory."""
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(p), [f"cannot read the file: {exc}"]) from None
    cfg = validate_config(parse_yaml(text, str(p)), str(p))
    if cfg.target.view_file is not None and not Path(cfg.target.view_file).is_absolute():
        cfg.target.view_file = str((p.parent / cfg.target.view_file).resolve())
    return cfg


def resolved(cfg: Tt1dConfig) -> dict:
    """The configuration with every default filled in (JSON/YAML-friendly)."""
    return cfg.model_dump(mode="json")


# ----------------------------------------------------------------------------- target view
def load_target_view(path) -> BearingFrame:
    """A target view file (see `TargetConfig`) -> BearingFrame; raises ConfigError."""
    p = Path(path)
    if p.suffix.lower() == ".npz":
        from firmware_py.vision.target_view import TargetView, TargetViewError
        try:
            return TargetView.load(p).frame()
        except (TargetViewError, OSError, ValueError) as exc:
            raise ConfigError(str(p), [f"target view: {exc}"]) from None
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(str(p), [f"target view: cannot read: {exc}"]) from None
    if not isinstance(data, dict) or "ids" not in data or "bearings_rad" not in data:
        raise ConfigError(str(p), ["target view: expected an object with 'ids' and "
                                   "'bearings_rad'"])
    try:
        frame = BearingFrame.create(data["ids"], data["bearings_rad"], stamp=0.0)
    except BadFrameError as exc:
        raise ConfigError(str(p), [f"target view: {exc}"]) from None
    return frame


def save_target_view(path, frame: BearingFrame) -> None:
    """Write a BearingFrame as a target view file."""
    Path(path).write_text(json.dumps({"ids": np.asarray(frame.ids).tolist(),
                                      "bearings_rad": np.asarray(frame.bearings).tolist()}),
                          encoding="utf-8")
