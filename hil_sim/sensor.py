"""A bearing sensor: an omnidirectional camera that sees the landmarks of a
`LandmarkWorld` and reports their bearings (NOTES §1: theta = atan2(x_c, z_c), rad)
as a `firmware_py.core.frames.BearingFrame` whose ids are the landmark ids.

Imperfections, each drawn from the seeded `Generator` given at construction:
* noise:     zero-mean Gaussian, `noise_deg` standard deviation, on every bearing;
* outliers:  wrong matches: each reported feature, with probability `outlier_ratio`,
             gets the bearing of nothing in particular (uniform in (-pi, pi]) under
             its id;
* dropouts:  each visible feature, with probability `dropout_ratio`, is missing;
* range:     landmarks farther than `max_range` (m) or nearer than `min_range` are unseen.

A still camera (`measure_still`: a burst of frames from one pose, for the reference views)
matches the same features wrongly in every frame of the burst: the wrong matches and their
wrong bearings are drawn once per burst; noise and dropouts are drawn per frame.
"""

from __future__ import annotations

import numpy as np

from firmware_py.core.angles import wrap_array
from firmware_py.core.frames import BearingFrame
from firmware_py.core.tensor import bearings_of_points
from hil_sim.config import SensorConfig
from hil_sim.world import LandmarkWorld


class BearingSensor:
    """Measures the world from a pose: `measure(pose, stamp)` -> `BearingFrame`,
    `measure_still(pose, frames, stamp)` -> a burst of frames of a still camera."""

    def __init__(self, world: LandmarkWorld, config: SensorConfig | None = None,
                 rng: np.random.Generator | None = None):
        if not isinstance(world, LandmarkWorld):
            raise TypeError("world must be a LandmarkWorld")
        self.world = world
        self.config = config or SensorConfig()
        cfg = self.config
        if (cfg.noise_deg > 0 or cfg.outlier_ratio > 0 or cfg.dropout_ratio > 0) and rng is None:
            raise ValueError("a noisy sensor needs a seeded numpy Generator (rng)")
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator")
        self.rng = rng
        self._seq = 0

    def visible(self, pose) -> np.ndarray:
        """Boolean mask of the landmarks within range of pose (x, z, phi)."""
        return self._offsets(pose)[2]

    def _offsets(self, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dx, dz) of every landmark from pose (x, z, ...) (m) and the mask of those in
        range: one pass over the world for the mask and the bearings."""
        dx = self.world.points[:, 0] - float(pose[0])
        dz = self.world.points[:, 1] - float(pose[1])
        d = np.hypot(dx, dz)
        keep = d >= self.config.min_range
        if self.config.max_range is not None:
            keep &= d <= self.config.max_range
        return dx, dz, keep & (d > 0.0)

    def measure(self, pose, stamp: float = 0.0, *, outliers: bool = True) -> BearingFrame:
        """One frame from pose (x m, z m, phi rad) at time `stamp` (s).

        outliers=False skips the wrong matches (noise and dropouts still apply), e.g. for
        reference views that the user checks by hand. Raises ValueError on a bad pose.
        """
        p = _pose(pose)
        cfg = self.config
        dx, dz, keep = self._offsets(p)
        if cfg.dropout_ratio > 0.0:
            keep &= self.rng.random(keep.size) >= cfg.dropout_ratio
        ids = self.world.ids[keep]
        dx, dz = dx[keep], dz[keep]
        s, c = np.sin(float(p[2])), np.cos(float(p[2]))   # as `bearings_of_points`
        theta = self._noisy(np.arctan2(c * dx + s * dz, -s * dx + c * dz))
        if outliers and cfg.outlier_ratio > 0.0:
            wrong = self.rng.random(theta.size) < cfg.outlier_ratio
            theta = np.where(wrong, self.rng.uniform(-np.pi, np.pi, theta.size), theta)
        return self._frame(ids, theta, stamp)

    def measure_still(self, pose, frames: int, stamp: float = 0.0, *,
                      outliers: bool = True) -> list[BearingFrame]:
        """`frames` frames from one pose (x m, z m, phi rad), all stamped `stamp` (s), as a
        still camera sees it: each visible landmark is a wrong match (probability
        `outlier_ratio`, with outliers) in every frame of the burst or in none, with the
        same wrong bearing (uniform in (-pi, pi]) plus each frame's noise; noise and
        dropouts are drawn per frame. frames=1 is `measure` (the same draws).
        Raises ValueError on a bad pose or frames < 1."""
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
            raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
        if frames == 1:
            return [self.measure(pose, stamp, outliers=outliers)]
        p = _pose(pose)
        cfg = self.config
        visible = self.visible(p)
        theta = bearings_of_points(p, self.world.points)     # the burst's, before noise
        if outliers and cfg.outlier_ratio > 0.0:
            wrong = visible & (self.rng.random(visible.size) < cfg.outlier_ratio)
            theta = np.where(wrong, self.rng.uniform(-np.pi, np.pi, visible.size), theta)
        out = []
        for _ in range(int(frames)):
            keep = visible.copy()
            if cfg.dropout_ratio > 0.0:
                keep &= self.rng.random(keep.size) >= cfg.dropout_ratio
            out.append(self._frame(self.world.ids[keep], self._noisy(theta[keep]), stamp))
        return out

    def _frame(self, ids: np.ndarray, theta: np.ndarray, stamp: float) -> BearingFrame:
        """The next frame of the world's own ids (unique int64, a fresh array) and finite
        bearings (rad): the values `BearingFrame.create` would give, without its checks of
        outside data (they cost a fifth of a measurement)."""
        self._seq += 1
        bearings = wrap_array(theta)
        ids.setflags(write=False)
        bearings.setflags(write=False)
        return BearingFrame(ids=ids, bearings=bearings, stamp=float(stamp), seq=self._seq)

    def _noisy(self, theta: np.ndarray) -> np.ndarray:
        """theta (rad) plus this frame's Gaussian noise."""
        if self.config.noise_deg > 0.0:
            return theta + np.deg2rad(self.config.noise_deg) * self.rng.standard_normal(theta.size)
        return theta


def _pose(pose) -> np.ndarray:
    """pose as three finite floats (x m, z m, phi rad); ValueError otherwise."""
    try:
        p = np.asarray(pose, dtype=float).reshape(3)
    except (TypeError, ValueError):
        raise ValueError(f"pose must be three numbers (x, z, phi), got {pose!r}") from None
    if not np.isfinite(p).all():
        raise ValueError(f"pose must be finite, got {pose!r}")
    return p
