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
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from firmware_py.core.angles import wrap_array as _wrap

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


class EstimationConfig(BaseModel):
    """Robust estimation of the tensor from bearing triplets (config section `estimation`)."""

    model_config = ConfigDict(extra="forbid")

    method: Literal["calibrated", "uncalibrated"] = "calibrated"
    """calibrated: 6-D subspace of the two extra constraints, 5-triplet samples;
    uncalibrated: all 8 elements, 7-triplet samples."""
    ransac: bool = True
    threshold_deg: float = Field(2.0, gt=0.0, le=45.0)
    """Inlier threshold of the RANSAC stage on the Sampson angular error, deg."""
    confidence: float = Field(0.999, gt=0.0, lt=1.0)
    """Probability of drawing at least one all-inlier sample (adaptive iteration count)."""
    max_iterations: int = Field(2000, ge=1)
    batch: int = Field(32, ge=1, le=4096)
    """Hypotheses generated and scored together (vectorised)."""
    rethreshold_sigmas: float = Field(3.0, gt=0.0)
    """After RANSAC the threshold becomes this many robust sigmas of the inlier errors."""
    min_threshold_deg: float = Field(0.02, gt=0.0)
    lo_samples: int = Field(16, ge=0, le=1024)
    """Local optimisation: least-squares fits of this many random halves of the inliers."""
    refine_iterations: int = Field(12, ge=0, le=50)
    """Sampson-weighted refits after the local optimisation (geometric refinement)."""
    min_inliers: int = Field(8, ge=5)
    max_degeneracy: float = Field(0.3, gt=0.0, le=1.0)
    """An estimate whose `degeneracy` exceeds this is not trustworthy (no baseline yet)."""
    resection: bool = True
    """Online estimation (`firmware_py.core.estimator`): once the baseline suffices, resect the
    current view against the fixed initial and target views instead of estimating a new
    tensor every frame (well posed at the target). False: the raw per-frame estimate."""
    baseline_parallax_ratio: float = Field(0.1, gt=0.0, le=1.0)
    """The initial view's geometry is fixed when the median `estimator.start_parallax`
    (noise / parallax) of the last `baseline_window` estimates is <= this."""
    baseline_window: int = Field(5, ge=1, le=100)
    triangulation_min_parallax_deg: float = Field(2.0, gt=0.0, lt=90.0)
    """Points seen from views 1 and 3 under a smaller angle are not used by the resection."""
    keyframes: int = Field(6, ge=0, le=50)
    """Resection frames kept (spread along the path) to refine the initial view's geometry
    after the baseline stage; 0 or 1: no refinement."""
    keyframe_points: int = Field(30, ge=5, le=1000)
    """Inliers kept per keyframe (evenly picked): the refinement's cost is about
    keyframes x keyframe_points (about 4-5 ms at 6 x 30)."""
    keyframe_spacing: float = Field(0.1, gt=0.0)
    """A frame becomes a keyframe this far (units of the initial distance) from the initial
    view and every kept keyframe."""


_DEFAULT_CONFIG = EstimationConfig()


def _null_basis(method: str) -> np.ndarray:
    """Orthonormal basis (8, d) of the tensors allowed by `method`."""
    if method == "uncalibrated":
        return np.eye(8)
    _, _, vt = np.linalg.svd(CALIBRATED_CONSTRAINTS)
    return vt[2:].T.copy()


_BASES = {m: _null_basis(m) for m in ("calibrated", "uncalibrated")}


def _rows(a, b, c) -> np.ndarray:
    """kron(a, b, c) for rows of 2-vectors: (n, 8), flattened index 4i + 2j + k."""
    return (a[:, :, None, None] * b[:, None, :, None] * c[:, None, None, :]).reshape(-1, 8)


@dataclass(frozen=True)
class _Design:
    """Everything about a set of triplets that does not depend on the tensor."""

    A: np.ndarray   # algebraic rows kron(u, v, w), (n, 8)
    G: np.ndarray   # the three bearing-derivative rows, (3, n, 8)
    theta1: np.ndarray
    theta2: np.ndarray
    theta3: np.ndarray

    @staticmethod
    def build(theta1, theta2, theta3) -> "_Design":
        u, v, w = (bearing_vectors(t) for t in (theta1, theta2, theta3))
        def perp(x):  # d/dtheta of (sin, cos)
            return np.stack([x[:, 1], -x[:, 0]], axis=-1)

        A = _rows(u, v, w)
        G = np.stack([_rows(perp(u), v, w), _rows(u, perp(v), w), _rows(u, v, perp(w))])
        return _Design(A, G, theta1, theta2, theta3)

    def sampson(self, T: np.ndarray) -> np.ndarray:
        """First-order angular distance (rad) of every triplet to tensors T (h, 8): (n, h).

        The algebraic residual divided by the norm of its gradient w.r.t. the three
        bearings: with equal bearing noise sigma in all views it is ~ N(0, sigma^2)."""
        f = self.A @ T.T
        g = self.G @ T.T
        g2 = (g * g).sum(axis=0)
        return f / np.sqrt(np.maximum(g2, 1e-300))

    def gradient_norm(self, t: np.ndarray) -> np.ndarray:
        g = self.G @ t
        return np.sqrt(np.maximum((g * g).sum(axis=0), 1e-300))


def transfer_residuals(T, theta1, theta2, theta3) -> np.ndarray:
    """Angular transfer residual in view 1, rad, in (-pi/2, pi/2] (NOTES §2): the bearing
    predicted from views 2 and 3, u_hat ~ (-v'T2w, v'T1w), minus the measured theta1."""
    T = np.asarray(T, dtype=float).reshape(2, 2, 2)
    v, w = bearing_vectors(theta2), bearing_vectors(theta3)
    a = np.einsum("jk,nj,nk->n", T[0], v, w)
    b = np.einsum("jk,nj,nk->n", T[1], v, w)
    r = np.arctan2(-b, a) - np.asarray(theta1, dtype=float)
    return np.pi / 2 - np.mod(np.pi / 2 - r, np.pi)


def _solve_weighted(AB: np.ndarray, weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares null vector of diag(weights) AB; returns (x, singular values)."""
    M = AB if weights is None else AB * weights[:, None]
    _, s, vt = np.linalg.svd(M, full_matrices=M.shape[0] < M.shape[1])
    return vt[-1], s


def _minimal_hypotheses(AB: np.ndarray, idx: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Null vectors (h, d) of the minimal samples AB[idx] (h, d-1, d), all at once.

    Each (d-1) x d sample is completed with a random row r and solved for r.x = 1, which
    gives the null vector by one batched LU solve; singular batches fall back to SVD."""
    h, s = idx.shape
    d = AB.shape[1]
    M = np.empty((h, d, d))
    M[:, :s] = AB[idx]
    M[:, s:] = rng.standard_normal((1, d - s, d))
    rhs = np.zeros((h, d))
    rhs[:, s:] = 1.0
    try:
        x = np.linalg.solve(M, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError:
        x = np.linalg.svd(M[:, :s])[2][:, -1]
    x /= np.linalg.norm(x, axis=1, keepdims=True) + 1e-300
    return x


def _ransac(design: _Design, B: np.ndarray, thr: float, cfg: EstimationConfig,
            rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """MSAC over minimal samples, hypotheses generated and scored in batches.
    Returns (Sampson distances of all triplets to the best hypothesis, hypotheses tried)."""
    n, d = design.A.shape[0], B.shape[1]
    s = d - 1
    AB = design.A @ B
    best_cost, best_dist = math.inf, None
    needed, tried = cfg.max_iterations, 0
    log_fail = math.log(1.0 - cfg.confidence)
    while tried < min(needed, cfg.max_iterations):
        h = min(cfg.batch, cfg.max_iterations - tried)
        idx = np.argpartition(rng.random((h, n)), s - 1, axis=1)[:, :s]
        T = _minimal_hypotheses(AB, idx, rng) @ B.T
        dist = design.sampson(T)
        cost = np.minimum(dist * dist, thr * thr).sum(axis=0)
        k = int(np.argmin(cost))
        tried += h
        if cost[k] < best_cost:
            best_cost, best_dist = float(cost[k]), dist[:, k]
            p_good = float(np.mean(np.abs(best_dist) < thr)) ** s
            if p_good >= 1.0:
                needed = 0
            elif p_good > 0.0:
                needed = math.ceil(log_fail / math.log1p(-p_good))
    return best_dist, tried


def _robust_sigma(dist: np.ndarray) -> float:
    """Gaussian-consistent scale (rad) of errors from their median absolute value."""
    if not dist.size:
        return 0.0
    a = np.abs(dist)
    k = a.size // 2
    return 1.4826 * float(np.partition(a, k)[k])  # upper median: no averaging needed


def _msac_cost(dist: np.ndarray, thr: float) -> np.ndarray:
    """Truncated quadratic (MSAC) cost of distances (n,) or (n, h)."""
    return np.minimum(dist * dist, thr * thr).sum(axis=0)


def _refine(design: _Design, B: np.ndarray, dist: np.ndarray, thr_max: float,
            cfg: EstimationConfig, robust: bool,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Local optimisation and geometric refinement after RANSAC.

    1. The scale sigma is estimated from the inliers of the best minimal hypothesis and
       the threshold becomes `rethreshold_sigmas` * sigma (bounded by the RANSAC one).
    2. Local optimisation (LO-RANSAC): least-squares fits of random halves of the
       inliers, all at once, plus the fit on all of them; the one with the lowest MSAC
       cost wins. A plain refit on a contaminated inlier set is dragged far along the
       weakly determined direction by one outlier; a half without it is not.
    3. Sampson-weighted refits (weights capped at 10x the median so no triplet gets
       extreme leverage), the threshold re-estimated from each refit, the fitted
       triplets judged by their leave-one-out error r / (1 - h); until the inlier set
       and the solution stop changing or `refine_iterations` is reached.
    Returns (x in the basis B, inlier mask, final threshold, rad)."""
    AB = design.A @ B
    d = B.shape[1]
    n = dist.size
    floor = math.radians(cfg.min_threshold_deg)

    if not robust:
        x, _ = _solve_weighted(AB, None)
        for _ in range(cfg.refine_iterations):
            g = design.gradient_norm(B @ x)
            x, _ = _solve_weighted(AB, 1.0 / np.maximum(g, 0.1 * float(np.median(g))))
        return x, np.ones(n, bool), thr_max

    inliers = np.abs(dist) < thr_max
    thr = float(np.clip(cfg.rethreshold_sigmas * _robust_sigma(dist[inliers]), floor, thr_max))
    inliers = np.abs(dist) < thr
    if np.count_nonzero(inliers) < d - 1:
        inliers = np.abs(dist) < thr_max
    idx_in = np.flatnonzero(inliers)
    m = idx_in.size
    candidates = [_solve_weighted(AB[idx_in], None)[0]]
    q = max(d + 2, m // 2)
    if cfg.lo_samples > 0 and m > q:
        pick = np.argpartition(rng.random((cfg.lo_samples, m)), q - 1, axis=1)[:, :q]
        vt = np.linalg.svd(AB[idx_in[pick]], full_matrices=False)[2]
        candidates.extend(vt[:, -1])
    X = np.array(candidates)
    T = X @ B.T
    D = design.sampson(T)
    costs = _msac_cost(D, thr)
    k = int(np.argmin(costs))
    x, dist = X[k], D[:, k]

    prev = None
    g = design.gradient_norm(B @ x)
    inliers = np.abs(dist) < thr
    for _ in range(cfg.refine_iterations):
        fitted = np.count_nonzero(inliers)
        if fitted < d - 1:
            break
        gi = g[inliers]
        g_floor = 0.1 * float(np.partition(gi, gi.size // 2)[gi.size // 2])
        M = AB[inliers] / np.maximum(gi, g_floor)[:, None]
        # One eigen-decomposition of the 6 x 6 normal matrix gives both the weighted
        # least-squares solution (smallest eigenvector) and the leverages below.
        lam, vec = np.linalg.eigh(M.T @ M)
        x = vec[:, 0]
        t = B @ x
        g = design.gradient_norm(t)
        dist = (design.A @ t) / g
        dof = math.sqrt(fitted / max(fitted - d + 1, 1))  # residuals of a fit underestimate sigma
        thr = float(np.clip(cfg.rethreshold_sigmas * dof * _robust_sigma(dist[inliers]),
                            floor, thr_max))
        # Leave-one-out errors of the fitted triplets: with h_i = m_i' (S - lambda I)^+ m_i
        # (the leverage of row m_i), removing the row changes its error to r_i / (1 - h_i)
        # (Sherman-Morrison, as for ordinary least squares). An outlier that pulled the fit
        # onto itself has a small r_i but h_i close to 1.
        Mv = M @ vec[:, 1:]
        h = (Mv * Mv / np.maximum(lam[1:] - lam[0], 1e-300)).sum(axis=1)
        deleted = dist.copy()
        deleted[inliers] /= np.maximum(1.0 - h, 1e-3)
        new = np.abs(deleted) < thr
        converged = prev is not None and abs(float(np.dot(prev, x))) > 1.0 - 1e-9
        if converged and np.array_equal(new, inliers):
            break
        inliers, prev = new, x

    thr = float(np.clip(cfg.rethreshold_sigmas * _robust_sigma(dist[np.abs(dist) < thr]),
                        floor, thr_max))
    inliers = np.abs(dist) < thr
    return x, inliers, thr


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
    d = _wrap(np.asarray(theta_b, dtype=float) - np.asarray(theta_a, dtype=float))
    if d.size == 0:
        return 1.0
    tol = thr * math.sqrt(2.0)  # a difference of two bearings has sqrt(2) x the noise
    step = max(1, d.size // candidates)
    cand = d[::step][:candidates]
    counts = (np.abs(_wrap(d[None, :] - cand[:, None])) < tol).sum(axis=1)
    k = int(np.argmax(counts))
    inl = np.abs(_wrap(d - cand[k])) < tol
    if inl.sum() < 0.8 * support_of:
        return 0.0
    off = _wrap(d[inl] - cand[k])
    phi = cand[k] + math.atan2(float(np.sin(off).mean()), float(np.cos(off).mean()))
    sigma_rot = _robust_sigma(_wrap(d[inl] - phi)) / math.sqrt(2.0)
    if sigma_rot <= 0.0:
        return 1.0
    return float(min(1.0, sigma_full / sigma_rot))


def validate_bearings(theta1, theta2, theta3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three 1-D finite bearing arrays of equal length (rad), wrapped into (-pi, pi];
    `TensorError` otherwise. The one check of outside bearings (estimator stages)."""
    arrays = []
    for name, t in (("theta1", theta1), ("theta2", theta2), ("theta3", theta3)):
        try:
            a = np.asarray(t, dtype=float)
        except (TypeError, ValueError):
            raise TensorError(f"{name} is not an array of numbers") from None
        if a.ndim != 1:
            raise TensorError(f"{name} must be 1-D, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise TensorError(f"{name} has {int(np.count_nonzero(~np.isfinite(a)))} "
                              "non-finite bearings")
        arrays.append(_wrap(a))
    if not (arrays[0].size == arrays[1].size == arrays[2].size):
        raise TensorError(f"bearing arrays differ in length: "
                          f"{arrays[0].size}, {arrays[1].size}, {arrays[2].size}")
    return arrays[0], arrays[1], arrays[2]


def estimate_tensor(theta1, theta2, theta3, *, method: str | None = None,
                    rng: np.random.Generator | None = None,
                    config: EstimationConfig | None = None) -> TensorEstimate:
    """Estimate the tensor from bearing triplets (rad; view 1 initial, 2 current, 3 target).

    Calibrated linear solution in the 6-D subspace of the two extra constraints (or the
    8-element uncalibrated one), RANSAC with minimal samples and MSAC scoring on the
    Sampson angular error, then re-thresholding from a robust scale and Sampson-weighted
    refits on the inliers. Raises `TensorError` on bad input (non-finite, mismatched,
    too few triplets, bearings that span no tensor); a geometry that does not determine
    the tensor (start degeneracy) comes back with `trustworthy=False`.
    """
    cfg = config or _DEFAULT_CONFIG
    method = method or cfg.method
    if method not in _BASES:
        raise TensorError(f"unknown method {method!r}; use 'calibrated' or 'uncalibrated'")
    rng = rng if rng is not None else np.random.default_rng()
    t1, t2, t3 = validate_bearings(theta1, theta2, theta3)
    B = _BASES[method]
    d = B.shape[1]
    n = t1.size
    if n < d - 1:
        raise TensorError(f"{n} triplets; the {method} method needs at least {d - 1}")
    design = _Design.build(t1, t2, t3)
    AB = design.A @ B
    sv = np.linalg.svd(AB, compute_uv=False)
    rank = int(np.count_nonzero(sv > 1e-9 * sv[0]))
    if rank < d - 2:
        raise TensorError(f"bearings are degenerate (rank {rank} of {d}): "
                          "identical or too few distinct triplets")

    thr = math.radians(cfg.threshold_deg)
    tried = 0
    robust = cfg.ransac and n > d - 1
    if robust:
        dist, tried = _ransac(design, B, thr, cfg, rng)
    else:
        x0, _ = _solve_weighted(AB, None)
        dist = design.A @ (B @ x0)
    x, inliers, thr = _refine(design, B, dist, thr, cfg, robust, rng)

    t = B @ x
    t = t / np.linalg.norm(t)
    t = t if t[np.argmax(np.abs(t))] > 0 else -t  # deterministic sign; physical sign: tensor_pose
    dist = (design.A @ t) / design.gradient_norm(t)
    sigma = _robust_sigma(dist[inliers])
    n_in = int(np.count_nonzero(inliers))
    if sigma > 0:
        degeneracy = view_coincidence(t1, t2, n_in, sigma, thr)
        end_degeneracy = view_coincidence(t3, t2, n_in, sigma, thr)
    else:  # noise-free: the rank says it all
        degeneracy = 1.0 if rank < d - 1 else 0.0
        end_degeneracy = degeneracy
    trustworthy = bool(n_in >= max(cfg.min_inliers, d) and degeneracy <= cfg.max_degeneracy)
    T = t.reshape(2, 2, 2)
    return TensorEstimate(
        tensor=T, inliers=inliers, residuals_rad=transfer_residuals(T, t1, t2, t3),
        trustworthy=trustworthy, degeneracy=degeneracy, end_degeneracy=end_degeneracy,
        theta1=t1, theta2=t2, theta3=t3,
        method=method, iterations=tried, threshold_rad=thr,
        info={"rank": rank, "sigma_rad": sigma, "sampson_rad": dist},
    )


def normalize(T, previous=None) -> np.ndarray:
    """The controller's normalised tensor: T / sqrt(T121^2 + T212^2) (the paper's T_N,
    computed on the estimate, so dimensionless). With `previous` (a normalised tensor),
    the sign is chosen by continuity (positive inner product with it); without, the sign
    of T is kept (fix it first with `tensor_pose.orient` or a metric tensor).
    Raises `TensorError` if T is not finite or T_N vanishes."""
    t = np.asarray(T, dtype=float).reshape(2, 2, 2)
    if not np.all(np.isfinite(t)):
        raise TensorError("tensor has non-finite elements")
    tn = math.hypot(t[0, 1, 0], t[1, 0, 1])
    if not tn > 1e-9 * max(float(np.abs(t).max()), 1e-300):
        raise TensorError("normaliser sqrt(T121^2 + T212^2) vanishes")
    out = t / tn
    if previous is not None and float(np.vdot(out, np.asarray(previous, dtype=float))) < 0.0:
        out = -out
    return out
