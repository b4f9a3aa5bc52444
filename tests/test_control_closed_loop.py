"""Closed-loop acceptance of the homing law on the METRIC tensor (issue 3).

The plant is a tiny exact integration of eq. (2) (constant v, w over a step: an arc), so
these tests do not depend on the simulator package. Figures: docs/control.md.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.control import ControllerConfig, HomingController
from firmware_py.core.tensor import TensorEstimate, bearings_of_points, metric_tensor

PAPER_POSES = [(-8.0, -12.0, -33.69), (-4.0, -14.0, -24.0), (0.0, -10.0, 0.0), (2.0, -19.0, -5.0)]


def arc(pose, v, w, dt):
    """Exact pose after holding (v, w) for dt from (x, z, phi) (eq. 2)."""
    x, z, phi = pose
    h = 0.5 * w * dt
    sinc = math.sin(h) / h if abs(h) > 1e-7 else 1.0
    chord = v * dt * sinc
    return x - chord * math.sin(phi + h), z + chord * math.cos(phi + h), phi + w * dt


def wrap(a):
    return math.pi - (math.pi - a) % (2.0 * math.pi)


def run(c1, cfg, phi1=None, rate=100.0, t_end=160.0, estimate=None, bump=None,
        stop_when_done=False, record=False):
    """Close the loop from pose c1 (rad heading); returns (final pose, controller, log)."""
    ctl = HomingController(cfg, phi1=phi1)
    make = estimate or (lambda c, p: TensorEstimate.from_metric(metric_tensor(c, p)))
    pose, dt = tuple(c1), 1.0 / rate
    log = {"v": [], "w": [], "phase": [], "law": [], "V": [], "s": [], "t": [], "heading": []}
    for k in range(int(round(t_end * rate))):
        t = k * dt
        out = ctl.step(t, make(c1, pose))
        if record:
            log["v"].append(out.v)
            log["w"].append(out.w)
            log["phase"].append(out.phase)
            log["law"].append(out.law)
            log["V"].append(out.diagnostics.get("V", float("nan")))
            log["s"].append((out.diagnostics.get("s1", 0.0), out.diagnostics.get("s2", 0.0)))
            log["t"].append(t)
            log["heading"].append(out.diagnostics.get("heading", float("nan")))
        pose = arc(pose, out.v, out.w, dt)
        if bump is not None and k == 0:
            pose = bump(pose)
        if stop_when_done and out.done:
            break
    return pose, ctl, log


def chattering_per_s(log, duration):
    def flips(seq):
        s = np.sign(np.asarray(seq))
        s = s[s != 0]
        return int(np.count_nonzero(s[1:] != s[:-1]))
    return (flips(log["v"]) + flips(log["w"])) / duration


def err(pose):
    return abs(pose[0]), abs(pose[1]), abs(math.degrees(wrap(pose[2])))


@pytest.mark.parametrize("phi1_mode", ["known", "zero"])
@pytest.mark.parametrize("pose", PAPER_POSES)
def test_paper_strategy_reproduces_table_one(pose, phi1_mode):
    c1 = (pose[0], pose[1], math.radians(pose[2]))
    cfg = ControllerConfig(strategy="paper", phi1_mode="zero" if phi1_mode == "zero" else
                           "estimated")
    final, ctl, _ = run(c1, cfg, phi1=c1[2] if phi1_mode == "known" else None)
    ex, ez, ephi = err(final)
    assert ex <= 0.02 and ez <= 0.02 and ephi <= 0.5, (final, ctl.switch_time)
    # the scale-free test switches late, as in the paper's Fig. 3 (about 83 s)
    assert 80.0 < ctl.switch_time < 95.0


def _random_poses(n, seed=3):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d, a = rng.uniform(3.0, 25.0), rng.uniform(-math.pi, math.pi)
        out.append((d * math.sin(a), d * math.cos(a), rng.uniform(-math.pi, math.pi)))
    return out


ALIGNED_POSES = ([(x, z, math.radians(p)) for x, z, p in PAPER_POSES]
                 + [(3.0, -6.0, math.radians(-10)), (8.0, -10.0, math.radians(10)),
                    (-10.0, 0.0, 0.0), (20.0, 15.0, math.radians(170))]
                 + _random_poses(20))


@pytest.mark.parametrize("c1", ALIGNED_POSES, ids=lambda c: "%.1f,%.1f,%.0f" % (
    c[0], c[1], math.degrees(c[2])))
def test_aligned_strategy_from_anywhere(c1):
    cfg = ControllerConfig()  # aligned, boundary layer on
    final, ctl, _ = run(c1, cfg, phi1=c1[2], t_end=300.0, stop_when_done=True)
    ex, ez, ephi = err(final)
    assert ctl.phase == "done"
    assert math.hypot(ex, ez) <= 0.005 and ephi <= 0.1, final


def _with_bearings(points):
    th3 = bearings_of_points((0.0, 0.0, 0.0), points)
    n = len(points)

    def make(c1, pose):
        T = metric_tensor(c1, pose)
        return TensorEstimate(tensor=T / np.linalg.norm(T), inliers=np.ones(n, bool),
                              residuals_rad=np.zeros(n), trustworthy=True, degeneracy=0.0,
                              theta1=bearings_of_points(c1, points),
                              theta2=bearings_of_points(pose, points), theta3=th3,
                              sign_known=True)
    return make


@pytest.mark.parametrize("c1", ALIGNED_POSES[:8], ids=lambda c: "%.1f,%.1f,%.0f" % (
    c[0], c[1], math.degrees(c[2])))
def test_aligned_with_estimated_phi1(c1):
    """phi1 from the tensor (cheirality over noise-free bearings) after the bootstrap arc."""
    pts = np.random.default_rng(0).uniform(-30, 30, (40, 2))
    final, ctl, log = run(c1, ControllerConfig(phi1_mode="estimated"), t_end=300.0,
                          estimate=_with_bearings(pts), stop_when_done=True, record=True)
    assert "bootstrap" in log["phase"] and log["phase"][0] == "bootstrap"
    assert abs(wrap(ctl.phi1 - c1[2])) < math.radians(0.01)
    ex, ez, ephi = err(final)
    assert math.hypot(ex, ez) <= 0.005 and ephi <= 0.1, final


def test_boundary_layer_cuts_chattering_tenfold():
    """Chattering (sign changes of v and w per simulated second) over the paper's poses,
    aligned strategy, pure sign() against sat(s / 0.001); worst final errors compared."""
    stats = {}
    for eps in (0.0, 0.001):
        chat, pos, head = [], [], []
        for pose in PAPER_POSES:
            c1 = (pose[0], pose[1], math.radians(pose[2]))
            final, _, log = run(c1, ControllerConfig(boundary_layer=eps), phi1=c1[2],
                                t_end=200.0, record=True)
            chat.append(chattering_per_s(log, 200.0))
            pos.append(math.hypot(final[0], final[1]))
            head.append(abs(wrap(final[2])))
        stats[eps] = (sum(chat), max(pos), max(head))
    off, on = stats[0.0], stats[0.001]
    assert off[0] > 100.0 and on[0] * 10.0 <= off[0]
    assert on[1] <= 1.2 * off[1] and on[2] <= 1.2 * off[2]


def test_lyapunov_decreases_along_the_decoupling_law():
    """V = (s1^2 + s2^2) / 2 (eq. 20) decreases at the rate of eq. (21) when M is exact
    (phi1 known, geometric normalisation by |t1| and metric_normaliser = |t1|)."""
    c1 = (-4.0, -14.0, math.radians(-24.0))
    d1 = math.hypot(c1[0], c1[1])
    cfg = ControllerConfig(strategy="paper", normalisation="geometric", metric_normaliser=d1)
    bump = lambda p: (p[0] + 0.3, p[1] - 0.2, p[2] + 0.05)   # noqa: E731 - create s != 0
    _, _, log = run(c1, cfg, phi1=c1[2], t_end=40.0, bump=bump, record=True)
    assert set(log["law"][1:]) == {"decoupling"}
    V = np.asarray(log["V"][1:])
    s = np.asarray(log["s"][1:])
    assert V[0] > 1e-4
    big = V > 1e-8                         # before the discrete-time chattering band
    assert np.all(np.diff(V)[big[:-1]] < 0.0)
    # rate of (21) with (22): -ksm|s| - k s^2, checked where V is still large
    dt = 0.01
    pred = -(cfg.ksm1 * abs(s[:, 0]) + cfg.k1 * s[:, 0] ** 2
             + cfg.ksm2 * abs(s[:, 1]) + cfg.k2 * s[:, 1] ** 2)
    meas = np.diff(V) / dt
    sel = np.flatnonzero(V[:-1] > 0.05 * V[0])
    assert sel.size > 10
    np.testing.assert_allclose(meas[sel], pred[sel], rtol=0.05)


def test_printed_switch_test_fails_and_scale_free_succeeds():
    c1 = (-4.0, -14.0, math.radians(-24.0))
    printed, ctl_p, _ = run(c1, ControllerConfig(strategy="paper", switch_test="printed"),
                            phi1=c1[2])
    free, ctl_f, _ = run(c1, ControllerConfig(strategy="paper"), phi1=c1[2])
    assert ctl_p.switch_time < 65.0 < 80.0 < ctl_f.switch_time
    assert math.hypot(printed[0], printed[1]) > 0.2 > 0.02 > math.hypot(free[0], free[1])


@pytest.mark.parametrize("gain,ok", [(1.0, False), (5.0, True), (10.0, True), (40.0, True)])
def test_metric_normaliser_is_a_gain_with_a_wide_working_range(gain, ok):
    c1 = (2.0, -19.0, math.radians(-5.0))
    final, _, _ = run(c1, ControllerConfig(strategy="paper", metric_normaliser=gain),
                      phi1=c1[2])
    assert (math.hypot(final[0], final[1]) <= 0.03) == ok


def test_eq18_trap_and_the_heading_law():
    """At the target with |phi2| > 90 deg eq. (18) drives phi2 to 180 deg; the controller's
    step 2 (paper strategy) switches to the heading law and ends facing forward."""
    c1 = (-8.0, -12.0, math.radians(-33.69))
    phi, dt = math.radians(120.0), 0.01
    for _ in range(6000):            # eq. (18) alone, at the target position
        T = metric_tensor(c1, (0.0, 0.0, phi)).ravel()
        phi += 0.4 * T[3] / T[1] * dt
    assert abs(abs(wrap(phi)) - math.pi) < math.radians(0.5)

    pose = _walk_to_target(HomingController(ControllerConfig(strategy="paper", tau=1.0),
                                            phi1=c1[2]), c1, math.radians(120.0))
    assert abs(math.degrees(wrap(pose[2]))) < 0.05


def _walk_to_target(ctl, c1, phi_end, dt=0.01):
    """Feed the controller tensors along a straight walk (1 s) from c1 to the target with
    heading phi_end (continuity of the sign holds), then close the loop in step 2."""
    for k in range(101):
        a = k / 100.0
        p = ((1 - a) * c1[0], (1 - a) * c1[1], (1 - a) * c1[2] + a * phi_end)
        ctl.step(k * dt, TensorEstimate.from_metric(metric_tensor(c1, p)))
    pose, laws = p, set()
    assert ctl.phase == "orientation" or ctl.phase == "position"
    for k in range(1, 8000):
        out = ctl.step(1.0 + k * dt, TensorEstimate.from_metric(metric_tensor(c1, pose)))
        laws.add(out.law)
        pose = arc(pose, out.v, out.w, dt)
        if out.done:
            break
    assert out.done
    if ctl.config.strategy == "paper":
        assert {"heading", "eq18"} <= laws
    else:
        assert laws == {"heading", "done"}
    return pose


@pytest.mark.parametrize("c1", [(0.0, 10.0, 0.0), (0.3, 12.0, 0.02), (-0.3, 12.0, -0.02)])
def test_aligned_heading_law_corrects_180_degrees(c1):
    """Target straight behind: align turns ~180 deg, the straight approach ends facing
    ~180 deg away from the target heading, and the orientation phase corrects it."""
    final, ctl, log = run(c1, ControllerConfig(), phi1=c1[2], t_end=300.0, record=True,
                          stop_when_done=True)
    first = log["phase"].index("orientation")
    assert abs(math.degrees(log["heading"][first])) > 170.0
    assert ctl.phase == "done" and abs(math.degrees(wrap(final[2]))) < 0.1
    assert math.hypot(final[0], final[1]) < 0.005


def test_bad_estimates_mid_run_command_zero_then_resume():
    c1 = (-4.0, -14.0, math.radians(-24.0))
    ctl = HomingController(ControllerConfig(), phi1=c1[2])
    pose, dt = c1, 0.01
    rng = np.random.default_rng(1)
    for k in range(20000):
        T = metric_tensor(c1, pose)
        est = TensorEstimate.from_metric(T)
        if k % 97 == 13:
            est = None
        elif k % 89 == 7:
            est = TensorEstimate.from_metric(T)
            est = type(est)(**{**est.__dict__, "tensor": np.full((2, 2, 2), np.nan)})
        elif k % 83 == 5:
            est = type(est)(**{**est.__dict__, "trustworthy": False})
        elif k % 79 == 3:   # the same tensor with the wrong sign: continuity flips it back
            est = type(est)(**{**est.__dict__, "tensor": -est.tensor * rng.uniform(0.5, 2)})
        out = ctl.step(k * dt, est)
        if est is None or not est.trustworthy or not np.all(np.isfinite(est.tensor)):
            assert not out.valid and out.v == 0.0 and out.w == 0.0
        else:
            assert out.valid
            assert abs(out.v) < 0.5 and abs(out.w) < 0.5   # no spike from the bad frames
        pose = arc(pose, out.v, out.w, dt)
        if out.done:
            break
    assert out.done and math.hypot(pose[0], pose[1]) < 0.005
