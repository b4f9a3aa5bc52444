"""Reference views from several frames: `views.average_frames`, the still-camera burst of
the simulated sensor, the sim transport's target view and the floor's reference views,
and the loop's collection of the initial view in ARMING (docs/estimation.md, "Reference views
from several frames")."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_loop_support import N_FEATURES, Rig, ScriptedController, frame

from drivers.fakes import FakeBase
from firmware_py.app.campaign.floor import final_position_bound
from firmware_py.app.config import SimTransport, validate_config
from firmware_py.app.wiring import build_transport
from firmware_py.core.clock import SimClock
from firmware_py.core.frames import BearingFrame
from firmware_py.core.views import average_frames
from firmware_py.runtime.config import LoopConfig
from firmware_py.runtime.phases import Phase
from hil_sim.config import SensorConfig, WorldConfig
from hil_sim.offline import landmark_world
from hil_sim.sensor import BearingSensor
from hil_sim.world import LandmarkWorld

SIGMA = 0.01   # rad


def _frames(truth, k, rng, sigma=SIGMA, ids=None):
    ids = np.arange(truth.size) if ids is None else ids
    return [BearingFrame.create(ids, truth + sigma * rng.standard_normal(truth.size),
                                stamp=float(i), seq=i) for i in range(k)]


def _error(view, truth):
    return np.angle(np.exp(1j * (view.bearings - truth)))


# ----------------------------------------------------------------------------- averaging
def test_averaging_k_frames_shrinks_the_noise_by_the_square_root_of_k():
    rng = np.random.default_rng(0)
    truth = rng.uniform(-np.pi, np.pi, 2000)
    one = np.std(_error(average_frames(_frames(truth, 1, rng)), truth))
    ten = np.std(_error(average_frames(_frames(truth, 10, rng)), truth))
    assert one == pytest.approx(SIGMA, rel=0.05)
    assert ten == pytest.approx(SIGMA / math.sqrt(10), rel=0.1)


def test_bearings_across_the_wrap_average_to_the_wrap():
    rng = np.random.default_rng(1)
    truth = np.full(200, np.pi - 0.002)
    view = average_frames(_frames(truth, 10, rng))
    assert np.max(np.abs(_error(view, truth))) < 4 * SIGMA / math.sqrt(10)


def test_a_transient_wrong_match_does_not_move_the_average():
    truth = np.linspace(-2.0, 2.0, 20)
    frames = _frames(truth, 10, np.random.default_rng(2), sigma=0.0)
    for j in (2, 5, 7):                       # id 4 matched wrongly in 3 of 10 frames
        bad = frames[j].bearings.copy()
        bad[4] = -2.9 + 0.3 * j
        frames[j] = BearingFrame.create(frames[j].ids, bad, frames[j].stamp, frames[j].seq)
    view = average_frames(frames)
    assert view.bearings == pytest.approx(truth, abs=1e-12)


def test_a_transient_wrong_match_among_noisy_bearings_is_dropped():
    rng = np.random.default_rng(3)
    truth = np.linspace(-2.0, 2.0, 20)
    frames = _frames(truth, 10, rng)
    clean = average_frames(frames)
    bad = frames[3].bearings.copy()
    bad[4] += 0.5                             # 50 sigma off, in one frame
    frames[3] = BearingFrame.create(frames[3].ids, bad, frames[3].stamp, frames[3].seq)
    view = average_frames(frames)
    assert abs(view.bearings[4] - truth[4]) < 4 * SIGMA / math.sqrt(9)
    assert abs(view.bearings[4] - clean.bearings[4]) < 0.01   # the plain mean moves 0.05


def test_scattered_wrong_matches_in_most_frames_of_an_id_do_not_move_it():
    """A camera whose wrong matches change from frame to frame (40 % of the matches): an
    id wrong in 6 of its 10 frames, each time elsewhere, still averages to its 4 right
    bearings (a median breaks at half; the densest cluster does not)."""
    rng = np.random.default_rng(5)
    truth = np.linspace(-2.5, 2.5, 30)
    frames = _frames(truth, 10, rng)
    wrong = np.array([0.7, -2.1, 1.6, 3.0, -0.4, 2.4])      # rad, scattered
    for j, value in zip(range(6), wrong, strict=True):
        b = frames[j].bearings.copy()
        b[7] = value
        frames[j] = BearingFrame.create(frames[j].ids, b, frames[j].stamp, frames[j].seq)
    view = average_frames(frames)
    assert abs(view.bearings[7] - truth[7]) < 4 * SIGMA / math.sqrt(4)
    others = np.delete(np.arange(30), 7)
    assert np.max(np.abs(_error(view, truth)[others])) < 4 * SIGMA


def test_a_persistent_wrong_match_is_kept():
    truth = np.linspace(-2.0, 2.0, 20)
    frames = _frames(truth, 10, np.random.default_rng(4))
    wrong = 1.234
    for j in range(8):                        # id 9 matched wrongly in 8 of 10 frames
        bad = frames[j].bearings.copy()
        bad[9] = wrong + SIGMA * (j - 4) / 4
        frames[j] = BearingFrame.create(frames[j].ids, bad, frames[j].stamp, frames[j].seq)
    assert average_frames(frames).bearings[9] == pytest.approx(wrong, abs=2 * SIGMA)


def test_ids_seen_in_too_few_frames_are_dropped_and_the_newest_stamp_is_kept():
    rng = np.random.default_rng(5)
    truth = np.linspace(-2.0, 2.0, 12)
    frames = _frames(truth, 10, rng)
    for j in range(7):                        # id 11 in 3 of the 10 frames
        frames[j] = BearingFrame.create(frames[j].ids[:-1], frames[j].bearings[:-1],
                                        frames[j].stamp, frames[j].seq)
    frames = frames[4:] + frames[:4]          # not in time order: the newest is stamp 9
    view = average_frames(frames)
    assert view.ids.tolist() == list(range(11))
    assert (view.stamp, view.seq) == (9.0, 9)
    assert average_frames(frames, min_fraction=0.3).ids.tolist() == list(range(12))
    assert average_frames(frames, min_fraction=1.0).ids.tolist() == list(range(11))


def test_one_frame_averages_to_itself():
    f = frame(3.0, seq=7, offset=0.1)
    view = average_frames([f])
    assert (view.ids == f.ids).all() and (view.bearings == f.bearings).all()
    assert (view.stamp, view.seq) == (3.0, 7)


@pytest.mark.parametrize("bad, match", [
    ([], "empty"),
    ("frames", "sequence"),
    (frame(0.0), "sequence"),
    ([frame(0.0), {"ids": [1]}], r"frames\[1\] is a dict"),
    ([frame(0.0), None], r"frames\[1\] is a NoneType"),
    ([BearingFrame(ids=np.arange(3), bearings=np.zeros(2), stamp=0.0)], r"frames\[0\]"),
    ([BearingFrame(ids=np.arange(3), bearings=np.zeros(3), stamp=math.nan)], r"frames\[0\]"),
    ([BearingFrame(ids=np.array([1, 1]), bearings=np.zeros(2), stamp=0.0)], "duplicate"),
])
def test_bad_input_is_a_clear_value_error(bad, match):
    with pytest.raises(ValueError, match=match):
        average_frames(bad)


@pytest.mark.parametrize("fraction", [0.0, -0.5, 1.5, math.nan, "half"])
def test_bad_min_fraction_is_a_value_error(fraction):
    with pytest.raises(ValueError, match="min_fraction"):
        average_frames([frame(0.0)], min_fraction=fraction)


# ----------------------------------------------------------------------------- sensor
def _sensor(seed, **cfg):
    world = LandmarkWorld.random(np.random.default_rng(seed), WorldConfig(landmarks=60))
    return BearingSensor(world, SensorConfig(**cfg), np.random.default_rng(seed + 1))


def test_a_still_burst_is_deterministic_per_seed():
    pose = (-2.0, -9.0, 0.3)
    cfg = dict(noise_deg=0.2, outlier_ratio=0.3, dropout_ratio=0.1)
    a = _sensor(7, **cfg).measure_still(pose, 5, 1.5)
    b = _sensor(7, **cfg).measure_still(pose, 5, 1.5)
    assert len(a) == 5 and [f.seq for f in a] == [1, 2, 3, 4, 5]
    assert all(f.stamp == 1.5 for f in a)
    for fa, fb in zip(a, b, strict=True):
        assert (fa.ids == fb.ids).all() and (fa.bearings == fb.bearings).all()
    c = _sensor(8, **cfg).measure_still(pose, 5, 1.5)
    assert not all(np.array_equal(fa.bearings, fc.bearings) for fa, fc in zip(a, c, strict=True))


def test_one_still_frame_is_a_measure():
    pose = (1.0, -5.0, -0.2)
    cfg = dict(noise_deg=0.2, outlier_ratio=0.2, dropout_ratio=0.1)
    (still,) = _sensor(3, **cfg).measure_still(pose, 1, 2.0)
    single = _sensor(3, **cfg).measure(pose, 2.0)
    assert (still.ids == single.ids).all() and (still.bearings == single.bearings).all()


def test_wrong_matches_of_a_still_camera_persist_and_noise_is_redrawn():
    pose = (-2.0, -9.0, 0.3)
    sensor = _sensor(11, noise_deg=0.2, outlier_ratio=0.3)
    burst = sensor.measure_still(pose, 6, 0.0)
    truth = BearingSensor(sensor.world).measure(pose).bearings
    err = np.array([np.angle(np.exp(1j * (f.bearings - truth))) for f in burst])   # (6, n)
    wrong = np.abs(err) > np.radians(2.0)
    assert 5 <= np.count_nonzero(wrong[0]) <= 35          # about 30 % of 60
    assert (wrong == wrong[0]).all()                      # the same features in every frame
    spread = np.ptp(err[:, wrong[0]], axis=0)             # the same wrong bearing + noise
    assert spread.max() < np.radians(2.0)
    assert np.all(np.std(err, axis=0) > 0.0)              # noise redrawn per frame
    view = average_frames(burst)                          # averaging keeps them wrong
    assert np.count_nonzero(np.abs(_error(view, truth)) > np.radians(2.0)) == \
        np.count_nonzero(wrong[0])
    clean = sensor.measure_still(pose, 4, 0.0, outliers=False)
    assert all(np.max(np.abs(_error(f, truth))) < np.radians(1.5) for f in clean)


@pytest.mark.parametrize("frames", [0, -1, 2.5, True, "3"])
def test_a_burst_needs_a_positive_frame_count(frames):
    with pytest.raises(ValueError, match="frames"):
        _sensor(1, noise_deg=0.1).measure_still((0.0, -5.0, 0.0), frames)


# ----------------------------------------------------------------------------- simulator
def _sim_config(k, pose_deg=(-4.0, -14.0, -24.0), seed=5):
    return validate_config({"preset": "paper", "loop": {"initial_frames": k},
                            "transport": {"kind": "sim", "initial_pose": list(pose_deg),
                                          "seed": seed, "target_frames": k}})


@pytest.mark.parametrize("k", [1, 10])
def test_the_simulated_target_view_is_the_average_of_a_still_burst(k):
    cfg = _sim_config(k)
    transport = build_transport(cfg, SimClock())
    c1 = (-4.0, -14.0, math.radians(-24.0))
    world_ss, sensor_ss, _ = np.random.SeedSequence(5).spawn(3)
    sensor = BearingSensor(landmark_world(world_ss, cfg.transport.world, c1),
                           cfg.transport.sensor, np.random.default_rng(sensor_ss))
    want = average_frames(sensor.measure_still((0.0, 0.0, 0.0), k, 0.0, outliers=False))
    got = transport.target
    assert (got.ids == want.ids).all() and (got.bearings == want.bearings).all()
    assert SimTransport().target_frames == 10 and LoopConfig().initial_frames == 10


def test_the_floor_counts_the_frames_of_the_reference_views():
    c1 = (-8.0, -12.0, math.radians(-33.69))
    one = final_position_bound(_sim_config(1, seed=2), c1)
    ten = final_position_bound(_sim_config(10, seed=2), c1)
    assert one is not None and ten == pytest.approx(one / math.sqrt(10), rel=1e-9)


# ----------------------------------------------------------------------------- the loop
def _noisy(stamp, seq, rng):
    ids = np.arange(N_FEATURES)
    return BearingFrame.create(ids, np.linspace(-2.5, 2.5, N_FEATURES)
                               + SIGMA * rng.standard_normal(N_FEATURES), stamp=stamp, seq=seq)


def _arm(rig):
    """Step without frames until the base is ready (zeros commanded from then on)."""
    for _ in range(10):
        rig.step(frames=False)
        if rig.loop.feedback is not None and rig.loop.feedback.ready:
            return
    raise AssertionError("the base never became ready")


def test_the_initial_view_is_the_average_of_k_consecutive_frames():
    rig = Rig(ScriptedController(), initial_frames=4)
    rng = np.random.default_rng(0)
    _arm(rig)
    pushed = []
    for i in range(4):
        assert rig.loop.phases.phase is Phase.ARMING and rig.loop.initial is None
        pushed.append(_noisy(rig.clock.now(), 100 + i, rng))
        rig.source.push(pushed[-1])
        res = rig.step(frames=False)
    assert res.phase is Phase.BOOTSTRAP
    want = average_frames(pushed)
    assert (rig.loop.initial.bearings == want.bearings).all() and rig.loop.initial.seq == 103
    assert not (rig.loop.initial.bearings == pushed[-1].bearings).all()
    assert "average of 4 frames" in rig.loop.phases.history[-1].cause
    # the base is held at zero while the view is collected
    collecting = [c for c in rig.base.commands if c[0] < rig.loop.phases.history[-1].t]
    assert len(collecting) >= 3 and all(c[1:] == (0.0, 0.0) for c in collecting)


def test_a_stale_frame_restarts_the_collection():
    rig = Rig(ScriptedController(), initial_frames=3)
    rng = np.random.default_rng(1)
    _arm(rig)
    for i in range(2):
        rig.source.push(_noisy(rig.clock.now(), 10 + i, rng))
        rig.step(frames=False)
    for _ in range(5):                        # 0.5 s without frames: stale (0.35 s)
        rig.step(frames=False)
    assert rig.loop.initial_restarts == 1 and rig.loop.phases.phase is Phase.ARMING
    _assert_initial_is_the_average(rig, 3, 20, rng)
    assert rig.loop.own_counters()["initial_view_restarts"] == 1


def _assert_initial_is_the_average(rig, n, seq0, rng):
    """Push n fresh noisy frames (seq from seq0): the loop starts the run with their
    average as the initial view."""
    pushed = []
    for i in range(n):
        pushed.append(_noisy(rig.clock.now(), seq0 + i, rng))
        rig.source.push(pushed[-1])
        res = rig.step(frames=False)
    assert res.phase is Phase.BOOTSTRAP
    assert (rig.loop.initial.bearings == average_frames(pushed).bearings).all()


def test_a_frame_with_too_few_shared_features_restarts_the_collection():
    rig = Rig(ScriptedController(), initial_frames=3)
    _arm(rig)
    for seq in (1, 2):
        rig.source.push(frame(rig.clock.now(), seq=seq))
        rig.step(frames=False)
    rig.source.push(frame(rig.clock.now(), n=5, seq=3))
    rig.step(frames=False)
    assert rig.loop.initial_restarts == 1
    for seq in (4, 5):
        rig.source.push(frame(rig.clock.now(), seq=seq))
        assert rig.step(frames=False).phase is Phase.ARMING
    rig.source.push(frame(rig.clock.now(), seq=6))
    assert rig.step(frames=False).phase is Phase.BOOTSTRAP and rig.loop.initial.seq == 6


def test_garbage_frames_while_collecting_never_crash_the_loop():
    rig = Rig(ScriptedController(), initial_frames=12)
    rng = np.random.default_rng(2)
    _arm(rig)
    garbage = [
        "not a frame", None, 42, object(),
        BearingFrame(ids=np.arange(N_FEATURES), bearings=np.zeros(N_FEATURES), stamp=math.nan),
        BearingFrame(ids=np.arange(N_FEATURES), bearings=np.zeros(3), stamp=0.0),
        BearingFrame(ids=np.arange(N_FEATURES), bearings=np.full(N_FEATURES, np.nan),
                     stamp=0.0),
        BearingFrame(ids=np.zeros(N_FEATURES, int), bearings=np.zeros(N_FEATURES), stamp=0.0),
        BearingFrame(ids="abc", bearings=[1, 2, 3], stamp=0.0),
    ]
    good = []
    for i, g in enumerate(garbage):
        good.append(_noisy(rig.clock.now(), 50 + i, rng))
        rig.source.push(good[-1])
        rig.step(frames=False)
        if isinstance(g, BearingFrame) and not math.isnan(g.stamp):
            g = BearingFrame(ids=g.ids, bearings=g.bearings, stamp=rig.clock.now())
        rig.source.push(g)
        rig.step(frames=False)
        assert rig.loop.phases.phase is Phase.ARMING, g
    assert rig.loop.initial_restarts == 4      # the malformed frames with a finite stamp
    _assert_initial_is_the_average(rig, 12, 90, rng)


class _FlakyBase(FakeBase):
    """A fake base that reports not ready while ``unready`` is set."""

    unready = False

    def poll(self, now):
        fb = super().poll(now)
        return dataclasses.replace(fb, ready=False) if self.unready else fb


def test_a_base_no_longer_ready_restarts_the_collection():
    rig = Rig(ScriptedController(), initial_frames=3)
    rig.base = rig.loop.driver = _FlakyBase(arm_polls=2)
    _arm(rig)
    for seq in (1, 2):
        rig.source.push(frame(rig.clock.now(), seq=seq))
        rig.step(frames=False)
    rig.base.unready = True
    rig.source.push(frame(rig.clock.now(), seq=3))
    assert rig.step(frames=False).phase is Phase.ARMING and rig.loop.initial_restarts == 1
    rig.base.unready = False
    for seq in (4, 5, 6):
        rig.source.push(frame(rig.clock.now(), seq=seq))
        res = rig.step(frames=False)
    assert res.phase is Phase.BOOTSTRAP and rig.loop.initial.seq == 6
