"""Cramér-Rao bound of the final pose of a homing run (pure numpy).

The model bounded is the estimator's (docs/estimation.md, "Online estimation"): the current
pose is resected against landmarks triangulated from the initial view (view 1) and the
target view (view 3), so every landmark is seen in three views:

* unknowns: the current pose (x2 m, z2 m, phi2 rad) and the N landmark positions (2N, m);
* known: the target pose (the origin, heading 0: the world frame) and the initial pose
  c1 (the gauge of the estimator: view 1's geometry is fixed and |t1| sets the scale);
* measurements: one bearing theta = atan2(x_c, z_c) (docs/conventions.md) per landmark
  and view, independent, Gaussian with standard deviation sigma (rad); a view's weight
  (0..1) scales its information (the expected share of right matches kept, e.g.
  1 - outlier_ratio for the current view).

`pose_covariance` is the 3 x 3 block of the inverse Fisher information (the landmarks
marginalised by their 2 x 2 Schur complements): the bound from one frame of the current
view. The robot ends where many frames of the current view agree with the single views 1
and 3, so the floor of its final position is the limit of many current frames (their
noise averages out, views 1 and 3 keep theirs): `floor_covariance`, the same model with
the current view's bearings exact (each landmark on its ray from the current pose, its
range the only unknown). `position_bound(..., frames=None)` is the root of that limit's
position trace, `frames=1` of one frame's: lower bounds on the RMS final position error of
any unbiased estimator. Knowing c1 exactly makes them lower bounds on the estimator's own
problem too (which refines view 1's geometry).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["bearing_jacobians", "fisher_information", "floor_covariance", "pose_covariance",
           "position_bound"]

TARGET = (0.0, 0.0, 0.0)


def bearing_jacobians(pose, points) -> tuple[np.ndarray, np.ndarray]:
    """d theta / d (x, z, phi) of the camera, (n, 3), and d theta / d (X, Z) of each point,
    (n, 2), for the bearings of points (n, 2) m from pose (x m, z m, phi rad).

    theta = atan2(dX, dZ) + phi (`tensor.bearings_of_points`) with (dX, dZ) = P - C, so
    d theta / dP = (dZ, -dX) / r^2, d theta / dC = -d theta / dP, d theta / d phi = 1."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    dx, dz = p[:, 0] - float(pose[0]), p[:, 1] - float(pose[1])
    r2 = dx * dx + dz * dz
    if np.any(r2 <= 0.0):
        raise ValueError("a point coincides with the camera centre")
    d_point = np.stack([dz / r2, -dx / r2], axis=1)
    d_pose = np.concatenate([-d_point, np.ones((p.shape[0], 1))], axis=1)
    return d_pose, d_point


def fisher_information(c1, pose2, points, sigma: float,
                       weights=(1.0, 1.0, 1.0)) -> np.ndarray:
    """The full Fisher information (3 + 2N square) of (x2, z2, phi2, X1, Z1, ..., XN, ZN)
    from the bearings of the points in views 1 (pose c1), 2 (pose2) and 3 (the target),
    noise sigma rad, each view's information scaled by its weight. For checks and small N;
    `pose_covariance` does the same in O(N)."""
    if not (math.isfinite(sigma) and sigma > 0.0):
        raise ValueError(f"sigma must be > 0 rad, got {sigma!r}")
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    n = p.shape[0]
    info = np.zeros((3 + 2 * n, 3 + 2 * n))
    for pose, weight, free in ((c1, weights[0], False), (pose2, weights[1], True),
                               (TARGET, weights[2], False)):
        d_pose, d_point = bearing_jacobians(pose, p)
        rows = np.zeros((n, 3 + 2 * n))
        if free:
            rows[:, :3] = d_pose
        for i in range(n):
            rows[i, 3 + 2 * i:5 + 2 * i] = d_point[i]
        info += weight * rows.T @ rows / sigma ** 2
    return info


def pose_covariance(c1, pose2, points, sigma: float, weights=(1.0, 1.0, 1.0)) -> np.ndarray:
    """The Cramér-Rao bound (3 x 3 covariance, m^2 and rad^2) of the current pose pose2 from
    the model of the module docstring; inf where the views do not determine it."""
    if not (math.isfinite(sigma) and sigma > 0.0):
        raise ValueError(f"sigma must be > 0 rad, got {sigma!r}")
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    w1, w2, w3 = (float(w) for w in weights)
    a1, b1 = bearing_jacobians(c1, p)
    a2, b2 = bearing_jacobians(pose2, p)
    a3, b3 = bearing_jacobians(TARGET, p)
    del a1, a3                                   # views 1 and 3 are known poses
    # per landmark: its 2 x 2 block, and its coupling with the pose (view 2 only)
    blocks = (w1 * b1[:, :, None] * b1[:, None, :] + w2 * b2[:, :, None] * b2[:, None, :]
              + w3 * b3[:, :, None] * b3[:, None, :])
    coupling = w2 * a2[:, :, None] * b2[:, None, :]          # (n, 3, 2)
    pose_info = w2 * a2.T @ a2
    det = blocks[:, 0, 0] * blocks[:, 1, 1] - blocks[:, 0, 1] * blocks[:, 1, 0]
    ok = det > 1e-12 * np.maximum(1.0, blocks[:, 0, 0] * blocks[:, 1, 1])
    inv = np.zeros_like(blocks)
    inv[ok, 0, 0], inv[ok, 1, 1] = blocks[ok, 1, 1] / det[ok], blocks[ok, 0, 0] / det[ok]
    inv[ok, 0, 1], inv[ok, 1, 0] = -blocks[ok, 0, 1] / det[ok], -blocks[ok, 1, 0] / det[ok]
    # an undetermined landmark (rays along one line) tells nothing about the pose: drop it
    reduced = pose_info - np.einsum("nij,njk,nlk->il", coupling[ok], inv[ok], coupling[ok])
    reduced -= np.einsum("ni,nj->ij", w2 * a2[~ok], a2[~ok])
    return _inverse(0.5 * (reduced + reduced.T) / sigma ** 2)


def floor_covariance(c1, pose2, points, sigma: float, weights=(1.0, 1.0)) -> np.ndarray:
    """The Cramér-Rao bound (3 x 3, m^2 and rad^2) of pose2 when its own bearings are exact
    (the limit of `pose_covariance` for many frames of the current view): each landmark
    P = C2 + rho (sin a, cos a), a = theta2 - phi2 its direction, rho its only unknown;
    views 1 and 3 (weights) measure it with noise sigma rad. inf where undetermined."""
    if not (math.isfinite(sigma) and sigma > 0.0):
        raise ValueError(f"sigma must be > 0 rad, got {sigma!r}")
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    d = p - np.asarray(pose2, dtype=float)[:2]
    rho = np.hypot(d[:, 0], d[:, 1])
    if np.any(rho <= 0.0):
        raise ValueError("a point coincides with the camera centre")
    u = d / rho[:, None]                                      # (sin a, cos a)
    # dP / d(x2, z2, phi2) with theta2 fixed: identity, and rho (-cos a, sin a) for phi2
    dp_pose = np.zeros((p.shape[0], 2, 3))
    dp_pose[:, 0, 0] = dp_pose[:, 1, 1] = 1.0
    dp_pose[:, 0, 2], dp_pose[:, 1, 2] = -rho * u[:, 1], rho * u[:, 0]
    info = np.zeros((3, 3))
    info_rho = np.zeros(p.shape[0])                           # per landmark, of rho
    cross = np.zeros((p.shape[0], 3))                         # pose x rho
    for pose, weight in ((c1, weights[0]), (TARGET, weights[1])):
        _, g = bearing_jacobians(pose, p)                     # d theta / dP, (n, 2)
        j_pose = np.einsum("ni,nij->nj", g, dp_pose)          # (n, 3)
        j_rho = np.einsum("ni,ni->n", g, u)                   # (n,)
        info += weight * j_pose.T @ j_pose
        info_rho += weight * j_rho * j_rho
        cross += weight * j_pose * j_rho[:, None]
    ok = info_rho > 1e-12 * max(1.0, float(info_rho.max(initial=0.0)))
    info -= np.einsum("ni,nj->ij", cross[ok] / info_rho[ok, None], cross[ok])
    return _inverse(0.5 * (info + info.T) / sigma ** 2)


def _inverse(info: np.ndarray) -> np.ndarray:
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return np.full((3, 3), math.inf)
    if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) <= 0.0):
        return np.full((3, 3), math.inf)
    return cov


def position_bound(c1, points, sigma: float, weights=(1.0, 1.0, 1.0), pose2=TARGET,
                   frames: int | None = None) -> float:
    """sqrt(var x2 + var z2) at pose2 (default: the target, where a run ends), m: of
    `floor_covariance` (frames None: many frames of the current view; weights of views 1
    and 3 are weights[0] and weights[2]) or of `pose_covariance` with the current view's
    weight times ``frames``."""
    if frames is None:
        cov = floor_covariance(c1, pose2, points, sigma, (weights[0], weights[2]))
    else:
        cov = pose_covariance(c1, pose2, points, sigma,
                              (weights[0], weights[1] * frames, weights[2]))
    return float(math.sqrt(cov[0, 0] + cov[1, 1]))
