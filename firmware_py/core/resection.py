"""The current view's pose from the two fixed views (resection), once their geometry is known.

The bearings alone stop determining the 1D trifocal tensor when the current view nears the
target (`tensor.view_coincidence`: a 2-D family fits when two centres coincide), and the
per-frame estimate then wanders exactly where the controller needs it most. But the initial
view (1) and the target view (3) never change during a run: once their relative pose is
known (phi1 and the target's direction in view 1, from a well-conditioned tensor estimate,
positions in units of the initial distance |t1| = 1), every feature seen in both can be
triangulated, and the current view's pose follows from its bearings of those points (3
unknowns: a planar bearing-only resection). That problem stays well posed everywhere on the
path, at the start and at the target included (docs/estimation.md, "Resection").

At the target the resection is exact whatever the error of the view-1 geometry: with the
current bearings equal to the target's, pose (0, 0, 0) explains every point. An error in
phi1 only distorts the estimated path, not the end point.

Frames (docs/conventions.md): target view at the origin, heading 0; the world direction of
a bearing theta seen from heading phi is (sin(theta - phi), cos(theta - phi)); a point
(X, Z) is seen from pose (x, z, phi) in the camera frame at p = R(phi) (X - x, Z - z) with
R(phi) = [[cos, sin], [-sin, cos]], bearing atan2(p_x, p_z).

Linear form: with q = (sin phi2, cos phi2, tx2, tz2) (t2 = the target in the current camera
frame) the camera-frame point is p = (c X + s Z + tx, -s X + c Z + tz) and the bearing
condition sin(theta) p_z - cos(theta) p_x = 0 (= |p| sin(error)) is linear in q. The
solution is the 2x2 Schur complement's smallest eigenvector with s^2 + c^2 = 1; the sign of
q is fixed by cheirality (points in front: u . p > 0). RANSAC with 3-point samples (both
signs of each scored in one pass), then IRLS with weights 1/|p|^2 so the residual is the
angular error. The arithmetic is compiled (`firmware_py.core.resection_kernels`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from firmware_py.core import resection_kernels as _kernels
from firmware_py.core.resection_kernels import ResectionWorkspace
from firmware_py.core.tensor import TensorError, stream_key, target_in_camera

__all__ = ["ResectionResult", "ResectionWorkspace", "triangulate", "resect", "resect_frame",
           "camera_from_pose", "refine_initial_view", "initial_view_covariance", "Keyframe"]

#: Hypotheses (3-point samples, each with both signs) of one resection.
HYPOTHESES = 64
#: IRLS passes after the RANSAC stage.
REFINE_ITERATIONS = 4


@dataclass(frozen=True)
class ResectionResult:
    """pose: (x, z, phi) of the current view in the target frame (units of |t1|, rad).
    t2: the target in the current camera frame (same units). inliers: mask over the input
    points; residuals_rad: angular error of every point in the current view (pi/2 where it
    has no usable point); sigma_rad: robust residual scale of the inliers; covariance: of
    (x, z, phi) from the inliers (units^2, rad^2)."""

    pose: tuple[float, float, float]
    t2: tuple[float, float]
    inliers: np.ndarray
    residuals_rad: np.ndarray
    sigma_rad: float
    covariance: np.ndarray

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def camera_from_pose(pose) -> tuple[float, float, float, float]:
    """q = (sin phi, cos phi, tx, tz) of a pose (x, z, phi): its rotation and the target
    (origin) in its camera frame (`tensor.target_in_camera`)."""
    phi = float(pose[2])
    tx, tz = target_in_camera(pose)
    return math.sin(phi), math.cos(phi), float(tx), float(tz)


def _tensor_errors(what: str):
    """Decorator: numpy / conversion failures of the wrapped function are raised as
    TensorError ("<what> failed: ..."); a TensorError passes unchanged."""
    def wrap_fn(fn):
        @functools.wraps(fn)
        def checked(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except TensorError:
                raise
            except (np.linalg.LinAlgError, TypeError, ValueError) as exc:
                raise TensorError(f"{what} failed: {exc}") from None
        return checked
    return wrap_fn


def _vector(a) -> np.ndarray:
    """A fresh C-contiguous float64 copy of a 1-D (or flattened) array."""
    return np.array(a, dtype=np.float64).reshape(-1)


def triangulate(theta1, theta3, pose1, min_parallax_deg: float = 2.0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 2) in the target frame seen at bearings theta1 from pose1 (x1, z1, phi1)
    and theta3 from the target view (origin, heading 0); rad, units of pose1. Returns
    (points, valid): valid is False where the rays meet at less than `min_parallax_deg` or
    behind either camera (those points are NaN)."""
    th1, th3 = _vector(theta1), _vector(theta3)
    if th1.shape != th3.shape:
        raise TensorError(f"theta1 and theta3 differ in length: {th1.size}, {th3.size}")
    x1, z1, phi1 = (float(p) for p in pose1)
    pts = np.empty((th1.size, 2))
    valid = np.empty(th1.size, dtype=np.bool_)
    _kernels.triangulate(th1, th3, th1.size, x1, z1, phi1, math.radians(min_parallax_deg),
                         pts, valid)
    return pts, valid


def _result(status: int, count: int, sigma: float, min_inliers: int, q, pose, cov, inliers,
            residuals) -> ResectionResult:
    if status > _kernels.NONFINITE:
        raise TensorError(f"theta{status - _kernels.NONFINITE} has {count} non-finite bearings")
    if status == _kernels.FEW_USABLE:
        need = max(3, min_inliers)
        raise TensorError(f"{count} usable points; resection needs at least {need}")
    if status == _kernels.ALL_DEGENERATE:
        raise TensorError("resection: every sample is degenerate")
    if status == _kernels.FEW_INLIERS:
        raise TensorError(f"resection: {count} inliers, fewer than {min_inliers}")
    if status == _kernels.SINGULAR:
        raise TensorError("resection failed: singular normal matrix")
    return ResectionResult(pose=(float(pose[0]), float(pose[1]), float(pose[2])),
                           t2=(float(q[2]), float(q[3])), inliers=inliers,
                           residuals_rad=residuals, sigma_rad=float(sigma), covariance=cov)


@_tensor_errors("resection")
def resect(theta2, points, *, threshold_rad: float = math.radians(2.0),
           rng: np.random.Generator | None = None, hypotheses: int = HYPOTHESES,
           refine_iterations: int = REFINE_ITERATIONS, min_inliers: int = 5,
           workspace: ResectionWorkspace | None = None) -> ResectionResult:
    """Pose of the current view from its bearings theta2 (rad) of known points (n, 2) in the
    target frame (NaN rows = unusable points). RANSAC (3-point samples, each with both
    signs, `hypotheses` of them; MSAC on the sine of the angular error, `threshold_rad` in
    (0, pi/2)), then IRLS on the inliers (compiled: `resection_kernels.resect`). Raises
    TensorError with fewer than `min_inliers` usable points or inliers, and on bad input
    (never a numpy error)."""
    if not 0.0 < threshold_rad < 0.5 * math.pi:
        raise TensorError(f"threshold_rad must be in (0, pi/2), got {threshold_rad}")
    th2 = _vector(theta2)
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 2))
    if th2.size != pts.shape[0]:
        raise TensorError(f"{th2.size} bearings for {pts.shape[0]} points")
    rng = rng if rng is not None else np.random.default_rng()
    n = th2.size
    ws = workspace if workspace is not None else ResectionWorkspace(n)
    ws.ensure(n)
    q, pose, cov = np.empty(4), np.empty(3), np.empty((3, 3))
    inliers, residuals = np.empty(n, dtype=np.bool_), np.empty(n)
    status, count, sigma = _kernels.resect(
        th2, pts, n, float(threshold_rad), int(hypotheses), int(refine_iterations),
        int(min_inliers), stream_key(rng), *ws.arrays(), q, pose, cov, inliers, residuals)
    return _result(status, count, sigma, int(min_inliers), q, pose, cov, inliers, residuals)


def resect_frame(theta: np.ndarray, pose1, *, min_parallax_deg: float, threshold_rad: float,
                 key: np.uint64, min_inliers: int, workspace: ResectionWorkspace
                 ) -> ResectionResult:
    """One resection cycle of the online estimator on the bearings theta (3, n), float64,
    rad (`tensor.bearing_array`; checked for finiteness and wrapped in place): `triangulate`
    views 1 and 3 from pose1, then `resect` view 2 against the points (the defaults of
    `resect`; `key`: the random stream's, `stream_key`)."""
    n = theta.shape[1]
    workspace.ensure(n)
    q, pose, cov = np.empty(4), np.empty(3), np.empty((3, 3))
    inliers, residuals = np.empty(n, dtype=np.bool_), np.empty(n)
    x1, z1, phi1 = (float(p) for p in pose1)
    status, count, sigma = _kernels.resect_frame(
        theta, n, x1, z1, phi1, math.radians(min_parallax_deg), float(threshold_rad),
        HYPOTHESES, REFINE_ITERATIONS, int(min_inliers), key, workspace.triangulated,
        workspace.valid, *workspace.arrays(), q, pose, cov, inliers, residuals)
    return _result(status, count, sigma, int(min_inliers), q, pose, cov, inliers, residuals)


@dataclass(frozen=True)
class Keyframe:
    """Inlier bearings (rad) of one frame in the three views, kept to refine the initial
    view's geometry (`refine_initial_view`)."""

    theta1: np.ndarray
    theta2: np.ndarray
    theta3: np.ndarray


def _stacked(frames) -> tuple[np.ndarray, np.ndarray]:
    """The keyframes' bearings as one (3, m) array and the start row of every frame."""
    sizes = [np.asarray(f.theta2).size for f in frames]
    start = np.zeros(len(frames) + 1, dtype=np.int64)
    start[1:] = np.cumsum(sizes)
    th = np.empty((3, int(start[-1])))
    for k, name in enumerate(("theta1", "theta2", "theta3")):
        for f, lo, hi in zip(frames, start[:-1], start[1:], strict=True):
            a = np.asarray(getattr(f, name), dtype=np.float64).reshape(-1)
            if a.size != hi - lo:
                raise TensorError(f"keyframe {name} has {a.size} bearings, expected {hi - lo}")
            th[k, lo:hi] = a
    return th, start


def _keyframe_scratch(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return np.empty((m, 2)), np.empty(m, dtype=np.bool_), np.empty((8, m)), np.empty(4)


#: `keyframe_errors`' value (rad) for a ray it could not use (set by the kernel).
UNUSABLE_RAY_ERROR = 0.1


def keyframe_errors(pose1, frames, min_parallax_deg: float = 2.0) -> np.ndarray:
    """Angular errors (rad) of every keyframe's bearings after a least-squares resection
    against the points triangulated with pose1 (no RANSAC: the frames hold inliers);
    `UNUSABLE_RAY_ERROR` for rays without parallax and keyframes with fewer than 5 usable
    points."""
    if not frames:
        return np.zeros(0)
    th, start = _stacked(frames)
    m = th.shape[1]
    points, valid, vec, q = _keyframe_scratch(m)
    x1, z1, phi1 = (float(p) for p in pose1)
    e = np.empty(m)
    _kernels.keyframe_errors(th[0], th[1], th[2], start, len(frames), x1, z1, phi1,
                             math.radians(min_parallax_deg), points, valid, vec[0], vec[1],
                             vec[2], q, e)
    return e


def initial_view_covariance(pose1, frames, min_parallax_deg: float = 2.0) -> np.ndarray:
    """Covariance (rad^2) of (direction of C1, phi1) in the refinement's least squares at
    pose1: s^2 (J'J)^-1, J the numerical Jacobian of the keyframes' errors, s^2 their
    residual variance; rays without parallax left out. inf entries when singular."""
    x1, z1, phi1 = (float(p) for p in pose1)
    r, a = math.hypot(x1, z1), math.atan2(z1, x1)
    h = 1e-6
    e = keyframe_errors(pose1, frames, min_parallax_deg)
    ea = keyframe_errors((r * math.cos(a + h), r * math.sin(a + h), phi1), frames,
                         min_parallax_deg)
    ep = keyframe_errors((x1, z1, phi1 + h), frames, min_parallax_deg)
    used = e != UNUSABLE_RAY_ERROR
    n = int(used.sum())
    J = np.stack([(ea - e)[used] / h, (ep - e)[used] / h], axis=1)
    H = J.T @ J
    det = float(H[0, 0] * H[1, 1] - H[0, 1] ** 2)
    if n < 3 or not (math.isfinite(det) and det > 0.0):
        return np.full((2, 2), math.inf)
    s2 = float(e[used] @ e[used]) / (n - 2)
    return s2 / det * np.array([[H[1, 1], -H[0, 1]], [-H[0, 1], H[0, 0]]])


@_tensor_errors("refinement")
def refine_initial_view(pose1, frames, *, iterations: int = 3,
                        min_parallax_deg: float = 2.0) -> tuple[tuple[float, float, float], float]:
    """Refine the initial view's geometry (phi1 and the direction of its centre, |t1| = 1
    fixed) so that the current views of several keyframes resect with the least angular
    error (Gauss-Newton on 2 parameters, numerical Jacobian, a step is kept only when it
    lowers the cost; compiled: `resection_kernels.refine_initial_view`). Returns (pose1,
    rms error rad)."""
    x1, z1, phi1 = (float(p) for p in pose1)
    if not frames:
        r = math.hypot(x1, z1)
        a = math.atan2(z1, x1)
        return (r * math.cos(a), r * math.sin(a), phi1), 0.0
    th, start = _stacked(frames)
    points, valid, vec, q = _keyframe_scratch(th.shape[1])
    out = np.empty(3)
    rms = _kernels.refine_initial_view(th[0], th[1], th[2], start, len(frames), x1, z1, phi1,
                                       int(iterations), math.radians(min_parallax_deg),
                                       points, valid, vec, q, out)
    return (float(out[0]), float(out[1]), float(out[2])), float(rms)
