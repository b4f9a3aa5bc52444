"""Issue 3 acceptance through the firmware loop on the simulator (`closed_loop.simulate`,
the paper preset: the paper's robot; sized to stay well under 60 s; the full sweeps, with
the bearings distribution at 0.2 and 0.5 deg, are in bench/simulate.py --acceptance).

* paper strategy, metric tensor, the paper's four poses x phi1 {known, zero}:
  |x|, |z| <= 2 cm and |phi| <= 0.5 deg;
* aligned strategy, metric tensor, the four poses + 20 spread over 3-25 m, every bearing
  and heading: within 0.5 cm and 0.1 deg;
* aligned strategy, bearings (100 landmarks, 0.2 deg, 20 % wrong triplets, 20 Hz): a
  subset (one pose, two seeds) of the 4 x 10 sweep: within 10 cm and 1 deg.
"""

import math

import pytest

from firmware_py.app.closed_loop import SimulationConfig, simulate
from firmware_py.app.config import validate_config
from hil_sim.offline import PAPER_POSES, spread_poses


def run(pose_deg, tensor, rate_hz, seed=0, **controller):
    """One run of the paper preset from ``pose_deg`` (x m, z m, phi deg)."""
    cfg = validate_config({
        "preset": "paper", "controller": controller, "loop": {"rate_hz": rate_hz},
        "transport": {"kind": "sim", "initial_pose": list(pose_deg), "tensor": tensor,
                      "frame_rate_hz": rate_hz, "seed": seed},
        "logging": {"record": False}})
    return simulate(cfg, SimulationConfig())


def final_errors(r):
    x, z, phi = r.final
    return abs(x), abs(z), math.degrees(abs(math.atan2(math.sin(phi), math.cos(phi))))


@pytest.mark.parametrize("phi1", ["known", "zero"])
@pytest.mark.parametrize("pose", PAPER_POSES)
def test_paper_strategy_metric_reproduces_table_one(pose, phi1):
    r = run(pose, "metric", 100.0, strategy="paper", phi1_mode=phi1)
    ex, ez, ephi = final_errors(r)
    assert r.done
    assert ex <= 0.02 and ez <= 0.02 and ephi <= 0.5, (ex, ez, ephi)
    assert r.switch_time is not None and 80.0 < r.switch_time < 95.0   # paper: ~83 s


@pytest.mark.parametrize("pose", list(PAPER_POSES) + spread_poses(20))
def test_aligned_strategy_metric_any_pose(pose):
    r = run(pose, "metric", 100.0)
    ex, ez, ephi = final_errors(r)
    assert r.done
    assert ex <= 0.005 and ez <= 0.005 and ephi <= 0.1, (ex, ez, ephi)


@pytest.mark.parametrize("seed", [0, 1])
def test_aligned_strategy_bearings_subset(seed):
    r = run(PAPER_POSES[1], "bearings", 20.0, seed=seed)
    ex, ez, ephi = final_errors(r)
    assert r.done
    assert math.hypot(ex, ez) <= 0.10 and ephi <= 1.0, (ex, ez, ephi)
