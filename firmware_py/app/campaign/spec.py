"""The campaign file (YAML): what to run, validated before anything starts.

A campaign is the product poses x noise_deg x outlier_ratio x landmarks x dropout_ratio x
seeds of closed-loop homing runs (`expand`). ``scale`` picks a preset (`PRESETS`: the
landmark world, controller gains, rate, duration, success tolerances and the default
axes), and every other key overrides it. Units: m, s, Hz, deg where named.

`load_spec` reads a file (or a bundled campaign by name, package data ``campaigns/``) and
raises `SpecError` (a `ConfigError`: one line per problem, each naming its key path).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

from firmware_py.app.campaign.poses import MAX_RUNS, Poses, unique
from firmware_py.app.config import resolved, validate_config
from firmware_py.app.transports import hil_kinds
from firmware_py.core.clock import TimeScale
from firmware_py.core.config import REFERENCE_FRAMES, ControllerConfig, EstimationConfig
from firmware_py.core.schema import STRICT, ConfigError, validate
from firmware_py.data import bundled_names, data_file, load_yaml, preset
from hil_sim.config import (
    WorldConfig,
    check_start_pose,
)
from hil_sim.scenario import RENDERED_MAX_TIME_SCALE

#: The bundled campaign files (package data, ``firmware_py.data``).
CAMPAIGN_DIR = data_file("campaigns")
#: The per-run axes, in the order of the product (after the pose).
AXES = ("noise_deg", "outlier_ratio", "landmarks", "dropout_ratio", "seed")


class SpecError(ConfigError, ValueError):
    """A campaign file that cannot be used; ``problems``: one line per problem."""


@dataclass(frozen=True)
class Preset:
    """What ``scale`` sets: the scale preset's world, controller gains and rate (package
    data ``presets/<scale>.yaml``, the one home of each), and the campaign's own longest
    run (simulated s), success tolerances (m, deg) and default axes."""

    name: str
    duration_s: float
    position_m: float
    heading_deg: float
    noise_deg: tuple[float, ...]
    outlier_ratio: tuple[float, ...]
    landmarks: tuple[int, ...]

    @property
    def world(self) -> WorldConfig:
        return WorldConfig.model_validate(preset(self.name)["transport"]["world"])

    @property
    def controller(self) -> dict:
        """The preset's controller keys (strategy and phi1 mode are the spec's)."""
        gains = dict(preset(self.name).get("controller") or {})
        gains.pop("strategy", None)
        gains.pop("phi1_mode", None)
        return gains

    @property
    def rate_hz(self) -> float:
        return float(preset(self.name)["loop"]["rate_hz"])


#: paper: section V (presets/paper.yaml; 10 cm, 1 deg); room: the embedded default's
#: scale (presets/room.yaml; 3 cm, 1 deg).
PRESETS: dict[str, Preset] = {
    "paper": Preset("paper", 250.0, 0.10, 1.0, (0.2,), (0.2,), (100,)),
    "room": Preset("room", 150.0, 0.03, 1.0, (0.2,), (0.2,), (60,)),
}


# ----------------------------------------------------------------------------- the spec
Noise = Annotated[float, Field(ge=0.0, le=180.0)]
Ratio = Annotated[float, Field(ge=0.0, lt=1.0)]
Count = Annotated[int, Field(ge=1, le=100_000)]


def _axis(item):
    """A per-run axis: a non-empty list of distinct values of ``item``."""
    return Annotated[list[item], Field(min_length=1), AfterValidator(unique)]


NoiseAxis = _axis(Noise)
RatioAxis = _axis(Ratio)
CountAxis = _axis(Count)
SeedAxis = _axis(Annotated[int, Field(ge=0, le=2**63 - 1)])


class Success(BaseModel):
    """A run succeeds when the controller reports done and |x|, |z| <= position_m (m) and
    |phi| <= heading_deg (deg), as in `tt1d simulate`."""

    model_config = STRICT

    position_m: float = Field(gt=0.0, le=100.0)
    heading_deg: float = Field(gt=0.0, le=180.0)


class HilSettings(BaseModel):
    """``transport: hil``: each run is a `tt1d hil` run (two processes, real time).

    link:        the transport of the runs, a kind the HIL simulator plays
                 (`firmware_py.app.transports.hil_kinds`: ``can``, the ODrive CANSimple
                 node on socketcand, or ``mavlink``, the Rover).
    time_scale:  simulated seconds per wall second (both processes).
    camera:      ``bearings`` (the simulator's bearing sensor) or ``rendered`` (images of
                 the scenario's scene at the true pose, `tt1d hil --camera rendered`;
                 time_scale <= 2; the sensor axes then do not reach the controller).
    """

    model_config = STRICT

    link: Literal[hil_kinds()] = "can"
    time_scale: TimeScale = 3.0
    camera: Literal["bearings", "rendered"] = "bearings"

    @model_validator(mode="after")
    def _rendered_time_scale(self) -> "HilSettings":
        if self.camera == "rendered" and self.time_scale > RENDERED_MAX_TIME_SCALE:
            raise ValueError(f"camera: rendered runs at time_scale <= "
                             f"{RENDERED_MAX_TIME_SCALE:g}, got {self.time_scale:g}")
        return self


class CampaignSpec(BaseModel):
    """A campaign (see the module docstring and docs/campaigns.md).

    name:        label (results, summary, figures).
    scale:       ``paper`` | ``room``: the preset (`PRESETS`).
    strategy, phi1: the controller's strategy and phi1 mode (`ControllerConfig`).
    tensor:      ``bearings`` (estimated from the sensor) or ``metric`` (ground truth).
    rate_hz:     control and sensing rate, Hz; duration_s: longest run, simulated s.
    poses:       `Poses`; noise_deg, outlier_ratio, landmarks, dropout_ratio: the axes.
    seeds:       a list, or an integer N meaning 0..N-1 (resolved to the list), or
                 ``per_pose``: one seed per start pose, its index (a new world, noise and
                 wrong matches for every pose; a list crosses every pose with every seed).
    success:     tolerances (`Success`).
    reference_frames: still frames averaged into the target and the initial view
                 (``transport.target_frames``, ``loop.initial_frames``; 1: the paper's one).
    timeout_s:   wall-time limit of one run, s (then it is a failed run).
    controller:  controller keys over the preset's (not strategy / phi1_mode);
    estimation:  `EstimationConfig`.
    transport:   ``offline`` (the firmware loop on the in-process simulator, virtual
                 time, deterministic: `closed_loop`) or ``hil`` (`hil`).
    """

    model_config = STRICT

    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.\-]+$")
    scale: Literal["paper", "room"]
    strategy: Literal["aligned", "paper"] = "aligned"
    tensor: Literal["bearings", "metric"] = "bearings"
    phi1: Literal["known", "zero", "estimated"] = "estimated"
    rate_hz: float = Field(gt=0.0, le=1000.0)
    duration_s: float = Field(gt=0.0, le=100_000.0)
    poses: Poses
    noise_deg: NoiseAxis
    outlier_ratio: RatioAxis
    landmarks: CountAxis
    dropout_ratio: RatioAxis = [0.0]
    seeds: SeedAxis | Literal["per_pose"] = [0]
    success: Success
    reference_frames: int = Field(default=REFERENCE_FRAMES, ge=1, le=1000)
    timeout_s: float = Field(default=600.0, gt=0.0, le=86_400.0)
    controller: ControllerConfig
    estimation: EstimationConfig = EstimationConfig()
    transport: Literal["offline", "hil"] = "offline"
    hil: HilSettings = HilSettings()

    @model_validator(mode="before")
    @classmethod
    def _fill_preset(cls, data):
        """The preset of ``scale`` under the file's keys (controller: key by key); a
        single number for an axis is a list of one."""
        if not isinstance(data, dict):
            return data
        scale = data.get("scale")
        p = PRESETS.get(scale, PRESETS["paper"]) if isinstance(scale, str) else PRESETS["paper"]
        out = {"rate_hz": p.rate_hz, "duration_s": p.duration_s,
               "noise_deg": list(p.noise_deg), "outlier_ratio": list(p.outlier_ratio),
               "landmarks": list(p.landmarks),
               "success": {"position_m": p.position_m, "heading_deg": p.heading_deg},
               **data}
        if isinstance(data.get("controller", {}), dict):
            out["controller"] = {**p.controller, **data.get("controller", {})}
        for axis in ("noise_deg", "outlier_ratio", "landmarks", "dropout_ratio"):
            if isinstance(out.get(axis), (int, float)) and not isinstance(out[axis], bool):
                out[axis] = [out[axis]]
        return out

    @field_validator("controller", mode="before")
    @classmethod
    def _no_top_level_keys(cls, value):
        if isinstance(value, dict):
            for key, top in (("strategy", "strategy"), ("phi1_mode", "phi1")):
                if key in value:
                    raise ValueError(f"{key} is set with the top-level key {top!r}")
        return value

    @field_validator("seeds", mode="before")
    @classmethod
    def _seed_count(cls, value):
        if isinstance(value, str) and value != "per_pose":
            raise ValueError("give a list of seeds, an integer N or 'per_pose'")
        if isinstance(value, int) and not isinstance(value, bool):
            if not 1 <= value <= MAX_RUNS:
                raise ValueError(f"an integer N means the seeds 0..N-1: 1 <= N <= {MAX_RUNS}")
            return list(range(value))
        return value

    @field_validator("seeds")
    @classmethod
    def _run_count(cls, seeds, info: ValidationInfo):
        d = info.data
        if all(k in d for k in ("poses", *AXES[:-1])):
            n = (1 if seeds == "per_pose" else len(seeds)) * math.prod(
                len(d[k]) for k in AXES[:-1])
            n *= d["poses"].count()
            if n > MAX_RUNS:
                raise ValueError(f"the campaign has {n} runs; at most {MAX_RUNS}")
        return seeds

    @field_validator("transport")
    @classmethod
    def _hil_scene(cls, transport, info: ValidationInfo):
        d = info.data
        if transport == "hil":
            if d.get("scale") == "paper":
                raise ValueError("hil runs at scale room (the HIL bases and controller "
                                 "configurations are room scale)")
            if d.get("tensor") == "metric":
                raise ValueError("hil estimates the tensor from bearings (tensor: bearings)")
            if d.get("phi1") == "known":
                raise ValueError("hil: the controller cannot know phi1 (phi1: estimated or "
                                 "zero)")
        return transport

    # ------------------------------------------------------------------ derived
    def resolved(self) -> dict:
        """Every key, the preset filled in (JSON friendly)."""
        return self.model_dump(mode="json")

    def fingerprint(self) -> str:
        """sha256 of the resolved spec: equal for files that mean the same campaign."""
        return _digest(self.resolved())

    def settings(self) -> dict:
        """What every run shares (JSON friendly): transport (how a run executes), config
        (the whole tt1d configuration of a run, resolved: the scale preset, the spec's
        controller, estimation, rate and reference frames, the sim transport; the per-run
        axes are laid on it, `execute.run_config`), simulation (duration and success
        tolerances, `closed_loop.SimulationConfig`), wall-time limit, HIL settings."""
        controller = {**self.controller.model_dump(mode="json"),
                      "strategy": self.strategy, "phi1_mode": self.phi1}
        config = validate_config({
            "preset": self.scale, "controller": controller,
            "estimation": self.estimation.model_dump(mode="json"),
            "loop": {"rate_hz": self.rate_hz, "initial_frames": self.reference_frames},
            "transport": {"kind": "sim", "tensor": self.tensor, "frame_rate_hz": self.rate_hz,
                          "target_frames": self.reference_frames},
            "logging": {"record": False}}, f"<campaign {self.name}>")
        simulation = {"duration_s": self.duration_s,
                      "success_position_m": self.success.position_m,
                      "success_heading_deg": self.success.heading_deg}
        out = {"transport": self.transport, "config": resolved(config),
               "simulation": simulation, "timeout_s": self.timeout_s}
        if self.transport == "hil":
            out["hil"] = self.hil.model_dump(mode="json")
        return out


def _digest(data) -> str:
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# ----------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class RunParams:
    """One run's axes: start pose (x0, z0 m, phi0_deg deg), bearing noise (deg), wrong-match
    ratio, landmark count, dropout ratio, seed."""

    x0: float
    z0: float
    phi0_deg: float
    noise_deg: float
    outlier_ratio: float
    landmarks: int
    dropout_ratio: float
    seed: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def key(self, settings: dict) -> str:
        """16 hex digits naming this run with these settings (its result file)."""
        return _digest({"settings": settings, "run": self.as_dict()})[:16]

    @property
    def group(self) -> tuple[float, float, int, float]:
        """(noise_deg, outlier_ratio, landmarks, dropout_ratio)."""
        return self.noise_deg, self.outlier_ratio, self.landmarks, self.dropout_ratio


def expand(spec: CampaignSpec) -> list[RunParams]:
    """Every run of the campaign: poses x noise x outliers x landmarks x dropout x seeds
    (``per_pose``: the i-th pose with seed i)."""
    poses = spec.poses.expand()
    for p in poses:
        check_start_pose(p)
    per_pose = spec.seeds == "per_pose"
    return [RunParams(float(x), float(z), float(phi), float(n), float(o), int(m), float(d),
                      int(s))
            for i, (x, z, phi) in enumerate(poses)
            for n, o, m, d, s in itertools.product(
                spec.noise_deg, spec.outlier_ratio, spec.landmarks, spec.dropout_ratio,
                [i] if per_pose else spec.seeds)]


# ----------------------------------------------------------------------------- files
def bundled_campaigns() -> list[str]:
    """Names of the bundled campaign files (``paper-catchment``, ...)."""
    return bundled_names("campaigns")


def validate_spec(data, source: str = "<campaign>") -> CampaignSpec:
    """Mapping -> CampaignSpec; raises SpecError with one line per problem."""
    return validate(CampaignSpec, data, source, SpecError)


def load_spec(path) -> CampaignSpec:
    """A campaign YAML file -> CampaignSpec; a bare name that is not a file names a bundled
    campaign (`firmware_py.data.load_yaml`). Raises SpecError (unreadable file, YAML
    syntax with line and column, duplicate or unknown keys, bad values)."""
    return load_yaml(path, validate_spec, folder="campaigns", error=SpecError)
