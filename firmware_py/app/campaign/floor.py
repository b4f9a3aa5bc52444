"""The estimation floor of a campaign run: the Cramér-Rao bound of its final position
(`firmware_py.core.crb.position_bound`) for the run's landmark world, start pose and sensor.

The landmarks bounded are those of the run's world (`hil_sim.offline.landmark_world`, the
same draw as the sim transport's) within the sensor's range of both the start pose and the
target (the views 1 and 3 that triangulate them). The bound is taken at the target, in the
limit of many frames of the current view (`crb.floor_covariance`: the robot ends where many
current frames agree with views 1 and 3, whose noise stays). View 3 is the average of
``transport.target_frames`` still frames, view 1 of ``loop.initial_frames`` frames the loop
collects (`views.average_frames`), so they carry that many frames' information, of which
they keep (1 - dropout_ratio) in expectation; the target view has no wrong matches (the
sim transport measures it without), the initial view's transient ones are averaged out."""

from __future__ import annotations

import math

import numpy as np

from firmware_py.core.crb import position_bound
from hil_sim.offline import landmark_world
from hil_sim.sensor import BearingSensor


def final_position_bound(cfg, initial_pose) -> float | None:
    """sqrt(var x + var z) of the final position's Cramér-Rao bound, m, for a run of the
    sim transport configuration ``cfg`` (`firmware_py.app.config.Tt1dConfig`) from
    ``initial_pose`` (x m, z m, phi rad) (None: metric tensor, no noise, or fewer than 3
    landmarks seen from both the start and the target)."""
    t = cfg.transport
    sensor_cfg = t.sensor
    if t.tensor != "bearings" or not sensor_cfg.noise_deg > 0.0:
        return None
    world = landmark_world(t.seed, t.world, initial_pose)
    ranges = BearingSensor(world, sensor_cfg, np.random.default_rng(0))   # visibility only
    seen = ranges.visible(initial_pose) & ranges.visible((0.0, 0.0, 0.0))
    if np.count_nonzero(seen) < 3:
        return None
    keep = 1.0 - sensor_cfg.dropout_ratio
    right = 1.0 - sensor_cfg.outlier_ratio
    bound = position_bound(initial_pose, world.points[seen], math.radians(sensor_cfg.noise_deg),
                           weights=(cfg.loop.initial_frames * keep, keep * right,
                                    t.target_frames * keep), frames=None)
    return bound if math.isfinite(bound) else None
