"""The estimation floor of a campaign run: the Cramér-Rao bound of its final position
(`firmware_py.core.crb.position_bound`) for the run's landmark world, start pose and sensor.

The landmarks bounded are those of the run's world (`hil_sim.offline.landmark_world`, the
same draw as the run) within the sensor's range of both the start pose and the target
(the views 1 and 3 that triangulate them). The bound is taken at the target, in the limit
of many frames of the current view (`crb.floor_covariance`: the robot ends where many
current frames agree with views 1 and 3, whose noise stays). Views 1 and 3 are each the
average of `reference_frames` frames (`views.average_frames`), so they carry that many
frames' information, of which they keep (1 - dropout_ratio) in expectation, times
(1 - outlier_ratio) when the reference views have wrong matches too (`reference_outliers`)."""

from __future__ import annotations

import math

import numpy as np

from firmware_py.core.crb import position_bound
from hil_sim.offline import SimulationConfig, landmark_world
from hil_sim.sensor import BearingSensor


def final_position_bound(sim: SimulationConfig, initial_pose, seed: int) -> float | None:
    """sqrt(var x + var z) of the final position's Cramér-Rao bound, m (None: metric
    tensor, no noise, or fewer than 3 landmarks seen from both the start and the target)."""
    sensor_cfg = sim.sensor
    if sim.tensor != "bearings" or not sensor_cfg.noise_deg > 0.0:
        return None
    world = landmark_world(seed, sim.world, initial_pose)
    ranges = BearingSensor(world, sensor_cfg, np.random.default_rng(0))   # visibility only
    seen = ranges.visible(initial_pose) & ranges.visible((0.0, 0.0, 0.0))
    if np.count_nonzero(seen) < 3:
        return None
    keep = 1.0 - sensor_cfg.dropout_ratio
    right = 1.0 - sensor_cfg.outlier_ratio
    reference = sim.reference_frames * keep * (right if sim.reference_outliers else 1.0)
    bound = position_bound(initial_pose, world.points[seen], math.radians(sensor_cfg.noise_deg),
                           weights=(reference, keep * right, reference), frames=None)
    return bound if math.isfinite(bound) else None
