"""Closed-loop homing on estimates from noisy bearings with wrong matches (issue 3's third
acceptance item at a few seeds; the room-scale scene of the embedded default), through the
offline simulator (`hil_sim.offline.run`). The full sweeps (4 poses x 10 seeds, 0.2 and
0.5 deg, both scales) are `bench/homing_noise.py`; figures in docs/estimation.md.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.control import ControllerConfig
from firmware_py.core.tensor import EstimationConfig
from hil_sim.config import PAPER_SCENE, ROOM_SCENE, SensorConfig
from hil_sim.offline import PAPER_POSES, SimulationConfig, run

#: config/default.yaml's controller section (docs/control.md, "Room scale").
ROOM = dict(tau=12.0, metric_normaliser=1.5, bootstrap_speed=0.05, bootstrap_max_duration=25.0,
            k_w=1.0)
NOISY = SensorConfig(noise_deg=0.2, outlier_ratio=0.2)


def room_sim(duration_s=80.0, reference_frames=10):
    return SimulationConfig(tensor="bearings", rate_hz=10.0, duration_s=duration_s,
                            world=ROOM_SCENE.model_copy(update={"landmarks": 60}),
                            sensor=NOISY, reference_frames=reference_frames)


def rad(p):
    return (p[0], p[1], math.radians(p[2]))


@pytest.mark.parametrize("pose,seed", [((-0.55, -1.35, -35.0), 0), ((0.8, -1.1, 25.0), 1)])
def test_room_scale_homes_within_3_cm(pose, seed):
    """60 landmarks 1.5-6 m, 0.2 deg, 20 % wrong matches, 10 Hz, phi1 estimated."""
    r = run(rad(pose), ControllerConfig(**ROOM), room_sim(), seed=seed, record=False)
    assert r.done and r.position_error_m <= 0.03 and r.heading_error_deg <= 1.0, r.to_dict()
    assert r.invalid_cycles == 0


def test_paper_scale_homes_within_10_cm():
    """Issue 3: aligned, 100 landmarks 10-30 m, 0.2 deg, 20 % wrong matches, 20 Hz."""
    sim = SimulationConfig(tensor="bearings", rate_hz=20.0, duration_s=250.0,
                           world=PAPER_SCENE, sensor=NOISY)
    r = run(rad(PAPER_POSES[0]), ControllerConfig(), sim, seed=0, record=False)
    assert r.done and r.position_error_m <= 0.10 and r.heading_error_deg <= 1.0, r.to_dict()


def test_resection_is_what_makes_the_room_scale_work():
    """The same run on the raw per-frame tensor estimates (resection off) ends far worse:
    the tensor is not determined by the bearings near the target. One frame per reference
    view, as the paper takes them (with 10 the raw estimates end 2.2 cm off here)."""
    sim = room_sim(reference_frames=1)
    on = run(rad((0.8, -1.1, 25.0)), ControllerConfig(**ROOM), sim, seed=2, record=False)
    off = run(rad((0.8, -1.1, 25.0)), ControllerConfig(**ROOM), sim, seed=2,
              record=False, estimation=EstimationConfig(resection=False))
    assert on.success and on.position_error_m <= 0.03
    # without resection: outside the 3 cm goal (6.5 cm here), many times the error
    assert off.position_error_m > 0.03 and off.position_error_m > 3 * on.position_error_m


def test_bootstrap_lasts_until_the_estimator_has_a_baseline():
    """The estimator withholds trust until the start parallax is about 10x the noise; the
    bootstrap drives until then (a few cm would give phi1 tens of degrees off)."""
    r = run(rad((-0.55, -1.35, -35.0)), ControllerConfig(**ROOM), room_sim(duration_s=12.0),
            seed=0)
    tr = r.trace
    boot = np.array([p == "bootstrap" for p in tr.phase])
    end = int(np.argmin(boot))                      # first step after the bootstrap
    assert end > 0 and not tr.trustworthy[:end].any() and tr.trustworthy[end]
    baseline = math.hypot(*(tr.pose[end, :2] - tr.pose[0, :2]))
    assert 0.03 < baseline < 0.5, baseline          # m, at 1.45 m from the target
