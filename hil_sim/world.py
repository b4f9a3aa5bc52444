"""A landmark world: 2-D scene points (X, Z) in metres, in the world frame of NOTES §1
(the target pose is the origin, heading 0), each with an integer id.

Worlds are built from an explicit array or drawn from a seeded numpy `Generator`:
`LandmarkWorld.random` samples uniformly (by area) in an annulus around a centre and
rejects points closer than `clearance` to the robot's path (a polyline, e.g. the
initial position -> the target), so that no landmark sits on the road.
Presets: `paper_scene` (annulus 10-30 m, the scale of the paper's section V) and
`room_scene` (1.5-6 m, the scale of the later real-robot experiment).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil_sim.config import WorldConfig


def distance_to_polyline(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance (m) of each point (n, 2) to a polyline of vertices (m, 2) (m >= 1)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    path = np.asarray(path, dtype=float).reshape(-1, 2)
    if path.shape[0] == 1:
        return np.linalg.norm(pts - path[0], axis=1)
    best = np.full(pts.shape[0], np.inf)
    for a, b in zip(path[:-1], path[1:], strict=True):
        ab = b - a
        den = float(ab @ ab)
        s = np.zeros(pts.shape[0]) if den == 0.0 else np.clip((pts - a) @ ab / den, 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(pts - (a + s[:, None] * ab), axis=1))
    return best


@dataclass(frozen=True)
class LandmarkWorld:
    """Scene points `points` (n, 2) = (X, Z) in m with unique int64 `ids`."""

    points: np.ndarray
    ids: np.ndarray

    def __post_init__(self):
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] == 0:
            raise ValueError(f"landmark points must have shape (n, 2) with n >= 1, "
                             f"got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("landmark points must be finite")
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        if ids.size != pts.shape[0]:
            raise ValueError(f"{ids.size} ids for {pts.shape[0]} landmarks")
        if np.unique(ids).size != ids.size:
            raise ValueError("landmark ids must be unique")
        pts = pts.copy()
        pts.setflags(write=False)
        ids.setflags(write=False)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "ids", ids)

    def __len__(self) -> int:
        return int(self.ids.size)

    @staticmethod
    def from_points(points, ids=None) -> "LandmarkWorld":
        """World from explicit points (n, 2); ids default to 0..n-1."""
        pts = np.asarray(points, dtype=float)
        n = pts.shape[0] if pts.ndim == 2 else 0
        return LandmarkWorld(pts, np.arange(n) if ids is None else ids)

    @staticmethod
    def random(rng: np.random.Generator, config: WorldConfig | None = None, *,
               path=None, center=(0.0, 0.0), max_tries: int = 100) -> "LandmarkWorld":
        """Draw `config.landmarks` points uniformly (by area) in the annulus
        [min_radius, max_radius] around `center`, rejecting any closer than
        `config.clearance` to `path` (vertices (m, 2), m; default: the target only).

        Raises ValueError when the annulus minus the keep-out zone is too small to hold
        the points after `max_tries` rounds of rejection.
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator (seeded by the caller)")
        cfg = config or WorldConfig()
        path = np.zeros((1, 2)) if path is None else np.asarray(path, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(path)):
            raise ValueError("path must be finite")
        c = np.asarray(center, dtype=float).reshape(2)
        out = np.zeros((0, 2))
        need = cfg.landmarks
        for _ in range(max_tries):
            m = 2 * (need - out.shape[0]) + 8
            r = np.sqrt(rng.uniform(cfg.min_radius ** 2, cfg.max_radius ** 2, m))
            a = rng.uniform(-np.pi, np.pi, m)
            cand = c + np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
            if cfg.clearance > 0.0:
                cand = cand[distance_to_polyline(cand, path) >= cfg.clearance]
            out = np.concatenate([out, cand])[:need]
            if out.shape[0] == need:
                return LandmarkWorld.from_points(out)
        raise ValueError(f"could not place {need} landmarks {cfg.clearance} m away from the "
                         f"path in the annulus {cfg.min_radius}-{cfg.max_radius} m")
