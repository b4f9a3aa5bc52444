"""The failure classes of the campaigns (issue 14), each pinned to the start pose and seed
that showed it, run exactly as the campaign runs it (`execute.run_offline` with the bundled
spec's settings: bit for bit the campaign's run, the firmware loop on the simulator).
Before the fixes:

* paper-catchment, (20.731, -9.439, -34.42 deg) seed 0: the baseline test never passed,
  the bootstrap stopped after 40 s and the run sat out its 250 s 22 m away;
* (21.623, 5.363, -28.34 deg) and (14.085, 14.029, -147.81 deg) seed 0: the same stall,
  then a late trustworthy estimate of the robot standing still (200 s / 127 s in) and a
  run that ran out of time in the position and the orientation step;
* room-catchment, (-0.468, 2.889, 168.44 deg) seed 0: done 23 cm short (the position step
  ended at tau before the robot caught up with its reference);
* ci-paper, (-3.015, -10.059, 161.29 deg) seed 0: done 5.97 cm off (a poorly conditioned
  keyframe refinement moved phi1 2 deg).

About 10 s in all.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from firmware_py.app.campaign.execute import run_config, run_offline
from firmware_py.app.campaign.spec import load_spec
from firmware_py.app.closed_loop import SimulationConfig, simulate
from firmware_py.core.control import ControllerConfig, HomingController
from firmware_py.core.tensor import TensorEstimate, metric_tensor

STALL = (20.731, -9.439, -34.42)
POSITION_TIMEOUT = (21.623, 5.363, -28.34)
ORIENTATION_TIMEOUT = (14.085, 14.029, -147.81)
ROOM_SHORT = (-0.468, 2.889, 168.44)
#: ci-paper run 37: a near-radial bootstrap, keyframes on one line, phi1 refined 2 deg off
RADIAL_TAIL = (-3.015, -10.059, 161.29)
#: the bootstrap of the campaigns that showed the stall: 0.1 m/s, straight on, 40 s
OLD_BOOTSTRAP = {"bootstrap_speed": 0.1, "bootstrap_dogleg_after": None,
                 "bootstrap_max_duration": 40.0}
#: a bootstrap that cannot gain the baseline 20 m out in its 40 s
SLOW_BOOTSTRAP = {**OLD_BOOTSTRAP, "bootstrap_speed": 0.02}
#: paper-catchment runs 749 and 875 with one seed for all: 24 m out, heading away from
#: the target; the 40 s straight bootstrap faulted
#: room-annulus-noise05 run 24 (its own seed): the baseline test passed after 25 s
ROOM_SLOW = (-2.321, 1.823, -69.01)
#: paper-catchment run 4 (its own seed, 4): the position step ended 1.4 cm aside
LATERAL_END = (-3.208, -13.813, -24.41)
FAR_RADIAL = [(24.109, 5.142, 162.81), (-23.234, -9.192, -175.19)]
#: the reference views of those campaigns: one frame each (docs/estimation.md,
#: "Reference views from several frames")
ONE_FRAME = 1


def campaign_settings(name, pose, seed=0, reference_frames=None, **controller):
    """(settings, run axes) of campaign ``name``'s run from pose (x m, z m, phi deg),
    controller keys over the spec's, ``reference_frames`` over its reference frames."""
    spec = load_spec(name)
    settings = spec.settings()
    config = settings["config"]
    config["controller"] = {**config["controller"], **controller}
    if reference_frames is not None:
        config["loop"]["initial_frames"] = reference_frames
        config["transport"]["target_frames"] = reference_frames
    p = {"x0": pose[0], "z0": pose[1], "phi0_deg": pose[2], "noise_deg": spec.noise_deg[0],
         "outlier_ratio": spec.outlier_ratio[0], "landmarks": spec.landmarks[0],
         "dropout_ratio": 0.0, "seed": seed}
    return settings, p


def campaign_run(name, pose, seed=0, reference_frames=None, **controller):
    """The result row of `campaign_settings`' run."""
    settings, p = campaign_settings(name, pose, seed, reference_frames, **controller)
    return run_offline(settings, p, time.monotonic)


@pytest.mark.parametrize("pose", [STALL, POSITION_TIMEOUT, ORIENTATION_TIMEOUT])
def test_a_bootstrap_that_never_trusts_its_estimate_faults_within_its_bounds(pose):
    """A bootstrap far too slow for the baseline test (0.02 m/s for at most 40 s, no
    dogleg, one frame per reference view: 0.8 m of baseline 20 m out, where 5-8 m are
    needed) at the three starts that stalled the campaign's old bootstrap: the run ends
    in the bootstrap fault at 40 s of bootstrap with its reason, and never further from
    the target than it started plus the bootstrap's distance bound. (Through the firmware
    loop the old 0.1 m/s bootstrap still stalls at the first of them; the other two
    gained trust after 31 s and later.)"""
    settings, p = campaign_settings("paper-catchment", pose, reference_frames=ONE_FRAME,
                                    **SLOW_BOOTSTRAP)
    row = run_offline(settings, p, time.monotonic)
    max_s, max_m = ControllerConfig(**SLOW_BOOTSTRAP).phase_bounds()["bootstrap"]
    assert not row["success"] and not row["done"] and row["final_phase"] == "bootstrap"
    assert row["failure"].startswith("bootstrap: no trustworthy estimate after 40.0 s / "
                                     "0.80 m travelled (bounds 40 s, 1 m)"), row["failure"]
    r = simulate(run_config(settings, p), SimulationConfig(duration_s=250.0))
    assert r.phase_durations["bootstrap"] <= max_s + 1.0 / 20.0 + 1e-9
    start = math.hypot(pose[0], pose[1])
    assert math.hypot(row["final_x"], row["final_z"]) <= start + max_m


def test_the_old_bootstrap_still_stalls_at_the_first_start():
    """The campaign's old bootstrap (0.1 m/s for 40 s, one frame per reference view) at
    the first stalled start: through the firmware loop it faults in the bootstrap too."""
    row = campaign_run("paper-catchment", STALL, reference_frames=ONE_FRAME, **OLD_BOOTSTRAP)
    assert not row["done"] and row["failure"].startswith(
        "bootstrap: no trustworthy estimate after 40.0 s / 4.00 m travelled"), row["failure"]


@pytest.mark.parametrize("pose", FAR_RADIAL)
def test_far_radial_starts_home_with_the_dogleg(pose):
    """The two far starts heading away from the target that stalled the twin's 40 s
    straight bootstrap (one frame per reference view, seed 0) home within 2 cm and
    0.3 deg with today's bootstrap as the campaign runs it. Through the firmware loop
    the straight 0.2 m/s bootstrap no longer stalls at them (nor at any of 56 starts
    21-25 m out heading away), so the dogleg's turn is pinned on its own below."""
    row = campaign_run("paper-catchment", pose)
    assert row["done"] and row["failure"] is None, row["failure"]
    assert row["position_error_m"] <= 0.02 and row["heading_error_deg"] <= 0.3


def test_an_untrusted_bootstrap_turns_90_degrees_after_the_dogleg_time():
    """Through the loop, on the true pose: a bootstrap still untrusted after
    `bootstrap_dogleg_after` (the slow bootstrap never gains the baseline) turns in
    place by 90 deg, in its arc's sense, then drives straight on; without the dogleg
    it keeps its heading."""
    def heading_change(**controller):
        settings, p = campaign_settings("paper-catchment", STALL,
                                        reference_frames=ONE_FRAME, **controller)
        r = simulate(run_config(settings, p), SimulationConfig(duration_s=45.0), trace=True)
        tr, boot = r.trace, r.trace.phase.index("bootstrap")
        at = {s: int(np.searchsorted(tr.t, tr.t[boot] + s)) for s in (27.0, 39.0)}
        turned = tr.pose[at[39.0], 2] - tr.pose[at[27.0], 2]
        straight = np.hypot(*(tr.pose[at[39.0], :2] - tr.pose[at[39.0] - 20, :2]))
        return math.degrees(turned), straight

    turned, straight = heading_change(**{**SLOW_BOOTSTRAP, "bootstrap_dogleg_after": 28.0})
    assert turned == pytest.approx(90.0, abs=3.0)     # +0.05 rad/s arc sense: left
    assert straight == pytest.approx(20 * 0.02 / 20.0, rel=0.05)   # 1 s at 0.02 m/s
    turned, _ = heading_change(**SLOW_BOOTSTRAP)
    assert abs(turned) < 1e-9


def test_a_slow_room_bootstrap_at_half_a_degree_gets_40_s():
    """room-annulus-noise05 run 24 (its own seed): at 0.5 deg the baseline test passed
    after 25 s, the room preset's old bootstrap bound; with 40 s it homes within 3 cm."""
    old = campaign_run("room-annulus-noise05", ROOM_SLOW, seed=24, bootstrap_max_duration=25.0)
    assert old["failure"].startswith("bootstrap: no trustworthy estimate after 25.0 s")
    row = campaign_run("room-annulus-noise05", ROOM_SLOW, seed=24)
    assert row["done"] and row["failure"] is None, row["failure"]
    assert row["position_error_m"] <= 0.03


@pytest.mark.parametrize("pose", [STALL, POSITION_TIMEOUT, ORIENTATION_TIMEOUT])
def test_the_stalled_starts_home_with_the_faster_bootstrap(pose):
    """The same starts with today's bootstrap (0.2 m/s: twice the baseline in the same
    40 s) home within the campaign's success criteria (and within 2 cm, 0.3 deg)."""
    row = campaign_run("paper-catchment", pose)
    assert row["success"] and row["failure"] is None, row["failure"]
    assert row["position_error_m"] <= 0.02 and row["heading_error_deg"] <= 0.3
    assert row["duration_s"] < 200.0


def test_room_starts_beyond_2_5_m_home_instead_of_ending_short():
    """The position step goes on after tau until the bounded law has brought the target
    depth within the boundary layer; ending it at tau (position_overtime 0, the paper's
    step 1) leaves the robot 20 cm short, with the exact tensor as with bearings."""
    row = campaign_run("room-catchment", ROOM_SHORT)
    assert row["success"] and row["position_error_m"] <= 0.015, row["failure"]
    assert row["heading_error_deg"] <= 0.3
    short = campaign_run("room-catchment", ROOM_SHORT, position_overtime=0.0)
    assert short["failure"].startswith("done: position error") and \
        short["position_error_m"] > 0.15
    exact = SimulationConfig(duration_s=80.0)

    def metric_run(**controller):
        settings, p = campaign_settings("room-catchment", ROOM_SHORT, phi1_mode="known",
                                        **controller)
        settings["config"]["transport"]["tensor"] = "metric"
        return simulate(run_config(settings, p), exact)

    ended_at_tau = metric_run(position_overtime=0.0)
    assert ended_at_tau.done and ended_at_tau.position_error_m > 0.15
    homed = metric_run()
    assert homed.done and homed.position_error_m < 0.005


def test_a_poorly_conditioned_keyframe_refinement_is_pulled_back_to_the_latched_phi1():
    """ci-paper run 37: the latched phi1 was 0.1 deg off, the first keyframe refinement
    (keyframes 0.7 % of |t1| off the C2-C3 line) moved it to +1.8 deg and the run ended
    5.97 cm off. Weighting the refinement against the latch by their spreads homes it
    within 2 cm and 0.3 deg (docs/estimation.md, "Refinement pulled to the latch")."""
    row = campaign_run("ci-paper", RADIAL_TAIL)
    assert row["success"], row["failure"]
    assert row["position_error_m"] <= 0.02 and row["heading_error_deg"] <= 0.3, row


# ------------------------------------------------------------------ the other phases' bounds
C1 = (3.0, -8.0, 0.3)


def _metric(pose, trustworthy=True):
    est = TensorEstimate.from_metric(metric_tensor(C1, pose))
    if trustworthy:
        return est
    return TensorEstimate(tensor=est.tensor, inliers=np.ones(8, bool),
                          residuals_rad=np.zeros(8), trustworthy=False, degeneracy=1.0,
                          theta1=np.zeros(8), theta2=np.zeros(8), theta3=np.zeros(8))


def _drive(ctl, until, dt=0.05, t_end=400.0, trustworthy=lambda out: True):
    """Close the loop on the metric tensor (unicycle, Euler) until ``until(out)``; returns
    (t, last output, commanded path m)."""
    pose, t, path, out = C1, 0.0, 0.0, None
    while t < t_end:
        out = ctl.step(t, _metric(pose, trustworthy(out)))
        if until(out):
            return t, out, path
        x, z, phi = pose
        pose = (x - out.v * dt * math.sin(phi), z + out.v * dt * math.cos(phi),
                phi + out.w * dt)
        path += abs(out.v) * dt
        t += dt
    raise AssertionError(f"not reached by t={t_end} s: {out}")


def test_a_lateral_offset_at_the_end_of_the_position_step_is_removed():
    """paper-catchment run 4 with its own seed: the bounded law reached zero depth with
    the target 1.4 cm aside and could not turn toward it (its turn follows the depth's
    sign, which the noise flips); the run ended 1.68 cm off. The final approach (measure,
    turn, drive; docs/control.md) ends it within 1 cm."""
    row = campaign_run("paper-catchment", LATERAL_END, seed=4)
    assert row["done"] and row["failure"] is None, row["failure"]
    assert row["position_error_m"] < 0.010 and row["heading_error_deg"] < 0.3


def test_a_position_step_without_usable_estimates_faults_after_its_duration_bound():
    """Estimates untrustworthy from the middle of the position step on: the step cannot
    reach tau (its law is never stepped) and faults at position_max_duration."""
    cfg = ControllerConfig(phi1_mode="known", tau=20.0)
    ctl = HomingController(cfg, phi1=C1[2])
    seen = []

    def trust(out):
        seen.append(out is not None and out.phase == "position")
        return sum(seen) < 20             # 1 s of position, then no trust

    t, out, _ = _drive(ctl, lambda o: bool(o.fault), trustworthy=trust)
    max_s, max_m = cfg.phase_bounds()["position"]
    assert max_s == 1.25 * (cfg.tau + 60.0) and max_m == 5.0 * cfg.metric_normaliser
    assert out.phase == "position" and not out.valid and (out.v, out.w) == (0.0, 0.0)
    assert out.fault.startswith("position: not finished after 100.0") and \
        "(bounds 100 s, 50 m)" in out.fault, out.fault
    assert ctl.step(t + 1.0, _metric(C1)).fault == out.fault      # latched until reset
    ctl.reset()
    assert not ctl.step(0.0, _metric(C1)).fault


def test_a_position_step_faults_once_its_commanded_path_passes_the_bound():
    cfg = ControllerConfig(phi1_mode="known", position_max_distance=2.0)
    ctl = HomingController(cfg, phi1=C1[2])
    t, out, path = _drive(ctl, lambda o: bool(o.fault))
    assert out.phase == "position" and "(bounds 250 s, 2 m)" in out.fault, out.fault
    travelled = out.diagnostics["path_m"]
    assert 2.0 < travelled <= 2.0 + cfg.max_linear_velocity * 0.05 + 1e-9
    assert travelled == pytest.approx(path)     # the commanded path is the path driven


def test_an_orientation_step_without_usable_estimates_faults():
    cfg = ControllerConfig(phi1_mode="known", tau=10.0, orientation_timeout=20.0)
    ctl = HomingController(cfg, phi1=C1[2])
    seen = []

    def trust(out):
        seen.append(out is not None and out.phase == "orientation")
        return sum(seen) < 5              # a few orientation cycles, then no trust

    t, out, _ = _drive(ctl, lambda o: bool(o.fault), trustworthy=trust)
    assert out.phase == "orientation" and out.fault.startswith(
        "orientation: not finished after 30.0"), out.fault
    assert "(bounds 30 s, 1 m)" in out.fault


def test_the_bounds_are_derived_from_the_configuration():
    paper = ControllerConfig().phase_bounds()
    assert paper == {"bootstrap": (90.0, 22.5), "align": (120.0, 1.0),
                     "position": (250.0, 50.0), "orientation": (180.0, 1.0)}
    room = load_spec("room-catchment").controller.phase_bounds()
    assert room["bootstrap"] == (40.0, pytest.approx(2.5))
    assert room["position"] == (90.0, pytest.approx(7.5))
    given = ControllerConfig(bootstrap_max_distance=3.0, position_max_duration=9.0,
                             turn_max_distance=0.2).phase_bounds()
    assert given["bootstrap"] == (90.0, 3.0) and given["position"][0] == 9.0
    assert given["align"][1] == given["orientation"][1] == 0.2
