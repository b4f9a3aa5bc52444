"""Rendered camera (hil_sim/render.py): geometry, ground truth, determinism, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.angles import wrap_array
from firmware_py.core.ports import CapturedFrame
from firmware_py.core.tensor import bearings_of_points
from firmware_py.vision.camera_model import CameraConfig, CameraModel
from hil_sim.config import RenderConfig, SceneConfig
from hil_sim.render import Post, RenderedCamera, Renderer, TexturedWorld, Wall


def one_post_world(x, z, radius=0.3):
    rng = np.random.default_rng(0)
    return TexturedWorld.make([Post(x, z, radius, 2.0)], [], rng)


def test_ground_truth_follows_the_bearing_convention():
    """Pixels on objects: the exact ray-cast world point has the pixel's bearing under
    NOTES §1 (theta = atan2(x_c, z_c)), from any pose."""
    cam = CameraModel(CameraConfig())
    r = Renderer(TexturedWorld.from_scene(SceneConfig(seed=3)), cam)
    rng = np.random.default_rng(1)
    uv = np.column_stack([rng.uniform(0, 639, 4000), rng.uniform(0, 479, 4000)])
    for pose in [(0.0, 0.0, 0.0), (0.7, -1.2, 0.9), (-1.0, 1.5, -2.8)]:
        obj, xyz = r.world_points(pose, uv)
        on = obj >= 0
        assert on.sum() > 500
        np.testing.assert_allclose(
            wrap_array(bearings_of_points(pose, xyz[on, :2]) - cam.bearings(uv[on])), 0.0,
            atol=1e-9)
        assert np.all(np.isnan(xyz[~on]))


@pytest.mark.parametrize("heading_deg, bearing_deg", [(0.0, 0.0), (30.0, 30.0), (-90.0, -90.0)])
def test_a_post_appears_where_its_bearing_says(heading_deg, bearing_deg):
    """A post at bearing b from the robot is drawn along image angle forward + b."""
    phi = math.radians(heading_deg)
    b = math.radians(bearing_deg)
    # place the post 3 m away at bearing b from a robot at the origin with heading phi
    fwd = np.array([-math.sin(phi), math.cos(phi)])
    right = np.array([math.cos(phi), math.sin(phi)])
    p = 3.0 * (math.cos(b) * fwd + math.sin(b) * right)
    cam = CameraModel(CameraConfig())
    r = Renderer(one_post_world(*p), cam, RenderConfig(blur_sigma=0.0))
    img = r.render((0.0, 0.0, phi)).image.astype(float)
    sky = RenderConfig().sky_level
    radius = 170.0          # above the floor, below the post top
    angles = np.radians(np.arange(-180.0, 180.0, 0.5))
    uv = np.rint(cam.pixel(angles, radius)).astype(int)
    on_post = img[uv[:, 1], uv[:, 0]] != sky
    centre = math.degrees(math.atan2(np.sin(angles[on_post]).mean(),
                                     np.cos(angles[on_post]).mean()))
    assert abs(centre - bearing_deg) < 1.0
    half_width = math.degrees(math.asin(0.3 / 3.0))
    assert on_post.sum() * 0.5 == pytest.approx(2 * half_width, abs=1.5)


def test_panorama_column_of_a_post():
    cam = CameraModel(CameraConfig(mode="panorama", width=720, height=200))
    p = 4.0 * np.array([math.sin(math.radians(45.0)), math.cos(math.radians(45.0))])
    r = Renderer(one_post_world(*p, radius=0.2), cam, RenderConfig(blur_sigma=0.0))
    img = r.render((0.0, 0.0, 0.0)).image
    row = img[100].astype(float)
    cols = np.flatnonzero(row != RenderConfig().sky_level)
    assert abs(cols.mean() - cam.column(math.radians(45.0))) < 1.5
    for proj in ("equirectangular", "cylindrical"):
        c = CameraModel(CameraConfig(mode="panorama", width=360, height=120, projection=proj))
        assert Renderer(one_post_world(0.0, 3.0), c).render((0, 0, 0)).image.shape == (120, 360)


def test_rendering_is_seeded_and_sensor_effects_vary():
    r = Renderer(TexturedWorld.from_scene(SceneConfig(seed=2)))
    a = r.render((0.2, -1.0, 0.3), np.random.default_rng(7))
    b = r.render((0.2, -1.0, 0.3), np.random.default_rng(7))
    c = r.render((0.2, -1.0, 0.3), np.random.default_rng(8))
    np.testing.assert_array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image) and a.gain != c.gain
    clean = r.render((0.2, -1.0, 0.3))
    assert clean.gain == 1.0 and clean.offset == 0.0
    assert a.image.shape == (480, 640) and a.image.dtype == np.uint8
    # outside the usable ring the image is the unused level
    assert clean.image[240, 320] == RenderConfig().outside_level


def test_worlds_are_seeded():
    w1 = TexturedWorld.from_scene(SceneConfig(seed=5))
    w2 = TexturedWorld.from_scene(SceneConfig(seed=5))
    assert w1.posts == w2.posts
    np.testing.assert_array_equal(w1.textures[0], w2.textures[0])
    assert TexturedWorld.from_scene(SceneConfig(seed=6)).posts != w1.posts
    assert all(math.hypot(p.x, p.z) >= 2.5 for p in w1.posts)


def test_bad_input():
    r = Renderer(one_post_world(0.0, 3.0))
    with pytest.raises(ValueError, match="not finite"):
        r.render((math.nan, 0.0, 0.0))
    with pytest.raises(ValueError):
        TexturedWorld.make([], [], np.random.default_rng(0))
    with pytest.raises(ValueError):
        TexturedWorld.make([Post(0, 3, -0.1, 2.0)], [], np.random.default_rng(0))
    with pytest.raises(ValueError):
        TexturedWorld.make([], [Wall(1, 1, 1, 1, 2.0)], np.random.default_rng(0))
    with pytest.raises(ValueError):
        Renderer(one_post_world(0, 3), config=RenderConfig(elevation_min=0.5,
                                                            elevation_max=0.2))
    with pytest.raises(ValueError):
        RenderedCamera(r, lambda: (0, 0, 0), period=0.0)


def test_rendered_camera_paces_frames_on_the_loop_clock():
    now = [0.0]
    pose = [(0.0, 0.0, 0.0)]
    cam = RenderedCamera(Renderer(one_post_world(0.0, 3.0)), lambda: pose[0],
                         clock=lambda: now[0], period=0.1, rng=np.random.default_rng(0))
    f1 = cam.grab()
    assert isinstance(f1, CapturedFrame) and f1.stamp == 0.0 and f1.seq == 1
    now[0] = 0.05
    assert cam.grab() is None
    now[0] = 0.1
    pose[0] = (0.0, 0.0, math.pi / 2)
    f2 = cam.grab()
    assert f2.seq == 2 and f2.stamp == 0.1 and not np.array_equal(f1.image, f2.image)
