"""Rendered camera: omnidirectional images (or panoramas) of a textured world.

The world (`TexturedWorld`) is made of vertical objects standing on a plain floor:
textured posts (vertical cylinders) and textured wall segments. Textures are drawn
with OpenCV (random rectangles, discs, lines, polygons; seeded), stored in one atlas
with a small mipmap pyramid, and projected into the image by `cv2.remap`.

Geometry: the camera is central, at height `camera_height` (m) above the floor at the
robot pose (x, z, phi) of NOTES §1. A pixel's bearing comes from the firmware's
`CameraModel` (the calibration of the simulated camera); its elevation from the
radial model of `RenderConfig` (omni: elevation linear in the radius over the usable
ring; panorama: linear in the row for equirectangular, tan(elevation) linear in the
row for cylindrical). Because every object is a vertical extrusion, a ray's hit depends
only on its azimuth: each render casts a fine table of azimuths (`azimuth_samples`)
exactly against every object and interpolates distance and texture coordinate per
pixel. `world_points` casts exact rays for any pixels: the ground truth of tests.

Sensor effects (seeded by the numpy `Generator` passed to `render`): exposure gain and
offset, Gaussian blur, Gaussian pixel noise.

Camera side of the simulator (docs/vision.md, "Rendered camera"): `RenderedCamera` (a frame
grabber rendering a pose callable on the loop's clock) and `teach_rendered`; the app wires
them to the vision front end and the loop (`firmware_py.app.rendered`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from firmware_py.core.angles import wrap_array
from firmware_py.core.ports import CapturedFrame, DriverError, FrameGrabber
from firmware_py.vision.camera_model import CameraConfig, CameraModel
from hil_sim.config import RenderConfig, SceneConfig


@dataclass(frozen=True)
class Post:
    """A vertical textured cylinder: centre (x, z) m, radius m, height m."""

    x: float
    z: float
    radius: float
    height: float


@dataclass(frozen=True)
class Wall:
    """A vertical textured segment from (x0, z0) to (x1, z1), m, of a height, m."""

    x0: float
    z0: float
    x1: float
    z1: float
    height: float

    @property
    def length(self) -> float:
        return math.hypot(self.x1 - self.x0, self.z1 - self.z0)


def draw_texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random grey texture (height, width) uint8 drawn with OpenCV primitives."""
    img = np.full((height, width), int(rng.integers(60, 196)), np.uint8)
    area = width * height
    for _ in range(max(4, area // 900)):
        kind = int(rng.integers(0, 4))
        c = int(rng.integers(0, 256))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        s = int(rng.integers(4, 26))
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + s, y + int(rng.integers(4, 26))), c, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), max(2, s // 2), c, -1, lineType=cv2.LINE_AA)
        elif kind == 2:
            pts = np.array([[x, y], [x + s, y + int(rng.integers(-s, s + 1))],
                            [x + int(rng.integers(-s, s + 1)), y + s]], np.int32)
            cv2.fillPoly(img, [pts], c, lineType=cv2.LINE_AA)
        else:
            cv2.line(img, (x, y), (x + int(rng.integers(-2 * s, 2 * s + 1)),
                                   y + int(rng.integers(-2 * s, 2 * s + 1))), c,
                     int(rng.integers(1, 4)), lineType=cv2.LINE_AA)
    return img


_PAD = 4  # texels of padding around each texture in the atlas


@dataclass
class TexturedWorld:
    """Posts and walls with their textures (packed in a mipmapped atlas)."""

    posts: list[Post]
    walls: list[Wall]
    textures: list[np.ndarray]          # one per object: posts first, then walls
    resolution: float                   # texels per metre
    _atlas: list[np.ndarray] = field(default_factory=list, repr=False)
    _offsets: np.ndarray = field(default=None, repr=False)  # (n_obj, 2) atlas (x, y) origin

    def __post_init__(self):
        n = len(self.posts) + len(self.walls)
        if n == 0:
            raise ValueError("a textured world needs at least one post or wall")
        if len(self.textures) != n:
            raise ValueError(f"{len(self.textures)} textures for {n} objects")
        for p in self.posts:
            if not (p.radius > 0 and p.height > 0 and math.isfinite(p.x + p.z)):
                raise ValueError(f"bad post {p}")
        for w in self.walls:
            if not (w.length > 0 and w.height > 0):
                raise ValueError(f"bad wall {w}")
        self._build_atlas()

    @property
    def n_objects(self) -> int:
        return len(self.posts) + len(self.walls)

    def heights(self) -> np.ndarray:
        return np.array([o.height for o in (*self.posts, *self.walls)])

    def _build_atlas(self) -> None:
        padded = []
        for i, tex in enumerate(self.textures):
            mode = cv2.BORDER_WRAP if i < len(self.posts) else cv2.BORDER_REFLECT
            t = cv2.copyMakeBorder(tex, 0, 0, _PAD, _PAD, mode)
            padded.append(cv2.copyMakeBorder(t, _PAD, _PAD, 0, 0, cv2.BORDER_REFLECT))
        # pack in columns of bounded height (remap needs coordinates < 32767)
        col_h = 4096
        offsets, x, y, colw, width = [], 0, 0, 0, 0
        for t in padded:
            h, w = t.shape
            if y + h > col_h and y > 0:
                x, y, colw = x + colw, 0, 0
            offsets.append((x + _PAD, y + _PAD))
            y += h
            colw = max(colw, w)
            width = max(width, x + colw)
        height = max(min(col_h, sum(t.shape[0] for t in padded)),
                     max(t.shape[0] for t in padded))
        atlas = np.zeros((height + 8, width + 8), np.uint8)
        for (ox, oy), t in zip(offsets, padded, strict=True):
            atlas[oy - _PAD:oy - _PAD + t.shape[0], ox - _PAD:ox - _PAD + t.shape[1]] = t
        self._offsets = np.array(offsets, dtype=np.float64)
        self._atlas = [atlas]
        for _ in range(3):
            self._atlas.append(cv2.pyrDown(self._atlas[-1]))

    @staticmethod
    def make(posts: list[Post], walls: list[Wall], rng: np.random.Generator,
             resolution: float = 120.0) -> "TexturedWorld":
        """Draw a random texture for each object."""
        tex = []
        for p in posts:
            tex.append(draw_texture(rng, max(8, int(math.ceil(2 * math.pi * p.radius
                                                              * resolution))),
                                    max(8, int(math.ceil(p.height * resolution)))))
        for w in walls:
            tex.append(draw_texture(rng, max(8, int(math.ceil(w.length * resolution))),
                                    max(8, int(math.ceil(w.height * resolution)))))
        return TexturedWorld(list(posts), list(walls), tex, float(resolution))

    @staticmethod
    def room(rng: np.random.Generator, *, half_size: float = 6.0, posts: int = 10,
             min_radius: float = 2.5, max_radius: float = 5.0, height: float = 2.5,
             resolution: float = 120.0) -> "TexturedWorld":
        """A square room of 4 textured walls (half size m) with `posts` textured posts
        at 2-D distance min_radius..max_radius (m) from the target (the origin)."""
        h = float(half_size)
        walls = [Wall(-h, h, h, h, height), Wall(h, h, h, -h, height),
                 Wall(h, -h, -h, -h, height), Wall(-h, -h, -h, h, height)]
        pts: list[Post] = []
        tries = 0
        while len(pts) < posts and tries < 10000:
            tries += 1
            r = float(rng.uniform(min_radius, max_radius))
            a = float(rng.uniform(-math.pi, math.pi))
            x, z = r * math.sin(a), r * math.cos(a)
            rad = float(rng.uniform(0.1, 0.22))
            if abs(x) > h - 0.5 or abs(z) > h - 0.5:
                continue
            if any(math.hypot(x - q.x, z - q.z) < rad + q.radius + 0.3 for q in pts):
                continue
            pts.append(Post(x, z, rad, height))
        return TexturedWorld.make(pts, walls, rng, resolution)

    # ----------------------------------------------------------------- ray casting
    def cast(self, x: float, z: float, dirs: np.ndarray):
        """Exact 2-D ray cast from (x, z) along unit directions dirs (n, 2) = (dX, dZ).

        Returns (obj, dist, s): nearest object index (-1: none), distance (m, inf: none)
        and texture abscissa on it (m: arc length around a post from its +X side
        counter-clockwise in (X, Z), or length along a wall from (x0, z0))."""
        dirs = np.asarray(dirs, dtype=float).reshape(-1, 2)
        n = dirs.shape[0]
        best = np.full(n, np.inf)
        obj = np.full(n, -1, np.int64)
        s_best = np.zeros(n)
        for i, p in enumerate(self.posts):
            cx, cz = p.x - x, p.z - z
            b = dirs[:, 0] * cx + dirs[:, 1] * cz
            c = cx * cx + cz * cz - p.radius * p.radius
            disc = b * b - c
            with np.errstate(invalid="ignore"):
                t = b - np.sqrt(disc)
            hit = (disc >= 0) & (t > 1e-9) & (t < best)
            if np.any(hit):
                th = t[hit]
                hx = dirs[hit, 0] * th - cx
                hz = dirs[hit, 1] * th - cz
                best[hit] = th
                obj[hit] = i
                s_best[hit] = np.mod(np.arctan2(hz, hx), 2 * math.pi) * p.radius
        base = len(self.posts)
        for i, w in enumerate(self.walls):
            ex, ez = w.x1 - w.x0, w.z1 - w.z0
            ax, az = w.x0 - x, w.z0 - z
            den = dirs[:, 0] * (-ez) - dirs[:, 1] * (-ex)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (ax * (-ez) - az * (-ex)) / den
                sp = (dirs[:, 0] * az - dirs[:, 1] * ax) / den
            hit = (np.abs(den) > 1e-12) & (t > 1e-9) & (sp >= 0) & (sp <= 1) & (t < best)
            if np.any(hit):
                best[hit] = t[hit]
                obj[hit] = base + i
                s_best[hit] = sp[hit] * w.length
        return obj, best, s_best

    @classmethod
    def from_scene(cls, scene: SceneConfig, resolution: float = 120.0) -> "TexturedWorld":
        """The room of a `SceneConfig` (seeded), textured at ``resolution`` texels/m."""
        return cls.room(np.random.default_rng(scene.seed), half_size=scene.half_size,
                        posts=scene.posts, min_radius=scene.min_radius,
                        max_radius=scene.max_radius, height=scene.height,
                        resolution=resolution)



def _sample(image: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear samples of `image` at float coordinates (mx, my) (1-D), via cv2.remap
    (maps folded into rows of 1024 because remap limits both sides to < 32767)."""
    n = mx.size
    rows = -(-n // 1024)
    bx = np.zeros(rows * 1024, np.float32)
    by = np.zeros(rows * 1024, np.float32)
    bx[:n], by[:n] = mx, my
    got = cv2.remap(image, bx.reshape(rows, 1024), by.reshape(rows, 1024), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return got.reshape(-1)[:n]


def _world_dirs(phi: float, theta: np.ndarray) -> np.ndarray:
    """World directions (dX, dZ) of bearings theta (rad) from a robot with heading phi."""
    fwd = np.array([-math.sin(phi), math.cos(phi)])
    right = np.array([math.cos(phi), math.sin(phi)])
    return np.cos(theta)[:, None] * fwd + np.sin(theta)[:, None] * right


@dataclass(frozen=True)
class RenderedImage:
    """A rendered frame: image (height, width) uint8, the pose (x, z, phi) and the
    exposure (gain, offset) it was rendered with."""

    image: np.ndarray
    pose: tuple[float, float, float]
    gain: float
    offset: float


class Renderer:
    """Renders a `TexturedWorld` through a `CameraModel` (see the module docstring)."""

    def __init__(self, world: TexturedWorld, camera: CameraModel | CameraConfig | None = None,
                 config: RenderConfig | None = None):
        self.world = world
        if camera is None or isinstance(camera, CameraConfig):
            camera = CameraModel(camera)
        self.camera = camera
        self.config = config or RenderConfig()
        c = self.config
        if c.elevation_max <= c.elevation_min:
            raise ValueError("render elevation_max must exceed elevation_min")
        w, h = camera.size
        vv, uu = np.mgrid[0:h, 0:w]
        uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(float)
        usable = camera.usable(uv)
        self._pix = np.flatnonzero(usable)
        uvu = uv[usable]
        self._theta = camera.bearings(uvu)
        el, del_dpx, px_per_rad = self._elevation(uvu)
        self._tan_el = np.tan(el).astype(np.float32)
        footprint_px = del_dpx / np.cos(el) ** 2  # d(tan el)/d(px)
        # mipmap footprint per metre of distance: max(d * footprint_px, d / px_per_rad)
        self._foot_per_m = (world.resolution * np.maximum(footprint_px, 1.0 / np.maximum(
            px_per_rad, 1e-9))).astype(np.float32)
        # heights by object index + 1 (index 0: no object, never "on" an object)
        self._heights_ext = np.concatenate([[-1.0], world.heights()]).astype(np.float32)
        # constant per camera: each pixel's place in the azimuth table of `render`
        n = self.config.azimuth_samples
        f = (wrap_array(self._theta) + math.pi) * (n / (2 * math.pi))
        self._i0 = np.clip(np.floor(f).astype(np.int64), 0, n - 1)
        a = f - self._i0
        self._a = a.astype(np.float32)
        self._a_nearest = (a >= 0.5).astype(np.float32)
        self._nearest = np.where(a < 0.5, self._i0, self._i0 + 1)
        self._background = np.where(self._tan_el < 0, np.float32(self.config.floor_level),
                                    np.float32(self.config.sky_level)).astype(np.float32)

    # ------------------------------------------------------------------ geometry
    def _elevation(self, uv: np.ndarray):
        """Elevation (rad) of pixels, d(elevation)/d(px) and the tangential px per rad."""
        cam, c = self.camera.config, self.config
        span = c.elevation_max - c.elevation_min
        if cam.mode == "omni":
            u0, v0 = cam.centre
            r = np.hypot(uv[:, 0] - u0, uv[:, 1] - v0)
            lo, hi = cam.ring
            f = (r - lo) / (hi - lo)
            if not c.elevation_outward:
                f = 1.0 - f
            el = c.elevation_min + f * span
            return el, np.full(r.shape, span / (hi - lo)), np.maximum(r, 1.0)
        lo, hi = cam.rows
        f = (hi - uv[:, 1]) / (hi - lo)          # top row = highest elevation
        px_rad = np.full(f.shape, cam.width / cam.fov)
        if cam.projection == "equirectangular":
            return c.elevation_min + f * span, np.full(f.shape, span / (hi - lo)), px_rad
        t0, t1 = math.tan(c.elevation_min), math.tan(c.elevation_max)
        tan_el = t0 + f * (t1 - t0)
        el = np.arctan(tan_el)
        return el, (t1 - t0) / (hi - lo) * np.cos(el) ** 2, px_rad

    def world_points(self, pose, uv):
        """Ground truth of pixels uv (n, 2) seen from pose (x, z, phi): (obj, xyz) with obj
        the object index (-1: floor, sky or outside the usable image) and xyz (n, 3) the
        world point (X, Z, height) in m (NaN when obj == -1). Exact ray casts."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        x, z, phi = (float(p) for p in pose)
        theta = self.camera.bearings(uv)
        el, _, _ = self._elevation(uv)
        obj, d, _ = self.world.cast(x, z, _world_dirs(phi, theta))
        y = self.config.camera_height + d * np.tan(el)
        ok = (obj >= 0) & self.camera.usable(uv)
        ok &= (y >= 0) & (y <= np.where(obj >= 0, self._heights_ext[obj + 1], 0))
        dirs = _world_dirs(phi, theta)
        xyz = np.full((uv.shape[0], 3), np.nan)
        xyz[ok, 0] = x + dirs[ok, 0] * d[ok]
        xyz[ok, 1] = z + dirs[ok, 1] * d[ok]
        xyz[ok, 2] = y[ok]
        return np.where(ok, obj, -1), xyz

    # ------------------------------------------------------------------ rendering
    def render(self, pose, rng: np.random.Generator | None = None) -> RenderedImage:
        """Render the image seen from pose (x, z, phi) (m, m, rad). With `rng`, exposure,
        blur and noise are drawn from it; without, the clean image is returned."""
        x, z, phi = (float(p) for p in pose)
        if not all(math.isfinite(p) for p in (x, z, phi)):
            raise ValueError(f"render pose is not finite: {pose!r}")
        c, world = self.config, self.world
        n = c.azimuth_samples
        tab_theta = -math.pi + 2 * math.pi * np.arange(n + 1) / n
        obj_t, d_t, s_t = world.cast(x, z, _world_dirs(phi, tab_theta))
        # per table interval: interpolate only within one object and not across a post's
        # texture seam; elsewhere take the nearest table entry
        interp_t = (obj_t[:-1] == obj_t[1:]) & (obj_t[:-1] >= 0) & (
            np.abs(s_t[1:] - s_t[:-1]) <= 0.5)
        d_t = np.where(obj_t >= 0, d_t, 0.0).astype(np.float32)   # no inf in the arithmetic
        s_t = s_t.astype(np.float32)
        i0 = self._i0
        a = np.where(interp_t[i0], self._a, self._a_nearest)
        obj = obj_t[self._nearest]
        d0, s0 = d_t[i0], s_t[i0]
        d = d0 + a * (d_t[i0 + 1] - d0)
        s = s0 + a * (s_t[i0 + 1] - s0)
        # height of the hit (no object: d = 0, y = camera height, never on an object)
        y = np.float32(c.camera_height) + d * self._tan_el
        on_obj = (y >= 0) & (y <= self._heights_ext[obj + 1])
        w, h = self.camera.size
        img = np.full(h * w, c.outside_level, np.float32)
        vals = self._background.copy()
        if np.any(on_obj):
            idx = np.flatnonzero(on_obj)
            res = world.resolution
            oo = obj[idx]
            tx = world._offsets[oo, 0].astype(np.float32) + s[idx] * np.float32(res) - 0.5
            ty = (world._offsets[oo, 1].astype(np.float32)
                  + (self._heights_ext[oo + 1] - y[idx]) * np.float32(res) - 0.5)
            foot = d[idx] * self._foot_per_m[idx]
            level = np.clip(np.floor(np.log2(np.maximum(foot, 1.0))), 0, 3).astype(np.int8)
            for lv in range(4):
                sel = level == lv
                if not np.any(sel):
                    continue
                sc = np.float32(0.5 ** lv)
                vals[idx[sel]] = _sample(world._atlas[lv], (tx[sel] + 0.5) * sc - 0.5,
                                         (ty[sel] + 0.5) * sc - 0.5)
        img[self._pix] = vals
        img = img.reshape(h, w)
        gain, offset = 1.0, 0.0
        if rng is not None:
            gain = float(rng.uniform(*c.exposure_gain))
            offset = float(rng.uniform(*c.exposure_offset))
            img = img * np.float32(gain) + np.float32(offset)
            if c.blur_sigma > 0:
                img = cv2.GaussianBlur(img, (0, 0), c.blur_sigma)
            if c.noise_std > 0:
                img += np.float32(c.noise_std) * rng.standard_normal(img.shape, np.float32)
        elif c.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), c.blur_sigma)
        out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return RenderedImage(out, (x, z, phi), gain, offset)


class RenderedCamera(FrameGrabber):
    """A frame grabber that renders the current true pose (for `tt1d hil --camera rendered`).

    pose_fn: () -> (x, z, phi) (m, m, rad) of the simulated robot, or None while it is not
    known yet (no frame then); clock: () -> s (the loop's clock: frames are stamped with
    it); period: s between frames on that clock (frames are rendered on demand, at most
    once per period). `grab()` returns a `drivers.camera.CapturedFrame` or None (no new
    frame yet); it raises `DriverError` when `pose_fn` fails or returns a non-finite pose
    (the bearing source reports ``camera_error``, the loop holds)."""

    def __init__(self, renderer: Renderer, pose_fn, *, rng: np.random.Generator | None = None,
                 clock=time.monotonic, period: float = 0.1):
        if not (math.isfinite(period) and period > 0):
            raise ValueError("rendered camera period must be a finite number > 0 s")
        self.renderer = renderer
        self.pose_fn = pose_fn
        self.rng = rng
        self.clock = clock
        self.period = float(period)
        self._next = -math.inf
        self._seq = 0

    def grab(self) -> CapturedFrame | None:
        now = float(self.clock())
        if now < self._next:
            return None
        try:
            pose = self.pose_fn()
        except Exception as exc:  # a broken pose feed is a broken camera
            raise DriverError(f"rendered camera: pose source failed: "
                              f"{type(exc).__name__}: {exc}") from exc
        if pose is None:
            return None
        try:
            frame = self.renderer.render(pose, self.rng)
        except (TypeError, ValueError) as exc:
            raise DriverError(f"rendered camera: cannot render pose {pose!r}: {exc}") from exc
        self._next = now + self.period
        self._seq += 1
        return CapturedFrame(image=frame.image, stamp=now, seq=self._seq)

    def close(self) -> None:
        """Nothing to release."""


def teach_rendered(renderer: Renderer, frontend, rng: np.random.Generator | None = None,
                   frames: int = 3, pose=(0.0, 0.0, 0.0)):
    """Teach by showing in the simulator: `frames` rendered frames at `pose` (the target,
    default the origin) -> `Frontend.teach` -> a `TargetView`."""
    return frontend.teach([renderer.render(pose, rng).image for _ in range(int(frames))])
