"""The vision configuration sections (pydantic only: reading a configuration loads neither
OpenCV nor numpy): `CameraConfig`, section ``camera`` (`camera_model.CameraModel`), and
`FrontendConfig`, section ``vision`` (`firmware_py.vision.frontend`)."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, Field, model_validator

from firmware_py.core.schema import STRICT


class FrontendConfig(BaseModel):
    """Feature front end (YAML section ``vision``).

    detector:        ``orb`` (default), ``akaze`` or ``sift``.
    max_features:    features detected per image.
    orb_levels, orb_scale_factor, fast_threshold: ORB pyramid and FAST threshold.
    max_octave:      features found above this pyramid level are dropped (their position
                     is too coarse for accurate bearings).
    ratio:           Lowe's ratio test (best / second-best distance < ratio).
    mutual:          keep only mutual best matches.
    max_distance:    reject matches with a descriptor distance above this (Hamming bits
                     for binary descriptors, L2 for SIFT; 0: no limit).
    subpixel:        refine keypoint positions with cv2.cornerSubPix (window half-size
                     `subpixel_window` px, at most `subpixel_max_shift` px of movement).
    target_refine:   refine every accepted feature's position against the taught target
                     image: the target image is rotated by the heading change seen in the
                     matches (omni: about the centre; panorama: a column shift) and
                     Lucas-Kanade (window `target_refine_window` px, `target_refine_levels`
                     pyramid levels) aligns the target patch with the current image, from
                     the detected position, after matching the target's exposure to the
                     image's (grey mean and standard deviation in the usable ring).
                     Only frames whose median LK residual (mean absolute grey difference
                     over the window) is <= `target_refine_max_error` are refined (the view
                     still looks like the target's: near it; 0: every frame). A point is
                     refined when its forward-backward error is <= `target_refine_max_fb`
                     px and it moved <= `target_refine_max_shift` px; else it keeps its
                     detected position. Removes the pixel quantisation
                     of FAST / ORB keypoints (docs/vision.md, "Sub-pixel refinement").
    check_initial:   also match the current image against the initial view; with
                     `initial_policy` ``agree`` a feature needs the current<->initial
                     match to agree with both target matches, with ``no_contradiction``
                     (default) it is dropped only when that match points at another id.
    min_features:    fewer detected features -> status ``too_few_features``.
    min_matches:     fewer accepted matches -> status ``too_few_matches``.
    black_level:     mean grey level below this -> ``black_image``.
    min_contrast:    grey standard deviation (in the usable ring) below this -> ``flat_image``.
    lk:              track with pyramidal Lucas-Kanade between full detections.
    lk_window, lk_levels: LK window (px) and pyramid levels.
    lk_redetect_every: full detection at least every this many frames.
    lk_min_tracked:  full detection when fewer tracked features survive.
    lk_max_fb_error: forward-backward tracking error limit, px.
    """

    model_config = STRICT

    detector: Literal["orb", "akaze", "sift"] = "orb"
    max_features: int = Field(1000, ge=10, le=100_000)
    orb_levels: int = Field(2, ge=1, le=16)
    orb_scale_factor: float = Field(1.2, gt=1.0, le=2.0)
    fast_threshold: int = Field(12, ge=1, le=255)
    max_octave: int = Field(1, ge=0, le=16)
    ratio: float = Field(0.8, gt=0.0, le=1.0)
    mutual: bool = True
    max_distance: float = Field(64.0, ge=0.0)
    subpixel: bool = False
    subpixel_window: int = Field(3, ge=1, le=15)
    subpixel_max_shift: float = Field(1.5, gt=0.0)
    target_refine: bool = True
    target_refine_window: int = Field(11, ge=5, le=51)
    target_refine_levels: int = Field(0, ge=0, le=4)
    target_refine_max_fb: float = Field(0.2, gt=0.0)
    target_refine_max_shift: float = Field(2.0, gt=0.0)
    target_refine_max_error: float = Field(5.0, ge=0.0)
    check_initial: bool = True
    initial_policy: Literal["agree", "no_contradiction"] = "no_contradiction"
    min_features: int = Field(20, ge=1)
    min_matches: int = Field(8, ge=1)
    black_level: float = Field(8.0, ge=0.0, le=255.0)
    min_contrast: float = Field(4.0, ge=0.0)
    lk: bool = False
    lk_window: int = Field(15, ge=5, le=101)
    lk_levels: int = Field(3, ge=0, le=8)
    lk_redetect_every: int = Field(10, ge=1)
    lk_min_tracked: int = Field(30, ge=1)
    lk_max_fb_error: float = Field(0.5, gt=0.0)


class CameraConfig(BaseModel):
    """Calibration of the central camera (YAML section ``camera``).

    width, height:   image size, px (frames of another size are rejected).
    mode:            ``omni`` (azimuth about a centre) or ``panorama`` (columns -> azimuth).
    u0, v0:          omni: image centre, px (default: the middle of the image).
    forward_angle:   omni: image angle of the robot's forward axis, rad, clockwise from +u
                     as displayed (default -pi/2: forward is up in the image).
    clockwise:       bearings grow clockwise in the displayed image (omni), or to the right
                     (panorama). True for an image "seen from above".
    r_min, r_max:    omni: usable ring of radii about (u0, v0), px (r_max default: the
                     largest circle inside the image).
    projection:      panorama: ``equirectangular`` or ``cylindrical`` (rows only).
    fov:             panorama: horizontal field of view of the whole width, rad.
    forward_column:  panorama: column of the forward axis, px (default: width / 2).
    row_min, row_max: panorama: usable rows, px.
    """

    model_config = STRICT

    width: int = Field(640, ge=16, le=16384)
    height: int = Field(480, ge=16, le=16384)
    mode: Literal["omni", "panorama"] = "omni"
    u0: float | None = None
    v0: float | None = None
    forward_angle: float = Field(-math.pi / 2, ge=-2 * math.pi, le=2 * math.pi)
    clockwise: bool = True
    r_min: float = Field(50.0, ge=0.0)
    r_max: float | None = Field(None, gt=0.0)
    projection: Literal["equirectangular", "cylindrical"] = "equirectangular"
    fov: float = Field(2 * math.pi, gt=0.0, le=2 * math.pi)
    forward_column: float | None = None
    row_min: float = Field(0.0, ge=0.0)
    row_max: float | None = None

    @model_validator(mode="after")
    def _check(self) -> "CameraConfig":
        if self.mode == "omni":
            u0, v0 = self.centre
            if not (0.0 <= u0 < self.width and 0.0 <= v0 < self.height):
                raise ValueError(f"camera centre ({u0}, {v0}) px lies outside the "
                                 f"{self.width}x{self.height} image")
            if self.ring[1] <= self.r_min:
                raise ValueError(f"camera ring is empty: r_min={self.r_min} px >= "
                                 f"r_max={self.ring[1]} px")
        else:
            lo, hi = self.rows
            if hi <= lo:
                raise ValueError(f"panorama row band is empty: {lo}..{hi} px")
        return self

    @property
    def centre(self) -> tuple[float, float]:
        """(u0, v0), px."""
        u0 = (self.width - 1) / 2.0 if self.u0 is None else float(self.u0)
        v0 = (self.height - 1) / 2.0 if self.v0 is None else float(self.v0)
        return u0, v0

    @property
    def ring(self) -> tuple[float, float]:
        """(r_min, r_max), px."""
        if self.r_max is not None:
            return float(self.r_min), float(self.r_max)
        u0, v0 = self.centre
        r = min(u0, v0, self.width - 1 - u0, self.height - 1 - v0)
        return float(self.r_min), float(r)

    @property
    def rows(self) -> tuple[float, float]:
        """(row_min, row_max), px, of a panorama."""
        hi = self.height - 1.0 if self.row_max is None else float(self.row_max)
        return float(self.row_min), hi
