"""Landmark world and bearing sensor: seeded, exact without noise, imperfections as configured."""

import math

import numpy as np
import pytest

from firmware_py.core.angles import wrap_array
from firmware_py.core.frames import BearingFrame
from firmware_py.core.tensor import bearings_of_points
from hil_sim.config import PAPER_SCENE, ROOM_SCENE, SensorConfig, WorldConfig
from hil_sim.sensor import BearingSensor
from hil_sim.world import LandmarkWorld, distance_to_polyline


def test_random_world_is_seeded_and_in_annulus():
    a = LandmarkWorld.random(np.random.default_rng(7), PAPER_SCENE)
    b = LandmarkWorld.random(np.random.default_rng(7), PAPER_SCENE)
    c = LandmarkWorld.random(np.random.default_rng(8), PAPER_SCENE)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    r = np.hypot(a.points[:, 0], a.points[:, 1])
    assert len(a) == 100 and r.min() >= 10.0 and r.max() <= 30.0
    np.testing.assert_array_equal(a.ids, np.arange(100))


def test_random_world_keeps_clear_of_the_path():
    path = [(-8.0, -12.0), (0.0, 0.0)]
    cfg = WorldConfig(landmarks=300, min_radius=0.0, max_radius=15.0, clearance=2.0)
    w = LandmarkWorld.random(np.random.default_rng(1), cfg, path=path)
    assert distance_to_polyline(w.points, np.array(path)).min() >= 2.0
    # without the keep-out zone the same annulus does put points near the path
    cfg0 = cfg.model_copy(update={"clearance": 0.0})
    w0 = LandmarkWorld.random(np.random.default_rng(1), cfg0, path=path)
    assert distance_to_polyline(w0.points, np.array(path)).min() < 2.0


def test_room_scene_scale():
    w = LandmarkWorld.random(np.random.default_rng(3), ROOM_SCENE, path=[(-0.55, -1.35), (0, 0)])
    r = np.hypot(*w.points.T)
    assert r.min() >= 1.5 and r.max() <= 6.0


def test_distance_to_polyline():
    d = distance_to_polyline([(0.0, 1.0), (2.0, 0.0), (-1.0, 0.0)], [(0.0, 0.0), (1.0, 0.0)])
    np.testing.assert_allclose(d, [1.0, 1.0, 1.0])
    np.testing.assert_allclose(distance_to_polyline([(3.0, 4.0)], [(0.0, 0.0)]), [5.0])


def test_world_bad_input():
    with pytest.raises(ValueError):
        LandmarkWorld.from_points([[0.0, math.nan]])
    with pytest.raises(ValueError):
        LandmarkWorld.from_points(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        LandmarkWorld(np.zeros((2, 2)), [1, 1])
    with pytest.raises(ValueError):
        WorldConfig(min_radius=5.0, max_radius=2.0)
    with pytest.raises(ValueError):
        WorldConfig(landmarks=0)
    with pytest.raises(TypeError):
        LandmarkWorld.random(np.random.RandomState(0))
    with pytest.raises(ValueError):  # cannot fit: the keep-out zone covers the whole annulus
        LandmarkWorld.random(np.random.default_rng(0),
                             WorldConfig(landmarks=10, min_radius=0.0, max_radius=1.0,
                                         clearance=5.0), max_tries=3)


def world():
    return LandmarkWorld.random(np.random.default_rng(11), PAPER_SCENE, path=[(-4, -14), (0, 0)])


def test_noise_free_sensor_is_exact():
    w = world()
    pose = (-4.0, -14.0, math.radians(-24))
    f = BearingSensor(w).measure(pose, stamp=1.25)
    assert isinstance(f, BearingFrame) and f.stamp == 1.25 and f.seq == 1
    np.testing.assert_array_equal(f.ids, w.ids)
    ref = bearings_of_points(pose, w.points)
    np.testing.assert_allclose(f.bearings, np.pi - np.mod(np.pi - ref, 2 * np.pi), atol=1e-15)


def test_noise_statistics_and_seeding():
    w = world()
    cfg = SensorConfig(noise_deg=0.5)
    pose = (1.0, -5.0, 0.3)
    ref = bearings_of_points(pose, w.points)
    errs = []
    s = BearingSensor(w, cfg, np.random.default_rng(5))
    for _ in range(40):
        f = s.measure(pose)
        errs.append(np.angle(np.exp(1j * (f.bearings - ref))))
    e = np.degrees(np.concatenate(errs))
    assert abs(e.mean()) < 0.05 and 0.45 < e.std() < 0.55
    f1 = BearingSensor(w, cfg, np.random.default_rng(9)).measure(pose)
    f2 = BearingSensor(w, cfg, np.random.default_rng(9)).measure(pose)
    np.testing.assert_array_equal(f1.bearings, f2.bearings)


def test_outliers_are_wrong_matches_at_the_configured_ratio():
    w = LandmarkWorld.random(np.random.default_rng(2),
                             PAPER_SCENE.model_copy(update={"landmarks": 2000}))
    pose = (0.0, -10.0, 0.0)
    s = BearingSensor(w, SensorConfig(noise_deg=0.1, outlier_ratio=0.2), np.random.default_rng(4))
    f = s.measure(pose)
    err = np.degrees(np.abs(wrap_array(f.bearings - bearings_of_points(pose, w.points))))
    wrong = err > 2.0
    assert len(f) == 2000
    assert 0.17 < wrong.mean() < 0.23
    # outliers=False: noise only
    g = s.measure(pose, outliers=False)
    err = np.degrees(np.abs(wrap_array(g.bearings - bearings_of_points(pose, w.points))))
    assert err.max() < 1.0


def test_dropouts_and_range():
    w = LandmarkWorld.from_points([(0.0, 5.0), (0.0, 20.0), (3.0, 0.0), (0.0, 0.5)],
                                  ids=[10, 11, 12, 13])
    f = BearingSensor(w, SensorConfig(max_range=10.0, min_range=1.0)).measure((0.0, 0.0, 0.0))
    np.testing.assert_array_equal(f.ids, [10, 12])
    np.testing.assert_allclose(f.bearings, [0.0, math.pi / 2])
    big = LandmarkWorld.random(np.random.default_rng(0),
                               PAPER_SCENE.model_copy(update={"landmarks": 1000}))
    s = BearingSensor(big, SensorConfig(dropout_ratio=0.3), np.random.default_rng(1))
    n = len(s.measure((0.0, 0.0, 0.0)))
    assert 650 < n < 750


def test_sensor_bad_input():
    w = world()
    with pytest.raises(ValueError):
        BearingSensor(w, SensorConfig(noise_deg=0.2))          # noisy without an rng
    with pytest.raises(TypeError):
        BearingSensor(w.points)
    with pytest.raises(ValueError):
        SensorConfig(outlier_ratio=1.0)
    with pytest.raises(ValueError):
        SensorConfig(noise_deg=-0.1)
    with pytest.raises(ValueError):
        SensorConfig(noise=0.1)
    s = BearingSensor(w)
    for bad in [(0.0, math.nan, 0.0), (1.0, 2.0), "abc"]:
        with pytest.raises(ValueError):
            s.measure(bad)
