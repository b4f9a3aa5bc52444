"""The final approach (firmware_py/core/final_approach.py): measure, turn, drive.

A unicycle (hil_sim.plant) fed with noisy measurements of the target's position in its
camera frame (tx, tz, in units of the initial distance) and of its heading, as the
resection estimator gives them near the target (about 1 cm per axis at 20 m)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.control import ControllerConfig, HomingController
from firmware_py.core.final_approach import FinalApproach
from hil_sim.config import PlantConfig
from hil_sim.plant import Unicycle

D0 = 20.0        # initial distance, m: the normalised unit
DT = 0.05        # 20 Hz, s
SIGMA = 0.01     # frame-to-frame noise of the target's position, m per axis
SIGMA_HEADING = math.radians(0.03)


def target_in_camera(pose):
    """(tx, tz) of the target (the origin) in the camera frame of pose, m."""
    x, z, phi = pose
    s, c = math.sin(phi), math.cos(phi)
    return c * -x + s * -z, -s * -x + c * -z


def approach(start, seed=0, cycles=4000, **overrides):
    """Run a FinalApproach (the controller's defaults) from start (x m, z m, phi rad) to its
    end; returns (final pose, number of rounds, cycles used)."""
    c = ControllerConfig(**overrides)
    fa = FinalApproach(window=c.settle_window, settle=c.position_settle,
                       scale=c.metric_normaliser, time_constant=c.terminal_time_constant,
                       max_speed=c.bounded_v, turn_gain=c.align_gain,
                       max_turn_rate=c.heading_rate_max,
                       turn_tolerance=math.radians(c.final_turn_tolerance_deg),
                       iterations=c.final_iterations)
    rng = np.random.default_rng(seed)
    body = Unicycle(start, PlantConfig())
    for k in range(cycles):
        tx, tz = target_in_camera(body.pose)
        tx = (tx + SIGMA * rng.standard_normal()) / D0
        tz = (tz + SIGMA * rng.standard_normal()) / D0
        heading = body.pose[2] + SIGMA_HEADING * rng.standard_normal()
        cmd = fa.step(tx, tz, heading)
        if cmd.done:
            return body.pose, fa.round, k
        body.step(cmd.v, cmd.w, DT)
    raise AssertionError(f"no end after {cycles} cycles; state {fa.state}, round {fa.round}")


@pytest.mark.parametrize("start", [
    (0.015, 0.0, 0.0),                       # 1.5 cm aside, none ahead: the bounded law's trap
    (-0.012, -0.01, math.radians(-15.0)),
    (0.0, 0.02, math.radians(170.0)),        # the target 2 cm behind
])
def test_an_offset_near_the_target_is_removed_to_the_noise_of_the_averages(start):
    errors = []
    for seed in range(5):
        pose, rounds, _ = approach(start, seed)
        errors.append(math.hypot(pose[0], pose[1]))
        assert rounds >= 1
    # 20-frame averages of 1 cm noise: 2.2 mm; the start offset is 12-20 mm
    assert max(errors) < 0.006, errors
    assert np.median(errors) < 0.004, errors


def test_a_target_already_reached_ends_after_one_measurement_without_moving():
    start = (0.0, 0.0, 0.3)
    pose, rounds, cycles = approach(start)
    assert rounds == 0 and cycles <= ControllerConfig().settle_window + 2
    assert pose == start


def test_the_rounds_are_bounded():
    """Noise 10 x larger than the tolerance can ever average away still ends after
    final_iterations rounds."""
    global SIGMA
    old, SIGMA = SIGMA, 0.5
    try:
        _, rounds, _ = approach((0.3, 0.3, 0.0), position_settle=1e-9, final_iterations=2)
    finally:
        SIGMA = old
    assert rounds == 2


def test_the_controller_runs_the_final_approach_after_tau_and_reports_it():
    """Closed loop on the exact metric tensor (tests/test_homing_failures.py's helpers are
    not needed): the position step ends in the final approach (law "final") before
    orientation, and the run ends at the target."""
    from firmware_py.core.tensor import TensorEstimate, metric_tensor

    c1 = (3.0, -4.0, 0.4)
    cfg = ControllerConfig(phi1_mode="known", tau=20.0)
    ctl = HomingController(cfg, phi1=c1[2])
    body = Unicycle(c1, PlantConfig())
    laws, t = [], 0.0
    for _ in range(int(400 / DT)):
        out = ctl.step(t, TensorEstimate.from_metric(metric_tensor(c1, body.pose)))
        laws.append(out.law)
        if out.done:
            break
        body.step(out.v, out.w, DT)
        t += DT
    assert out.done and "final" in laws
    first_final = laws.index("final")
    assert "bounded" in laws[:first_final] and "heading" not in laws[:first_final]
    assert math.hypot(body.pose[0], body.pose[1]) < 1e-3
