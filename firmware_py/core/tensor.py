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

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_py.core import tensor_kernels as _kernels
from firmware_py.core.config import EstimationConfig
from firmware_py.core.tensor_kernels import TensorWorkspace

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
    s, c = math.sin(phi), math.cos(phi)
    return -x * c - z * s, x * s - z * c


def metric_tensor(c1, c2) -> np.ndarray:
    """Eq. (3): metric tensor of initial pose c1 = (x1, z1, phi1), current pose c2, target at
    the origin. Returns T with shape (2, 2, 2), in metres."""
    tx1, tz1 = target_in_camera(c1)
    tx2, tz2 = target_in_camera(c2)
    s1, co1 = math.sin(float(c1[2])), math.cos(float(c1[2]))
    s2, co2 = math.sin(float(c2[2])), math.cos(float(c2[2]))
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


@dataclass(frozen=True)
class TensorEstimate:
    """Result of `estimate_tensor` (or of `TensorEstimate.from_metric`).

    tensor:        (2, 2, 2), unit Frobenius norm; its sign is NOT fixed here (see
                   `firmware_py.core.tensor_pose.orient` and `normalize`).
    inliers:       bool mask over the input triplets.
    residuals_rad: angular transfer residual of every triplet in view 1, rad, in (-pi/2, pi/2].
    trustworthy:   False when the bearings do not determine the tensor (start degeneracy,
                   short baseline, too few inliers): the controller must not act on it.
    degeneracy:    in [0, 1], start degeneracy: how well a pure rotation between the initial
                   and the current view (coincident centres, where a 2-D family of tensors
                   fits) explains the data compared with the estimate: about 1 with no
                   baseline yet, 0 once the centres are clearly apart (`view_coincidence`).
    end_degeneracy: the same between the target and the current view: grows to about 1 in
                   the last decimetres. Reported, not used for `trustworthy`: there the
                   free direction leaves the controller's outputs y and T122/T112 alone.
    theta1..3:     the input bearings (rad, wrapped), kept for the sign (cheirality) test.
    sign_known:    True when the sign of `tensor` is physically right (metric tensors).
    phi1, t1:      the initial view's heading (rad) and the target's unit direction in it
                   (tx1, tz1), when the estimator knows them (`firmware_py.core.estimator`
                   resection estimates); None otherwise.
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
    end_degeneracy: float = 0.0
    info: dict = field(default_factory=dict)
    phi1: float | None = None
    t1: tuple[float, float] | None = None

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


_DEFAULT_CONFIG = EstimationConfig()


def _null_basis(method: str) -> np.ndarray:
    """Orthonormal basis (8, d) of the tensors allowed by `method` (C-contiguous)."""
    if method == "uncalibrated":
        return np.eye(8)
    _, _, vt = np.linalg.svd(CALIBRATED_CONSTRAINTS)
    return np.ascontiguousarray(vt[2:].T)


_BASES = {m: _null_basis(m) for m in ("calibrated", "uncalibrated")}

#: Candidate rotations tried by `view_coincidence` inside `estimate_tensor`.
_COINCIDENCE_CANDIDATES = 64


def stream_key(rng: np.random.Generator) -> np.uint64:
    """One uint64 from `rng`: the key of a kernel's random stream (`kernel_math.uniform`)."""
    return np.uint64(rng.bit_generator.random_raw())


def bearing_array(theta1, theta2, theta3) -> np.ndarray:
    """The three bearing arrays (rad) as one fresh (3, n) float64 array, not yet checked
    for finiteness nor wrapped; `TensorError` on non-numeric, non-1-D or mismatched input."""
    arrays = []
    for name, t in (("theta1", theta1), ("theta2", theta2), ("theta3", theta3)):
        try:
            a = np.asarray(t, dtype=np.float64)
        except (TypeError, ValueError):
            raise TensorError(f"{name} is not an array of numbers") from None
        if a.ndim != 1:
            raise TensorError(f"{name} must be 1-D, got shape {a.shape}")
        arrays.append(a)
    if not (arrays[0].size == arrays[1].size == arrays[2].size):
        raise TensorError(f"bearing arrays differ in length: "
                          f"{arrays[0].size}, {arrays[1].size}, {arrays[2].size}")
    out = np.empty((3, arrays[0].size))
    for k in range(3):
        out[k] = arrays[k]
    return out


def _nonfinite_error(view: int, count: int) -> TensorError:
    return TensorError(f"theta{view} has {count} non-finite bearings")


def checked_bearings(theta1, theta2, theta3) -> np.ndarray:
    """The three bearing arrays as one fresh (3, n) array (rad), finite, wrapped into
    (-pi, pi]; `TensorError` otherwise. The one check of outside bearings (estimator
    stages)."""
    theta = bearing_array(theta1, theta2, theta3)
    view, count = _kernels.check_and_wrap(theta)
    if view:
        raise _nonfinite_error(view, count)
    return theta


def validate_bearings(theta1, theta2, theta3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`checked_bearings` as three arrays (rows of one (3, n) array)."""
    theta = checked_bearings(theta1, theta2, theta3)
    return theta[0], theta[1], theta[2]


def transfer_residuals(T, theta1, theta2, theta3) -> np.ndarray:
    """Angular transfer residual in view 1, rad, in (-pi/2, pi/2] (NOTES §2): the bearing
    predicted from views 2 and 3, u_hat ~ (-v'T2w, v'T1w), minus the measured theta1."""
    t = np.ascontiguousarray(np.asarray(T, dtype=np.float64).reshape(8))
    theta = bearing_array(theta1, theta2, theta3)
    out = np.empty(theta.shape[1])
    _kernels.transfer_residuals(t, theta[0], theta[1], theta[2], out.size, out)
    return out


def view_coincidence(theta_a: np.ndarray, theta_b: np.ndarray, support_of: int,
                     sigma_full: float, thr: float, candidates: int = 64) -> float:
    """How well a pure rotation (same centre: theta_b = theta_a - phi) explains two views,
    in [0, 1]. When two camera centres coincide, the bearings do not determine the
    tensor: at the start (C2 = C1, any heading) every tensor of a 2-D family fits, and at
    the target (C2 = C3) the estimate is free along the family b_i R(phi2)_jk.

    A one-parameter RANSAC over the bearing differences finds the best rotation; if it
    explains fewer than 80 % as many triplets (`support_of`) as the tensor did at the same
    threshold, the centres are apart and the figure is 0. Otherwise it is the ratio of the
    robust error scales sigma_tensor / sigma_rotation (per bearing): about 1 when the
    rotation explains the data as well as the tensor, about noise / parallax otherwise."""
    a = np.ascontiguousarray(theta_a, dtype=np.float64).reshape(-1)
    b = np.ascontiguousarray(theta_b, dtype=np.float64).reshape(-1)
    if a.size != b.size:
        raise TensorError(f"views differ in length: {a.size}, {b.size}")
    scratch = np.empty((2, a.size))
    return float(_kernels.view_coincidence(a, b, a.size, int(support_of), float(sigma_full),
                                           float(thr), max(1, int(candidates)), scratch[0],
                                           scratch[1]))


def make_workspace(config: EstimationConfig | None = None) -> TensorWorkspace:
    """Scratch buffers for `estimate_tensor` sized by `config.max_triplets`."""
    cfg = config or _DEFAULT_CONFIG
    return TensorWorkspace(cfg.max_triplets, cfg.lo_samples)


def estimate_tensor(theta1, theta2, theta3, *, method: str | None = None,
                    rng: np.random.Generator | None = None,
                    config: EstimationConfig | None = None,
                    workspace: TensorWorkspace | None = None) -> TensorEstimate:
    """Estimate the tensor from bearing triplets (rad; view 1 initial, 2 current, 3 target).

    Calibrated linear solution in the 6-D subspace of the two extra constraints (or the
    8-element uncalibrated one), RANSAC with minimal samples and MSAC scoring on the
    Sampson angular error, then re-thresholding from a robust scale and Sampson-weighted
    refits on the inliers (compiled: `firmware_py.core.tensor_kernels.estimate`). Raises
    `TensorError` on bad input (non-finite, mismatched, too few triplets, bearings that
    span no tensor); a geometry that does not determine the tensor (start degeneracy)
    comes back with `trustworthy=False`. `workspace` (`make_workspace`): reused scratch
    buffers (a caller estimating every cycle); None: allocated for this call.
    """
    cfg = config or _DEFAULT_CONFIG
    method = method or cfg.method
    if method not in _BASES:
        raise TensorError(f"unknown method {method!r}; use 'calibrated' or 'uncalibrated'")
    rng = rng if rng is not None else np.random.default_rng()
    theta = bearing_array(theta1, theta2, theta3)
    B = _BASES[method]
    d = B.shape[1]
    n = theta.shape[1]
    if n < d - 1:
        raise TensorError(f"{n} triplets; the {method} method needs at least {d - 1}")
    ws = workspace if workspace is not None else TensorWorkspace(n, cfg.lo_samples)
    ws.ensure(n, cfg.lo_samples)
    tensor = np.empty(8)
    inliers = np.empty(n, dtype=np.bool_)
    sampson = np.empty(n)
    residuals = np.empty(n)
    status, count, rank, tried, thr, sigma, degeneracy, end_degeneracy, n_in = _kernels.estimate(
        theta, n, B, d, bool(cfg.ransac and n > d - 1), math.radians(cfg.threshold_deg),
        float(cfg.confidence), int(cfg.max_iterations), int(cfg.batch),
        float(cfg.rethreshold_sigmas), math.radians(cfg.min_threshold_deg),
        int(cfg.lo_samples), int(cfg.refine_iterations), _COINCIDENCE_CANDIDATES,
        stream_key(rng), *ws.arrays(), tensor, inliers, sampson, residuals)
    if status == _kernels.LOW_RANK:
        raise TensorError(f"bearings are degenerate (rank {rank} of {d}): "
                          "identical or too few distinct triplets")
    if status != _kernels.OK:
        raise _nonfinite_error(status, count)
    trustworthy = bool(n_in >= max(cfg.min_inliers, d) and degeneracy <= cfg.max_degeneracy)
    return TensorEstimate(
        tensor=tensor.reshape(2, 2, 2), inliers=inliers, residuals_rad=residuals,
        trustworthy=trustworthy, degeneracy=float(degeneracy),
        end_degeneracy=float(end_degeneracy), theta1=theta[0], theta2=theta[1],
        theta3=theta[2], method=method, iterations=int(tried), threshold_rad=float(thr),
        info={"rank": int(rank), "sigma_rad": float(sigma), "sampson_rad": sampson},
    )


def normalize(T, previous=None) -> np.ndarray:
    """The controller's normalised tensor: T / sqrt(T121^2 + T212^2) (the paper's T_N,
    computed on the estimate, so dimensionless). With `previous` (a normalised tensor),
    the sign is chosen by continuity (positive inner product with it); without, the sign
    of T is kept (fix it first with `tensor_pose.orient` or a metric tensor).
    Raises `TensorError` if T is not finite or T_N vanishes."""
    t = np.asarray(T, dtype=float).reshape(2, 2, 2)
    if not np.isfinite(t).all():
        raise TensorError("tensor has non-finite elements")
    tn = math.hypot(t[0, 1, 0], t[1, 0, 1])
    if not tn > 1e-9 * max(float(np.abs(t).max()), 1e-300):
        raise TensorError("normaliser sqrt(T121^2 + T212^2) vanishes")
    out = t / tn
    if previous is not None and float(np.vdot(out, np.asarray(previous, dtype=float))) < 0.0:
        out = -out
    return out
