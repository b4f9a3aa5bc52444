"""The closed-loop runner's mechanics, with scripted controllers (no control law involved):
it feeds the right tensor, applies the command through the exact plant, stops when done,
and is reproducible from its seed."""

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from firmware_py.core.tensor import metric_tensor, normalize
from hil_sim.cli_args import parse_pose
from hil_sim.offline import SimulationConfig, run, sign_changes_per_second, spread_poses
from hil_sim.plant import arc_step


@dataclass
class Out:
    v: float
    w: float
    phase: str
    done: bool
    valid: bool
    diagnostics: dict = field(default_factory=dict)
    law: str = "none"
    fault: str = ""


class Scripted:
    """Drives (v, w) open loop until t_end and keeps every estimate it was handed."""

    def __init__(self, v=0.2, w=0.05, t_end=3.0, bounded_after=None, out_v=None):
        self.v, self.w, self.t_end = v, w, t_end
        self.bounded_after = bounded_after
        self.out_v = out_v
        self.seen = []

    def step(self, t, est):
        self.seen.append((t, est))
        bounded = self.bounded_after is not None and t >= self.bounded_after
        law = "bounded" if bounded else "decoupling"
        v = self.v if self.out_v is None else self.out_v(t)
        return Out(v, self.w, "position" if t < 2 else "orientation", t >= self.t_end,
                   est is not None and est.trustworthy, {"law": law, "y1": t})


def test_metric_mode_feeds_eq3_and_integrates_exactly():
    c1 = (1.0, -5.0, 0.2)
    ctl = Scripted(bounded_after=1.0)
    r = run(c1, controller=ctl, config=SimulationConfig(rate_hz=10.0))
    assert r.done and r.duration_s == pytest.approx(3.0)
    # 30 steps of the same (v, w): the exact flow, whatever the step
    np.testing.assert_allclose(r.final, arc_step(c1, 0.2, 0.05, 3.0), atol=1e-12)
    t, est = ctl.seen[7]
    pose = r.trace.pose[7]
    T = metric_tensor(c1, pose)
    np.testing.assert_allclose(est.tensor, T / np.linalg.norm(T))
    assert est.sign_known and t == pytest.approx(0.7)
    assert r.switch_time == pytest.approx(1.0)
    assert r.phase_durations["position"] == pytest.approx(2.0)
    assert r.phase_durations["orientation"] == pytest.approx(1.0)
    np.testing.assert_allclose(r.trace.diagnostics["y1"], r.trace.t)
    tn = r.trace.normalised("true")
    np.testing.assert_allclose(tn[7], normalize(metric_tensor(c1, pose)))


def test_not_done_runs_until_duration_and_fails():
    r = run((0.0, -4.0, 0.0), controller=Scripted(t_end=1e9),
            config=SimulationConfig(rate_hz=20.0, duration_s=2.0))
    assert not r.done and not r.success
    assert r.duration_s == pytest.approx(2.05)   # 41 cycles of 0.05 s (t = 0 .. 2.0)
    assert r.switch_time is None


def test_success_needs_done_and_tolerance():
    # drive exactly to the target: 4 m straight ahead at 1 m/s
    ok = run((0.0, -4.0, 0.0), controller=Scripted(v=1.0, w=0.0, t_end=3.995),
             config=SimulationConfig(rate_hz=100.0))
    assert ok.done and ok.success and ok.position_error_m < 1e-9
    short = run((0.0, -4.0, 0.0), controller=Scripted(v=1.0, w=0.0, t_end=3.5),
                config=SimulationConfig(rate_hz=100.0))
    assert short.done and not short.success


def test_non_finite_command_is_applied_as_zero():
    r = run((0.0, -4.0, 0.0), controller=Scripted(out_v=lambda t: math.nan, t_end=1.0))
    assert r.final == (0.0, -4.0, 0.0)


def test_bearings_mode_is_seeded_and_reports_estimates():
    cfg = SimulationConfig(tensor="bearings", rate_hz=10.0)
    a = run((-2.0, -8.0, 0.3), controller=Scripted(t_end=2.0), config=cfg, seed=4)
    b = run((-2.0, -8.0, 0.3), controller=Scripted(t_end=2.0), config=cfg, seed=4)
    c = run((-2.0, -8.0, 0.3), controller=Scripted(t_end=2.0), config=cfg, seed=5)
    np.testing.assert_array_equal(a.trace.tensor_est, b.trace.tensor_est)
    assert not np.array_equal(a.trace.tensor_est[5:], c.trace.tensor_est[5:])
    assert np.all(a.trace.n_triplets == 100)
    # with 20 % wrong triplets, RANSAC keeps about 80 % once there is a baseline
    assert 65 <= np.median(a.trace.n_inliers[5:]) <= 90
    # the estimate is close to the truth after 2 s of baseline (sign aligned to the truth)
    est, true = a.trace.normalised("est")[-1], a.trace.normalised("true")[-1]
    assert np.max(np.abs(est - true)) < 0.2


def test_bearings_mode_zero_baseline_is_untrustworthy():
    ctl = Scripted(v=0.0, w=0.0, t_end=0.5)
    r = run((-2.0, -8.0, 0.3), controller=ctl, config=SimulationConfig(tensor="bearings"), seed=1)
    assert not r.trace.trustworthy[0]
    assert r.invalid_cycles == r.trace.t.size


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.3), (1.0, math.nan, 0.0), (1.0, 2.0), "abc"])
def test_bad_initial_pose(bad):
    with pytest.raises(ValueError):
        run(bad, controller=Scripted())


def test_parse_pose():
    assert parse_pose("-4,-14,-24") == pytest.approx((-4.0, -14.0, math.radians(-24.0)))
    assert parse_pose(" 1 , 2 , 90 ") == pytest.approx((1.0, 2.0, math.pi / 2))
    for bad in ["1,2", "1,2,3,4", "a,b,c", "1,nan,0", "1,2,inf", ""]:
        with pytest.raises(ValueError):
            parse_pose(bad)


def test_sign_changes_per_second():
    assert sign_changes_per_second(np.array([1, -1, 1, -1, 1.0]), 2.0) == 2.0
    assert sign_changes_per_second(np.array([1, 0, 0, 1, 0.0]), 1.0) == 0.0   # zeros ignored
    assert sign_changes_per_second(np.array([0.2, 0.1, -0.1, -0.3]), 1.0) == 1.0
    assert sign_changes_per_second(np.array([1.0]), 1.0) == 0.0


def test_spread_poses_cover_the_range():
    poses = spread_poses(20)
    d = [math.hypot(x, z) for x, z, _ in poses]
    assert min(d) == pytest.approx(3.0, abs=1e-3) and max(d) == pytest.approx(25.0, abs=1e-3)
    from firmware_py.core.tensor import bearings_of_points
    beta = [math.degrees(bearings_of_points((x, z, math.radians(p)), [(0.0, 0.0)])[0])
            for x, z, p in poses]
    assert min(beta) < -150 and max(beta) > 150
    assert len({round(b) for b in beta}) == 20


def test_plots_need_traces(tmp_path):
    from firmware_py.app.plots import write_figures
    r = run((0.0, -4.0, 0.0), controller=Scripted(t_end=0.5), record=False)
    with pytest.raises(ValueError):
        write_figures([r], tmp_path)
    with pytest.raises(ValueError):
        write_figures([], tmp_path)
    r = run((0.0, -4.0, 0.0), controller=Scripted(t_end=0.5))
    names = sorted(p.name for p in write_figures([r, r], tmp_path / "two"))
    assert names == ["inputs.png", "outputs.png", "paths.png", "states.png", "tensor.png"]
