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
q is fixed by cheirality (points in front: u . p > 0). RANSAC with 3-point samples
(vectorised), then IRLS with weights 1/|p|^2 so the residual is the angular error.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from firmware_py.core.angles import wrap_array
from firmware_py.core.tensor import TensorError, target_in_camera
from firmware_py.core.tensor_pose import pose_from_target

__all__ = ["ResectionResult", "triangulate", "resect", "camera_from_pose", "refine_initial_view",
           "Keyframe"]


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


def _pose_from_q(q) -> tuple[float, float, float]:
    s, c, tx, tz = (float(e) for e in q)
    return pose_from_target((tx, tz), math.atan2(s, c))


def triangulate(theta1, theta3, pose1, min_parallax_deg: float = 2.0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 2) in the target frame seen at bearings theta1 from pose1 (x1, z1, phi1)
    and theta3 from the target view (origin, heading 0); rad, units of pose1. Returns
    (points, valid): valid is False where the rays meet at less than `min_parallax_deg` or
    behind either camera (those points are NaN)."""
    th1 = np.asarray(theta1, dtype=float).reshape(-1)
    th3 = np.asarray(theta3, dtype=float).reshape(-1)
    if th1.shape != th3.shape:
        raise TensorError(f"theta1 and theta3 differ in length: {th1.size}, {th3.size}")
    x1, z1, phi1 = (float(p) for p in pose1)
    d1 = np.stack([np.sin(th1 - phi1), np.cos(th1 - phi1)], axis=1)
    d3 = np.stack([np.sin(th3), np.cos(th3)], axis=1)
    cross = d3[:, 0] * d1[:, 1] - d3[:, 1] * d1[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam3 = (x1 * d1[:, 1] - z1 * d1[:, 0]) / cross
        lam1 = (x1 * d3[:, 1] - z1 * d3[:, 0]) / cross
    valid = (np.abs(cross) > math.sin(math.radians(min_parallax_deg))) & (lam1 > 0) & (lam3 > 0)
    valid &= np.isfinite(lam3)
    pts = np.where(valid[:, None], lam3[:, None] * d3, np.nan)
    return pts, valid


def _rows(points: np.ndarray, theta2: np.ndarray) -> np.ndarray:
    """Rows a (n, 4) of a . q = sin(theta) p_z - cos(theta) p_x."""
    X, Z = points[:, 0], points[:, 1]
    sn, cs = np.sin(theta2), np.cos(theta2)
    return np.stack([-X * sn - Z * cs, Z * sn - X * cs, -cs, sn], axis=1)


def _camera_points(q: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p_x, p_z) of the points for hypotheses q (h, 4): each (h, n)."""
    s, c, tx, tz = (q[:, i:i + 1] for i in range(4))
    X, Z = points[None, :, 0], points[None, :, 1]
    return c * X + s * Z + tx, -s * X + c * Z + tz


def _errors(q: np.ndarray, points: np.ndarray, theta2: np.ndarray) -> np.ndarray:
    px, pz = _camera_points(q, points)
    return wrap_array(theta2[None, :] - np.arctan2(px, pz))


def _constrained(A: np.ndarray, w: np.ndarray) -> np.ndarray:
    """q minimising sum w (a . q)^2 with s^2 + c^2 = 1 (sign not fixed)."""
    Aw = A * w[:, None]
    N = A.T @ Aw
    Nrr, Nrt, Ntt = N[:2, :2], N[:2, 2:], N[2:, 2:]
    G = np.linalg.solve(Ntt, Nrt.T)                 # t = -G r
    S = Nrr - Nrt @ G
    vals, vecs = np.linalg.eigh(0.5 * (S + S.T))
    r = vecs[:, 0]
    return np.concatenate([r, -G @ r])


def _signed(q: np.ndarray, points: np.ndarray, theta2: np.ndarray) -> np.ndarray:
    """q or -q, whichever puts the points in front (cheirality)."""
    px, pz = _camera_points(q[None, :], points)
    front = np.sin(theta2) * px[0] + np.cos(theta2) * pz[0]
    return q if np.count_nonzero(front > 0) >= np.count_nonzero(front < 0) else -q


def _robust_sigma(e: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(e))) if e.size else 0.0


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


@_tensor_errors("resection")
def resect(theta2, points, *, threshold_rad: float = math.radians(2.0),
           rng: np.random.Generator | None = None, hypotheses: int = 64,
           refine_iterations: int = 4, min_inliers: int = 5) -> ResectionResult:
    """Pose of the current view from its bearings theta2 (rad) of known points (n, 2) in the
    target frame (NaN rows = unusable points). RANSAC (3-point samples, `hypotheses` at a
    time, all scored at once) with the angular error and `threshold_rad`, then IRLS on the
    inliers. Raises TensorError with fewer than `min_inliers` usable points or inliers, and
    on any numpy failure (never a numpy error)."""
    th2 = wrap_array(np.asarray(theta2, dtype=float).reshape(-1))
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if th2.size != pts.shape[0]:
        raise TensorError(f"{th2.size} bearings for {pts.shape[0]} points")
    usable = np.all(np.isfinite(pts), axis=1) & np.isfinite(th2)
    idx = np.flatnonzero(usable)
    if idx.size < max(3, min_inliers):
        raise TensorError(f"{idx.size} usable points; resection needs at least "
                          f"{max(3, min_inliers)}")
    P, T2 = pts[idx], th2[idx]
    A = _rows(P, T2)
    rng = rng if rng is not None else np.random.default_rng()
    # minimal samples: 3 distinct points -> null vector of a 3 x 4 system
    samp = np.argsort(rng.random((hypotheses, idx.size)), axis=1)[:, :3]
    _, _, vh = np.linalg.svd(A[samp], full_matrices=True)
    q = vh[:, -1, :]
    norm = np.hypot(q[:, 0], q[:, 1])
    q = q[norm > 1e-12] / norm[norm > 1e-12, None]
    if q.shape[0] == 0:
        raise TensorError("resection: every sample is degenerate")
    q = np.concatenate([q, -q])                     # both signs: cheirality picks one
    err = _errors(q, P, T2)
    cost = np.minimum(err * err, threshold_rad ** 2).sum(axis=1)
    best = q[int(np.argmin(cost))]
    inl = np.abs(_errors(best[None, :], P, T2)[0]) < threshold_rad
    if np.count_nonzero(inl) < min_inliers:
        raise TensorError(f"resection: {int(np.count_nonzero(inl))} inliers, fewer than "
                          f"{min_inliers}")
    for _ in range(refine_iterations):
        px, pz = _camera_points(best[None, :], P)
        w = 1.0 / np.maximum(px[0] ** 2 + pz[0] ** 2, 1e-12)
        qn = _constrained(A[inl], w[inl])
        best = _signed(qn, P[inl], T2[inl])
        e = _errors(best[None, :], P, T2)[0]
        sig = _robust_sigma(e[inl])
        thr = min(threshold_rad, max(4.0 * sig, 1e-6))
        new = np.abs(e) < thr
        if np.count_nonzero(new) < min_inliers:
            break
        inl = new
    e = _errors(best[None, :], P, T2)[0]
    sigma = _robust_sigma(e[inl])
    pose = _pose_from_q(best)
    cov = _covariance(pose, P[inl], sigma)
    residuals = np.full(th2.size, 0.5 * math.pi)
    residuals[idx] = e
    mask = np.zeros(th2.size, dtype=bool)
    mask[idx[inl]] = True
    return ResectionResult(pose=pose, t2=(float(best[2]), float(best[3])), inliers=mask,
                           residuals_rad=residuals, sigma_rad=sigma, covariance=cov)


def _covariance(pose, points: np.ndarray, sigma: float) -> np.ndarray:
    """Covariance of (x, z, phi) from the bearing Jacobian of the inlier points."""
    x, z, _ = pose
    dx, dz = points[:, 0] - x, points[:, 1] - z
    r2 = np.maximum(dx * dx + dz * dz, 1e-12)
    # bearing = atan2(world direction) - phi: d/dx = -dz / r2, d/dz = dx / r2, d/dphi = -1
    J = np.stack([-dz / r2, dx / r2, -np.ones_like(dx)], axis=1)
    try:
        return np.linalg.inv(J.T @ J) * max(sigma, 1e-12) ** 2
    except np.linalg.LinAlgError:
        return np.full((3, 3), np.inf)


@dataclass(frozen=True)
class Keyframe:
    """Inlier bearings (rad) of one frame in the three views, kept to refine the initial
    view's geometry (`refine_initial_view`)."""

    theta1: np.ndarray
    theta2: np.ndarray
    theta3: np.ndarray


def _keyframe_errors(pose1, frames, min_parallax_deg: float) -> np.ndarray:
    """Angular errors (rad) of every keyframe's bearings after a least-squares resection
    against the points triangulated with pose1 (no RANSAC: the frames hold inliers). All
    keyframes at once: per-keyframe normal matrices accumulated by index, batched solves."""
    if not frames:
        return np.zeros(0)
    th1, th2, th3 = (np.concatenate([getattr(f, n) for f in frames])
                     for n in ("theta1", "theta2", "theta3"))
    kid = np.concatenate([np.full(f.theta2.size, i) for i, f in enumerate(frames)])
    k = len(frames)
    pts, ok = triangulate(th1, th3, pose1, min_parallax_deg)
    P = np.where(ok[:, None], pts, 0.0)
    A = _rows(P, th2)
    usable = np.bincount(kid[ok], minlength=k) >= 5
    w = ok.astype(float)
    sn, cs = np.sin(th2), np.cos(th2)
    for _ in range(2):
        N = np.zeros((k, 4, 4))
        np.add.at(N, kid, w[:, None, None] * A[:, :, None] * A[:, None, :])
        N[:, 2:, 2:] += 1e-12 * np.eye(2)
        G = np.linalg.solve(N[:, 2:, 2:], np.transpose(N[:, :2, 2:], (0, 2, 1)))
        S = N[:, :2, :2] - N[:, :2, 2:] @ G
        _, vecs = np.linalg.eigh(0.5 * (S + np.transpose(S, (0, 2, 1))))
        r = vecs[:, :, 0]
        q = np.concatenate([r, -(G @ r[:, :, None])[:, :, 0]], axis=1)[kid]   # per point
        px = q[:, 1] * P[:, 0] + q[:, 0] * P[:, 1] + q[:, 2]
        pz = -q[:, 0] * P[:, 0] + q[:, 1] * P[:, 1] + q[:, 3]
        front = np.bincount(kid, weights=np.sign(sn * px + cs * pz) * ok, minlength=k)
        flip = np.where(front < 0, -1.0, 1.0)[kid]                      # cheirality
        px, pz = px * flip, pz * flip
        w = ok / np.maximum(px * px + pz * pz, 1e-12)
    e = wrap_array(th2 - np.arctan2(px, pz))
    return np.where(ok & usable[kid], e, 0.1)   # unusable rays / keyframes: a fixed penalty


@_tensor_errors("refinement")
def refine_initial_view(pose1, frames, *, iterations: int = 3,
                        min_parallax_deg: float = 2.0) -> tuple[tuple[float, float, float], float]:
    """Refine the initial view's geometry (phi1 and the direction of its centre, |t1| = 1
    fixed) so that the current views of several keyframes resect with the least angular
    error (Gauss-Newton on 2 parameters, numerical Jacobian, a step is kept only when it
    lowers the cost). Returns (pose1, rms error rad)."""
    x, z, phi = (float(p) for p in pose1)
    r = math.hypot(x, z)
    par = np.array([math.atan2(z, x), phi])

    def pose(p):
        return (r * math.cos(p[0]), r * math.sin(p[0]), float(p[1]))

    e = _keyframe_errors(pose(par), frames, min_parallax_deg)
    cost = float(e @ e)
    h = 1e-6
    for _ in range(iterations):
        J = np.stack([(_keyframe_errors(pose(par + h * d), frames, min_parallax_deg) - e) / h
                      for d in np.eye(2)], axis=1)
        try:
            step = -np.linalg.solve(J.T @ J + 1e-12 * np.eye(2), J.T @ e)
        except np.linalg.LinAlgError:
            break
        for scale in (1.0, 0.5, 0.25):
            cand = par + scale * step
            ec = _keyframe_errors(pose(cand), frames, min_parallax_deg)
            cc = float(ec @ ec)
            if cc < cost:
                par, e, cost = cand, ec, cc
                break
        else:
            break
        if float(np.max(np.abs(scale * step))) < 1e-7:
            break
    rms = math.sqrt(cost / e.size) if e.size else 0.0
    return pose(par), rms
