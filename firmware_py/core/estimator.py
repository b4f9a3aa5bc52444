"""The online estimator of a homing run: tensor estimates until the baseline is long enough,
then resection of the current view against the fixed initial and target views.

`OnlineEstimator` is what the loop calls for every new frame ((theta1, theta2, theta3) in,
`TensorEstimate` out; the tensor's single home stays `firmware_py.core.tensor`):

1. **baseline**: `tensor.estimate_tensor` on the triplets. The estimate is passed on as
   untrustworthy (the controller keeps its bootstrap motion) until the start parallax of
   the last `baseline_window` trustworthy estimates (`start_parallax`, about noise /
   parallax) has a median <= `baseline_parallax_ratio`. Then the geometry of the initial
   view in the target frame is fixed from them (`tensor_pose.recover_geometry`: phi1 and
   the target's direction in view 1; circular medians over the window), |t1| = 1.
2. **resection**: every frame, the triplets are triangulated from views 1 and 3
   (`resection.triangulate`) and the current view is resected (`resection.resect`). The
   result is handed on as the metric tensor (eq. 3) of the two poses, unit norm, with its
   sign known, phi1 and t1 attached (`TensorEstimate.phi1`, `.t1`): the controller's
   laws run on it unchanged. Unlike a per-frame tensor estimate it stays well posed at the
   target (docs/estimation.md, "Resection"). Frames `keyframe_spacing` apart are kept
   (`keyframes` of them) and the initial view's geometry is refined on them
   (`resection.refine_initial_view`) each time one is added; the frame is then resected
   again with the refined geometry, so every estimate is self-consistent.

Deterministic given the rng. With `EstimationConfig.resection` False, step 1 only (the
paper's use of the raw estimate).

The arithmetic is compiled (numba, cached on disk: docs/estimation.md, "Compiled
kernels"); constructing an estimator runs every kernel once (`warm_up`), so the JIT or
cache-load cost is paid before the first cycle. Scratch buffers are sized by
`EstimationConfig.max_triplets` at construction.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import replace
from typing import Protocol

import numpy as np

from firmware_py.core import tensor_kernels, tensor_pose, views
from firmware_py.core.angles import wrap, wrap_array
from firmware_py.core.resection import (
    Keyframe,
    ResectionWorkspace,
    initial_view_covariance,
    refine_initial_view,
    resect_frame,
)
from firmware_py.core.tensor import (
    EstimationConfig,
    TensorError,
    TensorEstimate,
    bearing_array,
    checked_bearings,
    estimate_tensor,
    make_workspace,
    metric_tensor,
    stream_key,
    target_in_camera,
)

__all__ = ["Estimator", "MetricEstimator", "OnlineEstimator", "start_parallax", "warm_up"]


class Estimator(Protocol):
    """What the firmware loop calls for every new frame (`OnlineEstimator`)."""

    def __call__(self, theta1: np.ndarray, theta2: np.ndarray,
                 theta3: np.ndarray) -> TensorEstimate:
        """The estimate from matched bearings of the initial, current and target views
        (rad, one per triplet); raises (e.g. `TensorError`) when there is none."""

    def reset(self) -> None:
        """Forget the last run (a new initial view)."""


class MetricEstimator:
    """An `Estimator` that ignores the bearings and returns the metric tensor (eq. 3) of
    the initial pose ``c1`` and ``pose()`` (x m, z m, phi rad): ground truth for
    simulations. Stateless. Construction loads the compiled triplet join the loop calls
    every cycle (`views.warm_up`)."""

    def __init__(self, c1: tuple[float, float, float],
                 pose: Callable[[], tuple[float, float, float]]):
        self.c1 = tuple(float(p) for p in c1)
        self.pose = pose
        views.warm_up()

    def __call__(self, theta1, theta2, theta3) -> TensorEstimate:
        return TensorEstimate.from_metric(metric_tensor(self.c1, self.pose()))

    def reset(self) -> None:
        """Nothing to forget."""


def start_parallax(estimate: TensorEstimate) -> float:
    """How short the baseline between the initial and the current view still is, in [0, 1]:
    sqrt(2) sigma / spread, sigma the estimate's robust residual scale (rad) and spread the
    robust scale (1.4826 MAD) of the inliers' bearing differences theta2 - theta1 about
    their median (a pure rotation moves every bearing alike). About 1 with no baseline,
    about noise / parallax after; rotation-invariant, scale-free. 0 for exact data (no
    residual scale); 1 with fewer than 5 inliers."""
    th1 = np.asarray(estimate.theta1, dtype=float).reshape(-1)
    th2 = np.asarray(estimate.theta2, dtype=float).reshape(-1)
    mask = np.asarray(estimate.inliers, dtype=bool).reshape(-1)
    try:
        sigma = float(estimate.info.get("sigma_rad", 0.0))
    except (AttributeError, TypeError, ValueError):
        sigma = 0.0
    if th1.size == 0 or th1.size != th2.size or mask.size != th1.size:
        return 0.0
    if not (math.isfinite(sigma) and sigma > 0.0):
        return 0.0
    spread = tensor_kernels.bearing_spread(np.ascontiguousarray(th1), np.ascontiguousarray(th2),
                                           np.ascontiguousarray(mask), th1.size,
                                           np.empty((2, th1.size)))
    if not spread > 0.0:            # fewer than 5 inliers (-1), or no spread at all
        return 1.0
    return float(min(1.0, math.sqrt(2.0) * sigma / spread))


def _circular_median(angles: list[float]) -> float:
    """The sample angle minimising the summed absolute wrapped deviation, rad."""
    a = np.asarray(angles, dtype=float)
    dev = np.abs(wrap_array(a[:, None] - a[None, :])).sum(axis=1)
    return float(a[int(np.argmin(dev))])


@functools.cache
def warm_up() -> None:
    """Run every kernel of the per-cycle path once per process on a synthetic scene: compiles
    them, or loads them from numba's on-disk cache, before the first control cycle (a
    compile costs seconds, a cache load tens of ms). Own rng: no estimator's stream moves."""
    rng = np.random.default_rng(0)
    ang = np.linspace(-3.0, 3.0, 24)
    pts = np.stack([3.0 * np.sin(ang), 3.0 * np.cos(ang) + 0.1 * ang], axis=1)
    c1, c2 = (-0.6, -0.8, 0.1), (-0.3, -0.4, 0.05)
    th = [np.arctan2(*(_camera_xz(c, pts))) for c in (c1, c2, (0.0, 0.0, 0.0))]
    est = estimate_tensor(*th, rng=rng)
    tensor_pose.recover_geometry(est)
    start_parallax(est)
    ws = ResectionWorkspace(ang.size)
    resect_frame(checked_bearings(*th), c1, min_parallax_deg=2.0, threshold_rad=0.03,
                 key=stream_key(rng), min_inliers=5, workspace=ws)
    frames = [Keyframe(*th), Keyframe(*th)]
    refine_initial_view(c1, frames, iterations=1)
    views.warm_up()


def _camera_xz(pose, pts) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame (x_c, z_c) of world points (n, 2) seen from pose (x, z, phi)."""
    x, z, phi = pose
    dx, dz = pts[:, 0] - x, pts[:, 1] - z
    s, c = math.sin(phi), math.cos(phi)
    return c * dx + s * dz, -s * dx + c * dz


class OnlineEstimator:
    """Callable (theta1, theta2, theta3) -> TensorEstimate; see the module docstring.
    Raises `TensorError` on bad bearings or when no estimate can be made (the loop holds)."""

    def __init__(self, config: EstimationConfig | None = None,
                 rng: np.random.Generator | None = None):
        self.config = config or EstimationConfig()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._tensor_workspace = make_workspace(self.config)
        self._resection_workspace = ResectionWorkspace(self.config.max_triplets)
        self.reset()
        warm_up()

    def reset(self) -> None:
        """Back to the baseline stage (a new run, a new initial view)."""
        self._window: list[tuple[float, TensorEstimate]] = []   # (parallax, estimate)
        self.pose1: tuple[float, float, float] | None = None  # initial view, |t1| = 1
        self._latched: tuple[float, float] = (0.0, math.inf)  # phi1 and its sigma, rad
        self.keyframes: list[tuple[tuple[float, float], Keyframe]] = []  # (position, frame)
        self.refinements = 0
        self.rebaselines = 0          # latches dropped after rebaseline_after failures
        self._failed = 0              # consecutive failed resections

    @property
    def stage(self) -> str:
        return "baseline" if self.pose1 is None else "resection"

    def __call__(self, theta1, theta2, theta3) -> TensorEstimate:
        if self.pose1 is None:
            est = estimate_tensor(theta1, theta2, theta3, rng=self.rng, config=self.config,
                                  workspace=self._tensor_workspace)
            if not self.config.resection:
                return est
            if not self._baseline(est):
                return replace(est, trustworthy=False,
                               info={**est.info, "stage": "baseline"})
        return self._resect(theta1, theta2, theta3)

    # ---------------------------------------------------------------- baseline
    def _baseline(self, est: TensorEstimate) -> bool:
        """Collect the window; fix pose1 once its parallax suffices. True when fixed."""
        c = self.config
        if not est.trustworthy:
            self._window.clear()
            return False
        self._window.append((start_parallax(est), est))
        del self._window[:-c.baseline_window]
        if len(self._window) < c.baseline_window:
            return False
        if float(np.median([w[0] for w in self._window])) > c.baseline_parallax_ratio:
            return False
        phi1s, beta1s = [], []
        for k, (_, e) in enumerate(self._window):   # the geometry only when it is needed
            try:
                g = tensor_pose.recover_geometry(e)
            except TensorError:
                del self._window[k]                    # an estimate without a geometry
                return False
            phi1s.append(g.phi1)
            beta1s.append(math.atan2(g.t1[0], g.t1[1]))
        phi1 = _circular_median(phi1s)
        beta1 = _circular_median(beta1s)
        self._latched = (phi1, float(np.std(wrap_array(np.asarray(phi1s) - phi1))))
        self.pose1 = tensor_pose.pose_from_target((math.sin(beta1), math.cos(beta1)), phi1)
        return True

    # ---------------------------------------------------------------- refinement
    def _resect_once(self, th: np.ndarray):
        c = self.config
        return resect_frame(th, self.pose1, min_parallax_deg=c.triangulation_min_parallax_deg,
                            threshold_rad=math.radians(c.threshold_deg),
                            key=stream_key(self.rng), min_inliers=c.min_inliers,
                            workspace=self._resection_workspace)

    def _keyframe(self, r, th) -> bool:
        """Keep this frame if it is `keyframe_spacing` (units of |t1|) from every kept one,
        then refine the initial view's geometry on the keyframes (`refine_initial_view`).
        True when pose1 was refined."""
        c = self.config
        if c.keyframes < 2 or r.n_inliers < c.min_inliers:
            return False
        pos = (float(r.pose[0]), float(r.pose[1]))
        start = (float(self.pose1[0]), float(self.pose1[1]))
        if any(math.dist(pos, k[0]) < c.keyframe_spacing for k in self.keyframes) or \
                math.dist(pos, start) < c.keyframe_spacing:
            return False
        idx = np.flatnonzero(r.inliers)
        if idx.size > c.keyframe_points:           # evenly spread subset: bounded cost
            idx = idx[np.linspace(0, idx.size - 1, c.keyframe_points).astype(int)]
        self.keyframes.append((pos, Keyframe(th[0][idx], th[1][idx], th[2][idx])))
        del self.keyframes[:-c.keyframes]
        if len(self.keyframes) >= 2:
            frames = [k[1] for k in self.keyframes]
            try:
                pose1, _ = refine_initial_view(
                    self.pose1, frames, min_parallax_deg=c.triangulation_min_parallax_deg)
            except TensorError:
                return False                      # keep the geometry we have
            self.pose1 = self._with_latched_phi1(pose1, initial_view_covariance(
                pose1, frames, c.triangulation_min_parallax_deg))
            self.refinements += 1
            return True
        return False

    def _with_latched_phi1(self, pose1, cov):
        """The refined pose1 pulled towards the latched phi1: the Gaussian update of the
        refinement's (direction of C1, phi1), covariance ``cov`` (rad^2), by the latched
        phi1 as a measurement with the baseline window's spread as its sigma. A latch
        without a spread leaves the refinement as is; a refinement without a covariance
        (singular) is not taken: the geometry we have stays."""
        phi_l, sig_l = self._latched
        if not math.isfinite(sig_l):
            return pose1
        if not np.all(np.isfinite(cov)):
            return self.pose1
        d = wrap(phi_l - pose1[2])
        g = cov[:, 1] / (cov[1, 1] + sig_l * sig_l)
        r = math.hypot(pose1[0], pose1[1])
        a = math.atan2(pose1[1], pose1[0]) + g[0] * d
        return (r * math.cos(a), r * math.sin(a), pose1[2] + g[1] * d)

    # ---------------------------------------------------------------- resection
    def _resect(self, theta1, theta2, theta3) -> TensorEstimate:
        c = self.config
        th = bearing_array(theta1, theta2, theta3)
        try:
            r = self._resect_once(th)
        except TensorError:
            self._failed += 1
            if c.rebaseline_after is not None and self._failed >= c.rebaseline_after:
                rebaselines = self.rebaselines + 1
                self.reset()          # the latch is wrong: a new baseline from here on
                self.rebaselines = rebaselines
            raise
        self._failed = 0
        if self._keyframe(r, th):                 # pose1 refined: this frame again with it
            r = self._resect_once(th)
        T = metric_tensor(self.pose1, r.pose)
        flat = T.reshape(8)
        norm = math.sqrt(float(flat @ flat))
        if not (math.isfinite(norm) and norm > 0.0):
            raise TensorError("resected tensor vanishes")
        t1 = target_in_camera(self.pose1)
        return TensorEstimate(
            tensor=T / norm, inliers=r.inliers, residuals_rad=r.residuals_rad,
            trustworthy=r.n_inliers >= c.min_inliers, degeneracy=0.0, theta1=th[0],
            theta2=th[1], theta3=th[2], method="resection", threshold_rad=math.radians(
                c.threshold_deg), sign_known=True, end_degeneracy=0.0,
            phi1=wrap(self.pose1[2]), t1=(float(t1[0]), float(t1[1])),
            info={"stage": "resection", "sigma_rad": r.sigma_rad, "norm": norm,
                  "pose1": self.pose1, "keyframes": len(self.keyframes),
                  "pose2": r.pose, "pose_sigma": tuple(
                      math.sqrt(max(v, 0.0)) for v in r.covariance.diagonal().tolist())})
