"""Pieces of the offline simulation that are not the loop: the landmark world of a seeded
run, the paper's initial poses and deterministic spread poses.

The closed loop itself is the firmware loop on the sim transport
(`firmware_py.app.closed_loop`); this module only says which world a seed draws
(`landmark_world`, shared by the sim transport and the campaigns' estimation floor) and
where runs start (`PAPER_POSES`, `spread_poses`). Poses are (x m, z m, phi), the target at
the origin with heading 0.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_py.core.angles import wrap
from hil_sim.config import WorldConfig
from hil_sim.world import LandmarkWorld

#: The paper's four initial poses (section V, Table I): x m, z m, phi deg.
PAPER_POSES: tuple[tuple[float, float, float], ...] = (
    (-8.0, -12.0, -33.69), (-4.0, -14.0, -24.0), (0.0, -10.0, 0.0), (2.0, -19.0, -5.0))


def landmark_world(seed, config: WorldConfig, initial_pose) -> LandmarkWorld:
    """The landmark world of a simulated run for its seed (an int: the first of its three
    `SeedSequence` children, world, sensor and estimator; or that world stream itself)
    and its start pose (x m, z m, ...): no landmark near the straight path to the
    target."""
    if not isinstance(seed, np.random.SeedSequence):
        seed = np.random.SeedSequence(int(seed)).spawn(3)[0]
    return LandmarkWorld.random(np.random.default_rng(seed), config,
                                path=[tuple(initial_pose[:2]), (0.0, 0.0)])


def spread_poses(n: int = 20, d_min: float = 3.0, d_max: float = 25.0
                 ) -> list[tuple[float, float, float]]:
    """n deterministic initial poses (x m, z m, phi deg) spread over distances d_min..d_max
    from the target, the target at every bearing: distances evenly spaced, positions at
    golden-angle steps around the target, and the target's bearing in the initial view
    (hence the heading) stepping through (-180, 180) in an order unrelated to the distance."""
    out = []
    golden = math.pi * (3.0 - math.sqrt(5.0))
    for i in range(n):
        d = d_min + (d_max - d_min) * i / max(n - 1, 1)
        a = i * golden
        x, z = d * math.sin(a), -d * math.cos(a)
        beta = -math.pi + 2.0 * math.pi * (((7 * i) % n) + 0.5) / n   # target bearing, rad
        phi = wrap(math.atan2(x, -z) + beta)   # bearing theta = phi - direction to target
        out.append((round(x, 3), round(z, 3), round(math.degrees(phi), 2)))
    return out
