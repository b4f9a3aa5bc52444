"""The simulator's configuration sections (pydantic only: reading a configuration loads
no simulator code and no OpenCV). Units: m, s, rad, deg where named.

* `WorldConfig` (+ the presets `PAPER_SCENE`, `ROOM_SCENE`): `hil_sim.world.LandmarkWorld`;
* `SensorConfig`: `hil_sim.sensor.BearingSensor`;
* `PlantConfig`: `hil_sim.plant.Unicycle`;
* `HomeConfig`: where the simulated vehicle's local frame sits on the WGS-84 ellipsoid;
* `RenderConfig`, `SceneConfig`: the rendered camera (`hil_sim.render`).
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import AfterValidator, BaseModel, Field, model_validator

from firmware_py.core.schema import STRICT
from firmware_py.data import preset

#: A start position nearer the target than this (m) is the target itself.
START_CLEARANCE_M = 1e-3


def check_start_pose(pose: tuple[float, float, float]) -> tuple[float, float, float]:
    """A start pose (x m, z m, phi deg): finite and away from the target (the origin);
    raises ValueError."""
    if not all(math.isfinite(p) for p in pose):
        raise ValueError("must be finite (x m, z m, phi deg)")
    if math.hypot(pose[0], pose[1]) < START_CLEARANCE_M:
        raise ValueError("the start position coincides with the target (the origin)")
    return pose


#: A simulated start pose (x m, z m, phi deg), checked by `check_start_pose`.
StartPose = Annotated[tuple[float, float, float], AfterValidator(check_start_pose)]


class WorldConfig(BaseModel):
    """How to draw a random landmark world.

    landmarks:  number of points.
    min_radius, max_radius: annulus around the target (the origin), m.
    clearance:  minimum distance of a landmark from the robot's path, m.
    """

    model_config = STRICT

    landmarks: int = Field(default=100, ge=1, le=100_000)
    min_radius: float = Field(default=10.0, ge=0.0)
    max_radius: float = Field(default=30.0, gt=0.0)
    clearance: float = Field(default=1.0, ge=0.0)

    @model_validator(mode="after")
    def _radii(self) -> "WorldConfig":
        if self.max_radius <= self.min_radius:
            raise ValueError(f"max_radius ({self.max_radius}) must exceed min_radius "
                             f"({self.min_radius})")
        return self


def _preset_scene(name: str) -> WorldConfig:
    return WorldConfig.model_validate(preset(name)["transport"]["world"])


#: The paper's scene scale (section V, poses 10-19 m from the target): preset "paper".
PAPER_SCENE = _preset_scene("paper")


#: A room, the scale of the later real-robot experiment (start ~1.5 m from the target):
#: preset "room".
ROOM_SCENE = _preset_scene("room")


class SensorConfig(BaseModel):
    """Bearing-sensor imperfections.

    noise_deg:      standard deviation of the Gaussian bearing noise, degrees.
    outlier_ratio:  probability that a reported feature is a wrong match, [0, 1).
    dropout_ratio:  probability that a visible feature is missing from a frame, [0, 1).
    max_range:      landmarks beyond this distance are not seen, m (None: unlimited).
    min_range:      landmarks nearer than this are not seen, m.
    """

    model_config = STRICT

    noise_deg: float = Field(default=0.0, ge=0.0, le=180.0)
    outlier_ratio: float = Field(default=0.0, ge=0.0, lt=1.0)
    dropout_ratio: float = Field(default=0.0, ge=0.0, lt=1.0)
    max_range: float | None = Field(default=None, gt=0.0)
    min_range: float = Field(default=0.0, ge=0.0)


class PlantConfig(BaseModel):
    """Limits of the simulated base (None: unlimited). Names follow ros2_control's
    diff_drive_controller (linear.x.max_velocity, angular.z.max_acceleration...).

    max_velocity:             |v| limit, m/s.
    max_angular_velocity:     |w| limit, rad/s.
    max_acceleration:         |dv/dt| limit, m/s^2 (applied per step, zero-order hold).
    max_angular_acceleration: |dw/dt| limit, rad/s^2.
    """

    model_config = STRICT

    max_velocity: float | None = Field(default=None, gt=0.0)
    max_angular_velocity: float | None = Field(default=None, gt=0.0)
    max_acceleration: float | None = Field(default=None, gt=0.0)
    max_angular_acceleration: float | None = Field(default=None, gt=0.0)


class HomeConfig(BaseModel):
    """Home of the simulated vehicle: the WGS-84 point at the local origin (the target).

    latitude, longitude: deg (WGS-84); default ArduPilot SITL's home (CMAC, Canberra).
    altitude:            m above mean sea level (taken as the ellipsoid height).
    """

    model_config = STRICT

    latitude: float = Field(default=-35.363261, ge=-90.0, le=90.0)
    longitude: float = Field(default=149.165230, ge=-180.0, le=180.0)
    altitude: float = Field(default=584.0, ge=-500.0, le=9000.0)


class RenderConfig(BaseModel):
    """Rendered-camera parameters (YAML section ``render``).

    camera_height:  height of the camera centre above the floor, m.
    elevation_min, elevation_max: elevation range mapped on the ring / the rows, rad.
    elevation_outward: omni: elevation grows with the radius (else shrinks).
    azimuth_samples: size of the azimuth table cast per render (angular step 2 pi / n).
    texture_resolution: texels per metre of object surface.
    floor_level, sky_level, outside_level: grey levels (0..255) of floor, sky, unused.
    noise_std:      Gaussian pixel noise, grey levels.
    blur_sigma:     Gaussian blur, px (0: none).
    exposure_gain:  (min, max) range of a random multiplicative exposure per frame.
    exposure_offset: (min, max) range of a random additive offset, grey levels.
    frame_rate_hz:  frames per second of the rendered camera (`RenderedCamera`), on the
                    loop's clock. Render + front end take about 40 ms per 640x480 frame
                    on this machine, so real-time HIL runs want <= 10 Hz.
    """

    model_config = STRICT

    camera_height: float = Field(0.4, gt=0.0, le=10.0)
    elevation_min: float = Field(math.radians(-20.0), gt=-math.pi / 2, lt=math.pi / 2)
    elevation_max: float = Field(math.radians(45.0), gt=-math.pi / 2, lt=math.pi / 2)
    elevation_outward: bool = True
    azimuth_samples: int = Field(16384, ge=360, le=1 << 20)
    texture_resolution: float = Field(120.0, gt=1.0, le=2000.0)
    floor_level: int = Field(70, ge=0, le=255)
    sky_level: int = Field(200, ge=0, le=255)
    outside_level: int = Field(0, ge=0, le=255)
    noise_std: float = Field(2.0, ge=0.0, le=100.0)
    blur_sigma: float = Field(0.6, ge=0.0, le=20.0)
    exposure_gain: tuple[float, float] = (0.85, 1.15)
    exposure_offset: tuple[float, float] = (-10.0, 10.0)
    frame_rate_hz: float = Field(10.0, gt=0.0, le=1000.0)


class SceneConfig(BaseModel):
    """The rendered world (YAML section ``scene``): a `TexturedWorld.room`.

    seed:       seeds the post positions and all textures.
    half_size:  half side of the square room of 4 textured walls, m.
    posts:      number of textured posts; min_radius..max_radius: their distance from the
                target (the origin), m. height: of walls and posts, m.
    """

    model_config = STRICT

    seed: int = Field(1, ge=0)
    half_size: float = Field(6.0, gt=1.0, le=100.0)
    posts: int = Field(10, ge=0, le=500)
    min_radius: float = Field(2.5, gt=0.0)
    max_radius: float = Field(5.0, gt=0.0)
    height: float = Field(2.5, gt=0.0, le=50.0)
