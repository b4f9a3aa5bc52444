"""The 1D trifocal tensor: metric model (paper eq. 3), dynamics (eq. 7), residuals,
robust estimation from bearings and the controller's normalised form.

Conventions (docs/conventions.md, NOTES §1):
* pose c = (x, z, phi): m, m, rad; phi from the world z axis; forward axis in world
  (-sin phi, cos phi); the target (view 3) is the origin with phi = 0.
* bearing theta = atan2(x_c, z_c), bearing vector u = (sin theta, cos theta).
* T is an array T[i-1, j-1, k-1] = T_ijk; flattened index 4(i-1) + 2(j-1) + (k-1).
* trilinear constraint sum T_ijk u_i v_j w_k = 0, u: view 1 (initial),
  v: view 2 (current), w: view 3 (target).
"""

from __future__ import annotations

import numpy as np

#: Flattened index of each named element, e.g. IDX["121"] == 2.
IDX = {f"{i}{j}{k}": 4 * (i - 1) + 2 * (j - 1) + (k - 1)
       for i in (1, 2) for j in (1, 2) for k in (1, 2)}

#: The two linear constraints every calibrated (metric) tensor satisfies (NOTES §2):
#: T111 - T122 - T212 - T221 = 0 and T112 + T121 + T211 - T222 = 0. Rows act on T.ravel().
CALIBRATED_CONSTRAINTS = np.array([
    [1.0, 0.0, 0.0, -1.0, 0.0, -1.0, -1.0, 0.0],
    [0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0, -1.0],
])


class TensorError(ValueError):
    """Bearings or a tensor that cannot give a usable estimate (bad input, too few triplets)."""


def target_in_camera(pose) -> tuple[float, float]:
    """(t_x, t_z), m: the target (world origin) in the frame of a camera at pose (x, z, phi)."""
    x, z, phi = (float(p) for p in pose)
    s, c = np.sin(phi), np.cos(phi)
    return -x * c - z * s, x * s - z * c


def metric_tensor(c1, c2) -> np.ndarray:
    """Eq. (3): metric tensor of initial pose c1 = (x1, z1, phi1), current pose c2, target at
    the origin. Returns T with shape (2, 2, 2), in metres."""
    tx1, tz1 = target_in_camera(c1)
    tx2, tz2 = target_in_camera(c2)
    s1, co1 = np.sin(c1[2]), np.cos(c1[2])
    s2, co2 = np.sin(c2[2]), np.cos(c2[2])
    return np.array([
        [[tz1 * s2 - tz2 * s1, -tz1 * co2 + tz2 * co1],
         [tz1 * co2 + tx2 * s1, tz1 * s2 - tx2 * co1]],
        [[-tx1 * s2 - tz2 * co1, tx1 * co2 - tz2 * s1],
         [-tx1 * co2 + tx2 * co1, -tx1 * s2 + tx2 * s1]],
    ])


def tensor_rate(T, phi1: float, v: float, w: float, normaliser: float = 1.0) -> np.ndarray:
    """Eq. (7): time derivative of the tensor T (normalised by `normaliser`, m) when the
    current robot moves with v (m/s) and w (rad/s); phi1 is the initial heading (rad)."""
    t = np.asarray(T, dtype=float).ravel()
    s1, c1 = np.sin(phi1), np.cos(phi1)
    dv = np.array([s1, -c1, 0.0, 0.0, c1, s1, 0.0, 0.0]) / normaliser
    dw = np.array([t[2], t[3], -t[0], -t[1], t[6], t[7], -t[4], -t[5]])
    return (dv * v + dw * w).reshape(2, 2, 2)


def bearing_vectors(theta) -> np.ndarray:
    """Unit bearing vectors u = (sin theta, cos theta), shape (n, 2)."""
    theta = np.asarray(theta, dtype=float)
    return np.stack([np.sin(theta), np.cos(theta)], axis=-1)


def bearings_of_points(pose, points) -> np.ndarray:
    """Bearings (rad) of world points (n, 2) = (X, Z) seen from camera pose (x, z, phi)."""
    x, z, phi = (float(p) for p in pose)
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    dx, dz = pts[:, 0] - x, pts[:, 1] - z
    s, c = np.sin(phi), np.cos(phi)
    return np.arctan2(c * dx + s * dz, -s * dx + c * dz)


def trilinear(T, u, v, w) -> np.ndarray:
    """sum T_ijk u_i v_j w_k for rows of bearing vectors u, v, w (each (n, 2))."""
    return np.einsum("ijk,ni,nj,nk->n", np.asarray(T, dtype=float), u, v, w)


# --------------------------------------------------------------------------- estimation

from dataclasses import dataclass, field  # noqa: E402


@dataclass(frozen=True)
class TensorEstimate:
    """Result of `estimate_tensor` (or of `TensorEstimate.from_metric`).

    tensor:        (2, 2, 2), unit Frobenius norm; its sign is NOT fixed here (see
                   `firmware_py.tensor_pose.orient` and `normalize`).
    inliers:       bool mask over the input triplets.
    residuals_rad: angular transfer residual of every triplet in view 1, rad, in (-pi/2, pi/2].
    trustworthy:   False when the bearings do not determine the tensor (start degeneracy,
                   short baseline, too few inliers): the controller must not act on it.
    degeneracy:    sigma_min / sigma_second of the (weighted) constrained system on the inliers,
                   in [0, 1]: about 0 well determined, about 1 a 2-D solution family (C2 = C1).
    theta1..3:     the input bearings (rad, wrapped), kept for the sign (cheirality) test.
    sign_known:    True when the sign of `tensor` is physically right (metric tensors).
    """

    tensor: np.ndarray
    inliers: np.ndarray
    residuals_rad: np.ndarray
    trustworthy: bool
    degeneracy: float
    theta1: np.ndarray
    theta2: np.ndarray
    theta3: np.ndarray
    method: str = "calibrated"
    iterations: int = 0
    threshold_rad: float = float("nan")
    sign_known: bool = False
    info: dict = field(default_factory=dict)

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def rms_residual_rad(self) -> float:
        r = self.residuals_rad[self.inliers]
        return float(np.sqrt(np.mean(r * r))) if r.size else float("nan")

    @staticmethod
    def from_metric(T) -> "TensorEstimate":
        """Wrap a metric tensor (e.g. eq. 3 from ground truth) as a trustworthy estimate with
        the right sign, for simulations in `--tensor metric` mode."""
        T = np.asarray(T, dtype=float).reshape(2, 2, 2)
        norm = float(np.linalg.norm(T))
        if not np.isfinite(norm) or norm == 0.0:
            raise TensorError("metric tensor is zero or not finite")
        empty = np.zeros(0)
        return TensorEstimate(tensor=T / norm, inliers=np.zeros(0, bool), residuals_rad=empty,
                              trustworthy=True, degeneracy=0.0, theta1=empty, theta2=empty,
                              theta3=empty, method="metric", sign_known=True,
                              info={"norm_m": norm})
