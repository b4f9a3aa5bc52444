"""Closed-loop homing on estimates from noisy bearings with wrong matches (issue 3's third
acceptance item at a few seeds), through the firmware loop on the simulator
(`closed_loop.simulate`) at both scale presets. The full sweeps (4 poses x 10 seeds, 0.2 and
0.5 deg, both scales) are `bench/homing_noise.py`; figures in docs/estimation.md.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.app.closed_loop import SimulationConfig, simulate
from firmware_py.app.config import validate_config
from hil_sim.offline import PAPER_POSES

NOISY = {"noise_deg": 0.2, "outlier_ratio": 0.2}


def room(pose, seed, reference_frames=10, estimation=None, rate_hz=10.0):
    """The room preset, 60 landmarks, 0.2 deg, 20 % wrong matches, 10 Hz."""
    return validate_config({
        "preset": "room", "estimation": estimation or {},
        "loop": {"rate_hz": rate_hz, "initial_frames": reference_frames},
        "transport": {"kind": "sim", "initial_pose": list(pose), "seed": seed,
                      "world": {"landmarks": 60}, "sensor": NOISY, "frame_rate_hz": rate_hz,
                      "target_frames": reference_frames},
        "logging": {"record": False}})


@pytest.mark.parametrize("pose,seed", [((-0.55, -1.35, -35.0), 0), ((0.8, -1.1, 25.0), 1)])
def test_room_scale_homes_within_3_cm(pose, seed):
    """60 landmarks 1.5-6 m, 0.2 deg, 20 % wrong matches, 10 Hz, phi1 estimated."""
    r = simulate(room(pose, seed), SimulationConfig(duration_s=80.0))
    assert r.done and r.position_error_m <= 0.03 and r.heading_error_deg <= 1.0, r.to_dict()
    assert r.invalid_cycles == 0


def test_paper_scale_homes_within_10_cm():
    """Issue 3: aligned, 100 landmarks 10-30 m, 0.2 deg, 20 % wrong matches, 20 Hz."""
    cfg = validate_config({"preset": "paper", "logging": {"record": False},
                           "transport": {"kind": "sim", "initial_pose": list(PAPER_POSES[0]),
                                         "sensor": NOISY}})
    r = simulate(cfg, SimulationConfig(duration_s=250.0))
    assert r.done and r.position_error_m <= 0.10 and r.heading_error_deg <= 1.0, r.to_dict()


def test_resection_is_what_makes_the_room_scale_work():
    """The same run on the raw per-frame tensor estimates (resection off) ends far worse:
    the tensor is not determined by the bearings near the target. One frame per reference
    view, as the paper takes them."""
    sim = SimulationConfig(duration_s=80.0, success_position_m=0.03)
    on = simulate(room((0.8, -1.1, 25.0), 2, reference_frames=1), sim)
    off = simulate(room((0.8, -1.1, 25.0), 2, reference_frames=1,
                        estimation={"resection": False}), sim)
    assert on.success and on.position_error_m <= 0.03
    # without resection: outside the 3 cm goal, many times the error
    assert off.position_error_m > 0.03 and off.position_error_m > 3 * on.position_error_m


def test_bootstrap_lasts_until_the_estimator_has_a_baseline():
    """The estimator withholds trust until the start parallax is about 10x the noise; the
    bootstrap drives until then (a few cm would give phi1 tens of degrees off)."""
    r = simulate(room((-0.55, -1.35, -35.0), 0), SimulationConfig(duration_s=12.0), trace=True)
    tr = r.trace
    boot = np.array([p == "bootstrap" for p in tr.phase])
    start = int(np.argmax(boot))                    # first bootstrap cycle
    end = start + int(np.argmin(boot[start:]))      # first cycle after the bootstrap
    assert end > start and not tr.trustworthy[start:end].any() and tr.trustworthy[end]
    baseline = math.hypot(*(tr.pose[end, :2] - tr.pose[start, :2]))
    assert 0.03 < baseline < 0.5, baseline          # m, at 1.45 m from the target
