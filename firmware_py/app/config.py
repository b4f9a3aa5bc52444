"""The tt1d configuration: one YAML file, validated (pydantic v2) before anything moves.

Sections (each model lives with the code it configures; this module composes them):

=============  =================================================================
preset         a scale preset (``paper`` | ``room``, package data ``presets/``) that
               the file starts from; the file's own keys win (`with_preset`)
robot          `firmware_py.core.robot.RobotConfig` (geometry, limits)
controller     `firmware_py.core.config.ControllerConfig`
estimation     `firmware_py.core.config.EstimationConfig`
loop           `firmware_py.runtime.config.LoopConfig` (rate, staleness)
supervisor     `firmware_py.runtime.config.SupervisorConfig`
transport      the section of one transport kind, chosen by ``kind``: the transport
               registry's (`firmware_py.app.transports`: `SimTransport` below for
               ``sim``, `drivers.config.CanTransport`, `drivers.config.MavlinkTransport`)
target         `TargetConfig` (the taught target view)
logging        `LoggingConfig` (run records, log level, lock file)
camera, vision, capture, render, scene
               the vision engineer's sections (`tt1d teach`, rendered camera)
=============  =================================================================

`load_config(path)` (a file, a bundled configuration's bare name, or None: the embedded
default) returns a `Tt1dConfig` or raises `ConfigError`, whose ``problems``
are one readable line per problem, each naming the key path (``robot.wheel_radius:
must be > 0 (got -0.1)``): unknown keys (with the closest known key), wrong types,
out-of-range values, duplicate keys, YAML syntax errors with line and column, and
cross-section inconsistencies. ``tt1d`` exits with code 2 on any of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field

from drivers.config import CaptureConfig
from firmware_py.app import transports
from firmware_py.core.config import REFERENCE_FRAMES, ControllerConfig, EstimationConfig
from firmware_py.core.robot import RobotConfig
from firmware_py.core.schema import STRICT, ConfigError, SafePath, validate
from firmware_py.data import PRESET_NAMES, bundled_names, data_file, load_yaml, preset
from firmware_py.runtime.config import LoopConfig, SupervisorConfig
from firmware_py.vision.config import CameraConfig, FrontendConfig
from hil_sim.config import (
    ROOM_SCENE,
    PlantConfig,
    RenderConfig,
    SceneConfig,
    SensorConfig,
    StartPose,
    WorldConfig,
)

#: The embedded default configuration (the in-process simulator), package data.
DEFAULT_CONFIG = "default.yaml"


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
    target_frames:  still frames at the origin averaged into the target view
                    (`views.average_frames`; without ``target.view_file``).
    """

    model_config = STRICT

    kind: Literal["sim"] = "sim"
    initial_pose: StartPose = (-0.55, -1.35, -35.0)
    seed: int = Field(default=0, ge=0)
    world: WorldConfig = ROOM_SCENE
    sensor: SensorConfig = SensorConfig(noise_deg=0.1, outlier_ratio=0.1)
    plant: PlantConfig = PlantConfig()
    frame_rate_hz: float = Field(default=30.0, gt=0.0, le=1000.0)
    frame_latency: float = Field(default=0.0, ge=0.0, le=1.0)
    tensor: Literal["bearings", "metric"] = "bearings"
    arm_polls: int = Field(default=3, ge=1, le=10_000)
    target_frames: int = Field(default=REFERENCE_FRAMES, ge=1, le=1000)


# The `transport` section: one model per kind of the transport registry
# (`firmware_py.app.transports`; SimTransport above is its "sim" entry, so it is defined
# before the union is built from the registry here).
TransportConfig = transports.config_union()


class TargetConfig(BaseModel):
    """The taught target view (view 3).

    view_file: a target view taught by `tt1d teach` (``.npz``,
               `firmware_py.vision.target_view`) or a JSON file ``{"ids": [int...],
               "bearings_rad": [float...]}``; relative paths are relative to the config
               file. None: the simulator measures it at the origin (sim only).
    """

    model_config = STRICT

    view_file: SafePath | None = None


class LoggingConfig(BaseModel):
    """Logs and run records.

    root_dir:       run records go to <root_dir>/<date-time>-run/ (relative: to the cwd).
    record:         write run records at all.
    level:          log level on stderr.
    flush_interval: telemetry flushed (and fsynced) at least this often, s (<= 1).
    lock_file:      one `tt1d run` at a time holds an exclusive lock on this file.
    on_write_error: a record that cannot be written (disk full, I/O error, writer too
                    slow): "stop" faults the run (zero sent, exit 1), "continue" goes on
                    unrecorded (`firmware_py.runtime.records`).
    """

    model_config = STRICT

    root_dir: SafePath = "runs"
    record: bool = True
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    flush_interval: float = Field(default=1.0, gt=0.0, le=1.0)
    lock_file: SafePath = "/tmp/tt1d.lock"  # noqa: S108 - an flock target, not a data file
    on_write_error: Literal["stop", "continue"] = "stop"


class Tt1dConfig(BaseModel):
    """The whole configuration file (see the module docstring)."""

    model_config = STRICT

    preset: Literal[PRESET_NAMES] | None = None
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


def cross_check(cfg: Tt1dConfig) -> list[str]:
    """Consistency between sections (each problem names the keys involved)."""
    problems = []
    sim = cfg.transport.kind == "sim"
    hil = not sim and getattr(cfg.transport, "hil", False)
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


def merged(base, over):
    """``over`` laid on ``base``: mappings key by key (recursively), anything else from
    ``over``. Neither is modified."""
    if not (isinstance(base, dict) and isinstance(over, dict)):
        return over
    out = dict(base)
    for key, value in over.items():
        out[key] = merged(base[key], value) if key in base else value
    return out


def with_preset(data):
    """The file's mapping laid on its ``preset`` (none named: unchanged). The preset's
    transport section applies only to a file whose transport has the preset's kind (or
    none): a CAN robot takes the room gains and limits, not the simulated scene."""
    if not isinstance(data, dict) or data.get("preset") not in PRESET_NAMES:
        return data
    base = preset(data["preset"])
    transport = data.get("transport", {})
    kind = transport.get("kind", "sim") if isinstance(transport, dict) else None
    if kind != base.get("transport", {}).get("kind"):
        base.pop("transport", None)
    return merged(base, data)


def validate_config(data: dict, source: str = "<config>") -> Tt1dConfig:
    """Mapping (with its `preset` applied) -> Tt1dConfig, or ConfigError listing every
    problem."""
    cfg = validate(Tt1dConfig, with_preset(data), source)
    problems = cross_check(cfg)
    if problems:
        raise ConfigError(source, problems)
    return cfg


def bundled_configs() -> list[str]:
    """Names of the bundled configurations (``default``, ``field-can``, ``hil-can``, ...)."""
    return bundled_names("")


def load_config(path=None) -> Tt1dConfig:
    """Load and validate a YAML file: a path, or the bare name of a bundled configuration
    that is not a file here (``field-can``: `bundled_configs`); None: the embedded
    default, ``default.yaml`` of the package data (`firmware_py.data.load_yaml`).
    Relative paths inside (target.view_file) are resolved against the file's
    directory."""
    return load_yaml(data_file(DEFAULT_CONFIG) if path is None else path, validate_config,
                     folder="", resolve=_resolve_paths)


def _resolve_paths(cfg: Tt1dConfig, directory: Path) -> Tt1dConfig:
    if cfg.target.view_file is not None and not Path(cfg.target.view_file).is_absolute():
        cfg.target.view_file = str((directory / cfg.target.view_file).resolve())
    return cfg


def controller_config(cfg: Tt1dConfig) -> ControllerConfig:
    """The controller section as the loop's controller runs it: its saturation
    (``max_linear_velocity`` m/s, ``max_angular_velocity`` rad/s) capped at the robot's
    ``linear.x`` and ``angular.z`` velocity limits, so that the command it plans, and the
    commanded path its phase bounds count, is the one the supervisor lets through."""
    c, robot = cfg.controller, cfg.robot
    caps = {"max_linear_velocity": (c.max_linear_velocity, robot.linear.x.max_velocity),
            "max_angular_velocity": (c.max_angular_velocity, robot.angular.z.max_velocity)}
    update = {k: limit for k, (own, limit) in caps.items() if limit is not None and limit < own}
    return c.model_copy(update=update) if update else c


def resolved(cfg: Tt1dConfig) -> dict:
    """The configuration with every default filled in (JSON/YAML-friendly)."""
    return cfg.model_dump(mode="json")
