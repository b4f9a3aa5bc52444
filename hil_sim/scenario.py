"""HIL scenarios: what `tt1d hil` simulates (the scene, the sensor, the start pose, the
transport, the time scale) and which faults it injects.

A `Scenario` is read from YAML (`load_scenario`, ``tt1d hil --scenario FILE``, or a
bundled one by name, ``--scenario room``: package data ``scenarios/``, the source tree's
``config/scenarios/``) or built from defaults, then overridden by command-line flags
(`Scenario.with_overrides`). Units: m, s, deg where named (the start heading), Hz.

The scenario belongs to the simulator side: the simulator process receives it (the CAN
node as its node YAML, `node_config`; the MAVLink vehicle as ``--scenario FILE``) and
draws the landmark world and the sensor noise from ``seed``. The controller side only
gets the transport, the time scale, the estimator seed and the taught target view that
the simulator measures at the origin; it never sees the world or the true pose.

Time: ``time_scale`` simulated seconds per wall second, honoured by both processes (the
simulator's plant clock and the loop's `firmware_py.core.clock.ScaledClock`). Every time in
a scenario (``inject.*_at``, ``settle_time``) is simulated time, except
``max_wall_time`` (wall seconds: the harness's own bound).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, model_validator

from firmware_py.core.angles import wrap
from firmware_py.core.clock import TimeScale
from firmware_py.core.schema import STRICT, ConfigError, SafePath, validate
from firmware_py.data import bundled_names, data_file, load_yaml
from hil_sim.config import (
    ROOM_SCENE,
    PlantConfig,
    RenderConfig,
    SceneConfig,
    SensorConfig,
    StartPose,
    WorldConfig,
)
from hil_sim.odrive_axis import AxisConfig

#: The bundled scenario files (package data, ``firmware_py.data``).
SCENARIO_DIR = data_file("scenarios")
#: The transport kinds whose far side the HIL simulator plays, and the process that
#: plays it (``python -m MODULE``): a scenario's ``transport`` is one of them. Each is
#: a kind of the transport registry (`firmware_py.app.transports`, whose `hil_kinds`
#: are these; `tests/test_transports.py`).
SIMULATORS: dict[str, str] = {"can": "hil_sim.can_node", "mavlink": "hil_sim.mavlink_vehicle"}
#: Highest time scale of ``camera: rendered``: render + front end take 25-80 ms of wall
#: time per frame on their own thread (docs/hil.md), i.e. frames up to 0.2 simulated s
#: old at scale 2, against the loop's max_frame_age.
RENDERED_MAX_TIME_SCALE = 2.0
#: Default success tolerances of a HIL run (3 cm, 1 deg).
POSITION_TOLERANCE_M = 0.03
HEADING_TOLERANCE_DEG = 1.0


class ScenarioError(ConfigError, ValueError):
    """A scenario that cannot be used; ``problems``: one line per problem."""


class Injection(BaseModel):
    """Faults the harness injects (times: simulated s since the controller started).

    kill_simulator_at:  SIGKILL the simulator process (both transports).
    stop_heartbeats_at: the CAN node stops sending heartbeats (SIGUSR1; CAN only).
    refuse_mode:        the vehicle DENIES DO_SET_MODE GUIDED (MAVLink only).
    refuse_arm:         every arm request FAILS, like a failed pre-arm check (MAVLink only).
    """

    model_config = STRICT

    kill_simulator_at: float | None = Field(default=None, ge=0.0)
    stop_heartbeats_at: float | None = Field(default=None, ge=0.0)
    refuse_mode: bool = False
    refuse_arm: bool = False

    @property
    def any(self) -> bool:
        return (self.kill_simulator_at is not None or self.stop_heartbeats_at is not None
                or self.refuse_mode or self.refuse_arm)


class Scenario(BaseModel):
    """One HIL run (see the module docstring).

    name:              label in the run record.
    transport:         the transport whose far side the simulator plays (`SIMULATORS`):
                       ``can`` (ODrive CANSimple node) or ``mavlink`` (ArduPilot Rover).
    initial:           start pose (x m, z m, phi deg); the target is the origin, heading 0.
    seed:              seeds the world, the sensor, the encoder noise and the estimator.
    world, sensor:     the landmark world and the bearing sensor (hil_sim.world/sensor).
    plant:             limits of the simulated base (None: the simulator's default).
    time_scale:        simulated seconds per wall second (both processes;
                       `firmware_py.core.clock.check_time_scale`).
    bearing_rate:      bearing frames per simulated second, Hz.
    can_interface:     ``socketcand`` (the node serves the bus on 127.0.0.1) or
                       ``socketcan`` (kernel SocketCAN, ``can_channel``, e.g. vcan0).
    can_channel:       CAN channel / socketcand bus name.
    axis:              the simulated ODrive axes (watchdog, dynamics; CAN).
    guided_timeout:    the vehicle's GUIDED timeout, s (MAVLink; Rover hard-codes 3 s).
    camera:            where the controller's bearings come from: ``bearings`` (the
                       simulator's bearing sensor on its landmark world, over UDP) or
                       ``rendered`` (images of ``scene`` rendered at the simulator's true
                       pose, streamed to the controller process over loopback UDP,
                       `hil_sim.truth_udp`, through the vision front end).
    scene, render:     the textured world and the rendered camera (``camera: rendered``;
                       `hil_sim.config.SceneConfig`, `RenderConfig`: its ``frame_rate_hz``
                       is the camera's frame rate on the loop clock).
    mavproxy:          route the MAVLink link through MAVProxy (a real ground-station
                       stack: vehicle -> MAVProxy --master, MAVProxy --out -> controller);
                       MAVLink only, needs MAVProxy installed (``python -m
                       MAVProxy.mavproxy``).
    controller_config: tt1d YAML of the controller side (None: the bundled
                       config/hil-<transport>.yaml); relative to the scenario file.
    position_tolerance, heading_tolerance: success, m and deg (default 3 cm, 1 deg).
    settle_time:       simulated s between the end of the run and reading the final truth.
    max_wall_time:     wall s; the harness e-stops the run after this long.
    inject:            fault injection (`Injection`).
    """

    model_config = STRICT

    name: str = "room"
    transport: Literal[tuple(SIMULATORS)] = "can"
    initial: StartPose = (-0.55, -1.35, -35.0)
    seed: int = Field(default=0, ge=0, le=2**32 - 1)
    world: WorldConfig = ROOM_SCENE
    sensor: SensorConfig = SensorConfig(noise_deg=0.1, outlier_ratio=0.1)
    plant: PlantConfig | None = None
    time_scale: TimeScale = 1.0
    bearing_rate: float = Field(default=30.0, gt=0.0, le=200.0)
    can_interface: Literal["socketcand", "socketcan"] = "socketcand"
    can_channel: str = Field(default="vcan0", min_length=1, pattern=r"^[A-Za-z0-9_.\-]+$")
    axis: AxisConfig = AxisConfig()
    guided_timeout: float = Field(default=3.0, gt=0.0, le=600.0)
    camera: Literal["bearings", "rendered"] = "bearings"
    scene: SceneConfig = SceneConfig()
    render: RenderConfig = RenderConfig()
    mavproxy: bool = False
    controller_config: SafePath | None = None
    position_tolerance: float = Field(default=POSITION_TOLERANCE_M, gt=0.0)
    heading_tolerance: float = Field(default=HEADING_TOLERANCE_DEG, gt=0.0)
    settle_time: float = Field(default=0.5, ge=0.0, le=10.0)
    max_wall_time: float = Field(default=120.0, gt=0.0, le=3600.0)
    inject: Injection = Injection()

    @model_validator(mode="after")
    def _transport_specific(self) -> "Scenario":
        inj = self.inject
        if self.transport == "mavlink":
            if inj.stop_heartbeats_at is not None:
                raise ValueError("inject.stop_heartbeats_at is a CAN fault (transport: can)")
        elif inj.refuse_mode or inj.refuse_arm:
            raise ValueError("inject.refuse_mode / refuse_arm are MAVLink faults "
                             "(transport: mavlink)")
        elif self.mavproxy:
            raise ValueError("mavproxy routes a MAVLink link (transport: mavlink)")
        if self.camera == "rendered" and self.time_scale > RENDERED_MAX_TIME_SCALE:
            raise ValueError(f"camera: rendered runs at time_scale <= "
                             f"{RENDERED_MAX_TIME_SCALE:g} (rendering blocks the loop for "
                             f"50-200 ms of wall time per frame), got {self.time_scale:g}")
        return self

    # ------------------------------------------------------------------ derived
    @property
    def initial_rad(self) -> tuple[float, float, float]:
        """Start pose (x m, z m, phi rad)."""
        x, z, phi = self.initial
        return float(x), float(z), math.radians(phi)

    def with_overrides(self, **values) -> "Scenario":
        """A copy with the given fields replaced (None values are skipped); dotted names
        reach sub-sections (``"sensor.noise_deg"``). Raises ScenarioError."""
        data = self.model_dump()
        for key, value in values.items():
            if value is None:
                continue
            *path, last = key.split(".")
            node = data
            for part in path:
                if not isinstance(node.get(part), dict):
                    node[part] = {}
                node = node[part]
            node[last] = value
        return validate_scenario(data, "<command line>")

    def resolved(self) -> dict:
        """Every field (JSON/YAML friendly)."""
        return self.model_dump(mode="json")


def validate_scenario(data, source: str = "<scenario>") -> Scenario:
    """Mapping -> Scenario; raises ScenarioError with one line per problem."""
    return validate(Scenario, data, source, ScenarioError)


def bundled_scenarios() -> list[str]:
    """Names of the bundled scenario files (``room``, ``can-kill-simulator``, ...)."""
    return bundled_names("scenarios")


def load_scenario(path) -> Scenario:
    """A scenario YAML file -> Scenario (``controller_config`` resolved against the file's
    directory); a bare name that is not a file (``room``) names a bundled scenario
    (`firmware_py.data.load_yaml`). Raises ScenarioError (unreadable file, YAML syntax
    with line and column, duplicate or unknown keys, bad values)."""
    return load_yaml(path, validate_scenario, folder="scenarios", error=ScenarioError,
                     resolve=_resolve_paths)


def _resolve_paths(sc: Scenario, directory: Path) -> Scenario:
    if sc.controller_config is not None and not Path(sc.controller_config).is_absolute():
        sc = sc.model_copy(update={
            "controller_config": str((directory / sc.controller_config).resolve())})
    return sc


def pose_error(pose) -> tuple[float, float]:
    """(position error m, heading error deg) of a pose (x m, z m, phi rad) w.r.t. the
    target (the origin, heading 0)."""
    x, z, phi = (float(p) for p in pose)
    return math.hypot(x, z), math.degrees(wrap(phi))


def node_config(sc: Scenario, robot: dict, can: dict, bearing_port: int | None) -> dict:
    """The `hil_sim.can_node` YAML (sections can/robot/node/plant/world/sensor) for a CAN
    scenario; ``robot`` and ``can`` are the controller's sections (same geometry, same
    node ids)."""
    node = {"initial": list(sc.initial_rad), "seed": sc.seed, "time_scale": sc.time_scale,
            "bearing_rate": sc.bearing_rate, "bearing_host": "127.0.0.1",
            "bearing_port": bearing_port, "axis": sc.axis.model_dump()}
    out = {"can": can, "robot": robot, "node": node, "world": sc.world.model_dump(),
           "sensor": sc.sensor.model_dump()}
    if sc.plant is not None:
        out["plant"] = sc.plant.model_dump()
    return out
