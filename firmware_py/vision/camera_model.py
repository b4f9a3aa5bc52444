"""Central camera model: image pixel -> bearing (rad), in the project's convention.

Two image kinds (`CameraConfig.mode`):

* ``omni``: an omnidirectional image (catadioptric, or a fisheye looking up or down).
  A feature's bearing is its azimuth about the calibrated centre (u0, v0)::

      alpha = atan2(v - v0, u - u0)                # image angle, clockwise as displayed
      theta = s * (alpha - forward_angle),  s = +1 if clockwise else -1

  ``forward_angle`` is the image angle (rad, clockwise from the +u axis, as displayed)
  at which the robot's forward axis appears; ``clockwise`` says whether the bearing
  grows clockwise in the displayed image. Only the ring ``r_min <= r <= r_max`` (px)
  is used (masks the robot's body and the sky / the lens border).
* ``panorama``: an equirectangular or cylindrical panorama whose columns map linearly
  to azimuth: ``theta = s * (u - forward_column) * fov / width``; only rows
  ``row_min <= v <= row_max`` are used. The projection (rows) does not change bearings.

Bearings follow NOTES §1: theta = atan2(x_c, z_c), from the forward axis toward body +x
(clockwise seen from above), wrapped into (-pi, pi].
"""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np

from firmware_py.core.angles import wrap_array
from firmware_py.vision.config import CameraConfig


class CameraModel:
    """Pixel <-> bearing mapping of a `CameraConfig` (pure, vectorised)."""

    def __init__(self, config: CameraConfig | None = None):
        self.config = config or CameraConfig()
        self._mask: np.ndarray | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), px."""
        return self.config.width, self.config.height

    @property
    def _sign(self) -> float:
        return 1.0 if self.config.clockwise else -1.0

    def bearings(self, uv) -> np.ndarray:
        """Bearings (rad, in (-pi, pi]) of pixel coordinates uv (n, 2) = (u, v)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        c = self.config
        if c.mode == "omni":
            u0, v0 = c.centre
            alpha = np.arctan2(uv[:, 1] - v0, uv[:, 0] - u0)
            return wrap_array(self._sign * (alpha - c.forward_angle))
        return wrap_array(self._sign * (uv[:, 0] - self._forward_column) * c.fov / c.width)

    @property
    def _forward_column(self) -> float:
        c = self.config
        return c.width / 2.0 if c.forward_column is None else float(c.forward_column)

    def image_angle(self, theta) -> np.ndarray:
        """Omni: image angle alpha (rad) of bearing theta (inverse of `bearings`)."""
        return self._sign * np.asarray(theta, dtype=float) + self.config.forward_angle

    def pixel(self, theta, radius) -> np.ndarray:
        """Omni: pixel (n, 2) at bearing theta (rad) and radius (px) about the centre."""
        u0, v0 = self.config.centre
        alpha = self.image_angle(theta)
        radius = np.asarray(radius, dtype=float)
        return np.stack(np.broadcast_arrays(u0 + radius * np.cos(alpha),
                                            v0 + radius * np.sin(alpha)), axis=-1)

    def column(self, theta) -> np.ndarray:
        """Panorama: column (px, float) of bearing theta (rad); columns wrap modulo a full
        turn when fov = 2 pi."""
        c = self.config
        col = self._forward_column + self._sign * wrap_array(theta) * c.width / c.fov
        if math.isclose(c.fov, 2 * math.pi):
            col = np.mod(col, c.width)
        return col

    def usable(self, uv) -> np.ndarray:
        """Boolean mask: pixels (n, 2) inside the usable ring (omni) or row band (panorama)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        c = self.config
        inside = ((uv[:, 0] >= 0) & (uv[:, 0] <= c.width - 1)
                  & (uv[:, 1] >= 0) & (uv[:, 1] <= c.height - 1))
        if c.mode == "omni":
            u0, v0 = c.centre
            r = np.hypot(uv[:, 0] - u0, uv[:, 1] - v0)
            lo, hi = c.ring
            return inside & (r >= lo) & (r <= hi)
        lo, hi = c.rows
        return inside & (uv[:, 1] >= lo) & (uv[:, 1] <= hi)

    def mask(self) -> np.ndarray:
        """uint8 detection mask (255 usable, 0 not), shape (height, width); cached."""
        if self._mask is None:
            w, h = self.size
            vv, uu = np.mgrid[0:h, 0:w]
            m = self.usable(np.stack([uu.ravel(), vv.ravel()], axis=1)).reshape(h, w)
            self._mask = (m * 255).astype(np.uint8)
            self._mask.setflags(write=False)
        return self._mask

    def calibration(self) -> dict:
        """The calibration as a plain dict (all fields resolved), for files and records."""
        d = self.config.model_dump()
        d["u0"], d["v0"] = self.config.centre
        d["r_min"], d["r_max"] = self.config.ring
        d["row_min"], d["row_max"] = self.config.rows
        d["forward_column"] = self._forward_column
        return d

    def fingerprint(self) -> str:
        """Short hash of the resolved calibration; equal calibrations have equal prints."""
        canon = {k: (round(v, 6) if isinstance(v, float) else v)
                 for k, v in sorted(self.calibration().items())}
        return hashlib.sha256(json.dumps(canon, sort_keys=True).encode()).hexdigest()[:16]

    def same_calibration(self, other: dict, tol: float = 1e-6) -> list[str]:
        """Names of the calibration fields that differ from `other` (empty: same)."""
        mine = self.calibration()
        diff = []
        for k in sorted(set(mine) | set(other)):
            a, b = mine.get(k), other.get(k)
            if isinstance(a, (int, float)) and isinstance(b, (int, float)) \
                    and not isinstance(a, bool) and not isinstance(b, bool):
                if not math.isclose(float(a), float(b), rel_tol=0.0, abs_tol=tol):
                    diff.append(k)
            elif a != b:
                diff.append(k)
        return diff
