"""The simulated closed loop's mechanics (`firmware_py.app.closed_loop`): the firmware loop
on the sim transport, on virtual time. It feeds the estimator the right views, moves the
plant exactly by the command the supervisor let through, ends on done, fault or the
duration, judges success against the true pose, and is reproducible from its seed."""

import math

import numpy as np
import pytest

from firmware_py.app.closed_loop import SimulationConfig, sign_changes_per_second, simulate
from firmware_py.app.config import validate_config
from firmware_py.core.schema import ConfigError
from firmware_py.core.tensor import metric_tensor, normalize
from hil_sim.cli_args import parse_pose
from hil_sim.offline import spread_poses
from hil_sim.plant import arc_step


def config(pose=(1.0, -5.0, 10.0), **transport):
    """The paper preset from ``pose`` (x m, z m, phi deg), transport keys over it."""
    return validate_config({"preset": "paper", "logging": {"record": False},
                            "transport": {"kind": "sim", "initial_pose": list(pose),
                                          **transport}})


def test_metric_mode_feeds_eq3_and_the_plant_moves_exactly_by_the_sent_command():
    cfg = config(tensor="metric")
    r = simulate(cfg, SimulationConfig(duration_s=6.0), trace=True)
    tr = r.trace
    c1 = (1.0, -5.0, math.radians(10.0))
    moving = [k for k in range(1, tr.t.size) if tr.phase[k] not in ("idle", "arming")]
    assert len(moving) > 50
    for k in moving[:60]:
        # the pose of cycle k is the exact flow of the command sent at cycle k-1
        np.testing.assert_allclose(tr.pose[k], arc_step(tr.pose[k - 1], tr.v[k - 1],
                                                        tr.w[k - 1], tr.t[k] - tr.t[k - 1]),
                                   atol=1e-12)
        est = tr.tensor_est[k]
        true = metric_tensor(c1, tr.pose[k])
        if np.all(np.isfinite(est)):
            np.testing.assert_allclose(np.abs(est), np.abs(true) / np.linalg.norm(true),
                                       atol=1e-12)
    tn = tr.normalised("true")
    np.testing.assert_allclose(tn[moving[5]], normalize(metric_tensor(c1, tr.pose[moving[5]])))


def test_not_done_runs_until_the_duration_and_fails():
    r = simulate(config(pose=(0.0, -10.0, 0.0)), SimulationConfig(duration_s=2.0))
    assert r.result == "stopped" and not r.done and not r.success
    assert r.duration_s == pytest.approx(2.0, abs=1.0 / 20.0 + 1e-9)   # 20 Hz cycles
    assert r.switch_time is None and r.stop_cause == ""


def test_success_needs_done_and_the_tolerance():
    cfg = config(pose=(0.0, -3.0, 0.0), tensor="metric")
    ok = simulate(cfg, SimulationConfig(duration_s=250.0))
    assert ok.done and ok.success and ok.position_error_m < 0.01
    tight = simulate(cfg, SimulationConfig(duration_s=250.0, success_position_m=1e-9))
    assert tight.done and not tight.success
    assert tight.final == ok.final                    # the same run, judged differently


def test_bearings_mode_is_seeded():
    a = simulate(config(pose=(-2.0, -8.0, 17.0), seed=4), SimulationConfig(duration_s=3.0),
                 trace=True)
    b = simulate(config(pose=(-2.0, -8.0, 17.0), seed=4), SimulationConfig(duration_s=3.0),
                 trace=True)
    c = simulate(config(pose=(-2.0, -8.0, 17.0), seed=5), SimulationConfig(duration_s=3.0),
                 trace=True)
    np.testing.assert_array_equal(a.trace.tensor_est, b.trace.tensor_est)
    np.testing.assert_array_equal(a.trace.pose, b.trace.pose)
    assert not np.array_equal(np.nan_to_num(a.trace.tensor_est),
                              np.nan_to_num(c.trace.tensor_est))


def test_bearings_mode_reports_estimates_and_starts_untrustworthy():
    r = simulate(config(pose=(-2.0, -8.0, 17.0), seed=1), SimulationConfig(duration_s=8.0),
                 trace=True)
    tr = r.trace
    boot = [k for k, p in enumerate(tr.phase) if p == "bootstrap"]
    assert boot and not tr.trustworthy[boot[0]]          # no baseline at the start
    # with 20 % wrong matches RANSAC keeps about 80 % of the 100 landmarks' triplets
    with_est = tr.n_inliers[tr.n_inliers > 0]
    assert 60 <= np.median(with_est) <= 90
    later = [k for k in range(tr.t.size) if tr.trustworthy[k]]
    assert later, "the estimate becomes trustworthy within 8 s"
    est, true = tr.normalised("est")[later[-1]], tr.normalised("true")[later[-1]]
    assert np.max(np.abs(est - true)) < 0.2


def test_the_initial_view_is_collected_by_the_loop_before_bootstrap():
    r = simulate(config(seed=2), SimulationConfig(duration_s=3.0), trace=True)
    assert r.trace.phase[0] == "arming"
    first = r.trace.phase.index("bootstrap")
    assert np.all(r.trace.v[:first] == 0.0) and np.all(r.trace.w[:first] == 0.0)
    # 10 frames at 20 Hz after the base is ready (3 polls)
    assert r.phase_durations["arming"] == pytest.approx(13 / 20.0, abs=0.1)


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.3), (1.0, math.nan, 0.0), (1.0, 2.0), "abc"])
def test_bad_initial_pose_is_a_config_error(bad):
    with pytest.raises(ConfigError):
        validate_config({"transport": {"kind": "sim", "initial_pose": bad}})


def test_another_transport_is_refused():
    cfg = validate_config({"transport": {"kind": "can"}, "target": {"view_file": "v.json"}})
    with pytest.raises(ConfigError, match="transport kind 'sim'"):
        simulate(cfg)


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
    cfg = config(tensor="metric")
    r = simulate(cfg, SimulationConfig(duration_s=1.0))
    with pytest.raises(ValueError):
        write_figures([r], tmp_path)
    with pytest.raises(ValueError):
        write_figures([], tmp_path)
    r = simulate(cfg, SimulationConfig(duration_s=1.0), trace=True)
    names = sorted(p.name for p in write_figures([r, r], tmp_path / "two"))
    assert names == ["inputs.png", "outputs.png", "paths.png", "states.png", "tensor.png"]
