"""Relative geometry from a 1D trifocal tensor: phi1, the target bearing and the sign.

The controller needs three things the raw estimate does not give directly: the heading
phi1 of the initial view (when it is not known), the target bearing in the current view
(the `align` phase) and the physically right sign of the tensor (unit norm, sign unknown
from bearings). This module recovers them in closed form (docs/control.md, "Geometry").

With t_i = (tx_i, tz_i) the target in camera i's frame (`tensor.target_in_camera`) and
the complex numbers (i = sqrt(-1))

    mu = (T112 + T121) + i (T111 - T122)        = e^{-i phi1} (tz2 + i tx2)
    P  = (T121 - T112) + i (T111 + T122)
    Q  = -((T221 - T212) + i (T211 + T222))
    Z  = e^{2 i phi1} mu
    A  = (P + Z) / 2 = tz1 e^{i phi2},   B = (Q - i Z) / 2 = tx1 e^{i phi2}

A and B must have the same phase (Im(A conj B) = 0). With Z = |mu| e^{i psi} that reads
alpha cos(psi) + beta sin(psi) + gamma = 0, two roots psi, each giving phi1 = (psi -
arg mu) / 2 modulo pi. The discrete ambiguities left (root, phi1 or phi1 + pi, phi2 or
phi2 + pi with t1 negated, overall sign) are resolved by the cheirality test: triangulate
the bearings kept in the estimate and count points in front of all three cameras.
Without bearings (a metric tensor) a documented prior is used instead: the current view is
near the initial one (t1 . t2 > 0, phi2 close to phi1), true at the start of a run.

Angles in rad, positions up to a positive scale (|t1| = 1 in `Geometry`).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np

from firmware_py.core import cheirality_kernels
from firmware_py.core.angles import wrap as _wrap
from firmware_py.core.tensor import TensorError, TensorEstimate

__all__ = ["Candidate", "Geometry", "complex_parts", "decompose", "cheirality_score",
           "recover_geometry", "orient", "pose_from_target", "target_bearing"]


@dataclass(frozen=True)
class Candidate:
    """One geometry consistent with `sign * T` (positions up to a positive scale).

    phi1, phi2: headings of the initial and current views, rad (target frame, phi3 = 0).
    t1, t2:     (tx, tz) of the target in the initial / current camera frame.
    sign:       +1 or -1, the sign applied to the input tensor.
    residual:   relative imaginary residual of the phase condition (0 for an exact tensor).
    """

    phi1: float
    phi2: float
    t1: tuple[float, float]
    t2: tuple[float, float]
    sign: int
    residual: float


@dataclass(frozen=True)
class Geometry:
    """The chosen candidate with its pose form and evidence.

    pose1, pose2:   (x, z, phi) of the initial / current views, scaled so |t1| = 1.
    target_bearing: atan2(tx2, tz2), rad: where the target is in the current view.
    score:          fraction of triangulated bearings in front of all three views (cheirality),
                    nan when no bearings were available (prior used).
    conditioning:   how well phi1 is determined, >= 0; 0 when the current view coincides
                    with the initial one (phi1 undetermined there).
    """

    phi1: float
    phi2: float
    t1: tuple[float, float]
    t2: tuple[float, float]
    sign: int
    residual: float
    pose1: tuple[float, float, float]
    pose2: tuple[float, float, float]
    target_bearing: float
    score: float
    conditioning: float
    n_candidates: int



def _checked(T) -> np.ndarray:
    t = np.asarray(T, dtype=float)
    if t.size != 8:
        raise TensorError(f"a 1D trifocal tensor has 8 elements, got {t.size}")
    t = t.reshape(8)
    if not np.isfinite(t).all():
        raise TensorError("tensor has non-finite elements")
    if not t.any():
        raise TensorError("tensor is zero")
    return t


def complex_parts(T) -> tuple[complex, complex, complex]:
    """(mu, P, Q) of the module docstring for a tensor T (any scale)."""
    return _parts(_checked(T).tolist())


def _parts(t: list[float]) -> tuple[complex, complex, complex]:
    """`complex_parts` of a checked tensor given as 8 floats."""
    t111, t112, t121, t122, t211, t212, t221, t222 = t
    mu = complex(t112 + t121, t111 - t122)
    p = complex(t121 - t112, t111 + t122)
    q = -complex(t221 - t212, t211 + t222)
    return mu, p, q


def target_bearing(T, phi1: float) -> float:
    """Bearing (rad) of the target in the current view, atan2(tx2, tz2), for a tensor with
    the right sign and the initial heading phi1 (rad): arg(e^{i phi1} mu)."""
    mu, _, _ = complex_parts(T)
    return math.atan2(*_as_xz(cmath.exp(1j * phi1) * mu))


def _as_xz(c: complex) -> tuple[float, float]:
    """tz + i tx -> (tx, tz)."""
    return float(c.imag), float(c.real)


def _phase_condition(mu: complex, p: complex, q: complex) -> tuple[float, float, float]:
    rho = abs(mu)
    alpha = rho * (p.real - q.imag)
    beta = rho * (p.imag + q.real)
    gamma = (p * q.conjugate()).imag + rho * rho
    return alpha, beta, gamma


def conditioning(T) -> float:
    """Scale-free measure of how well phi1 is determined by T: hypot(alpha, beta) /
    (|mu| |T|); 0 when the current view coincides with the initial one."""
    t = _checked(T)
    mu, p, q = _parts(t.tolist())
    a, b, _ = _phase_condition(mu, p, q)
    den = abs(mu) * float(np.linalg.norm(t))
    return float(math.hypot(a, b) / den) if den > 0 else 0.0


def _candidate(t: list[float], phi1: float, sign: int) -> list[Candidate]:
    mu, p, q = _parts([sign * e for e in t])
    z = cmath.exp(2j * phi1) * mu
    a, b = (p + z) / 2.0, (q - 1j * z) / 2.0
    t2 = _as_xz(cmath.exp(1j * phi1) * mu)
    phi2 = 0.5 * math.atan2((a * a + b * b).imag, (a * a + b * b).real)
    scale = math.sqrt(abs(a) ** 2 + abs(b) ** 2) or 1.0
    out = []
    for k in (0, 1):
        p2 = _wrap(phi2 + k * math.pi)
        e = cmath.exp(-1j * p2)
        ae, be = a * e, b * e
        res = (abs(ae.imag) + abs(be.imag)) / scale
        out.append(Candidate(phi1=_wrap(phi1), phi2=p2, t1=(float(be.real), float(ae.real)),
                             t2=t2, sign=sign, residual=float(res)))
    return out


def decompose(T, phi1: float | None = None, signs=(1, -1)) -> list[Candidate]:
    """All geometries consistent with T (for each sign in `signs`).

    phi1 None: estimated, two roots x {phi1, phi1 + pi} x {phi2, phi2 + pi} per sign; with
    noise the nearest consistent root is used (the cosine argument is clipped). phi1 given
    (rad): only the phi2 branch is left. Raises `TensorError` on a non-finite or zero T.
    """
    t = _checked(T).tolist()
    out: list[Candidate] = []
    for sign in signs:
        if phi1 is not None:
            out.extend(_candidate(t, float(phi1), int(sign)))
            continue
        mu, p, q = _parts([sign * e for e in t])
        alpha, beta, gamma = _phase_condition(mu, p, q)
        r = math.hypot(alpha, beta)
        base = math.atan2(beta, alpha)
        spread = math.acos(max(-1.0, min(1.0, -gamma / r))) if r > 0 else 0.5 * math.pi
        arg_mu = math.atan2(mu.imag, mu.real)
        roots = (base + spread, base - spread) if spread > 1e-12 else (base,)
        for psi in roots:
            ph = 0.5 * (psi - arg_mu)
            for k in (0, 1):
                out.extend(_candidate(t, ph + k * math.pi, int(sign)))
    return out


def pose_from_target(t, phi: float) -> tuple[float, float, float]:
    """Camera pose (x, z, phi) whose frame sees the target (world origin) at t = (tx, tz)."""
    tx, tz = t
    c, s = math.cos(phi), math.sin(phi)
    return (-tx * c + tz * s, -tx * s - tz * c, float(phi))


def _candidate_poses(cands) -> np.ndarray:
    """(k, 2, 3): the (x, z, phi) of views 1 and 2 of every candidate."""
    poses = np.empty((len(cands), 2, 3))
    for c, cand in enumerate(cands):
        poses[c, 0] = pose_from_target(cand.t1, cand.phi1)
        poses[c, 1] = pose_from_target(cand.t2, cand.phi2)
    return poses


def _bearings(theta1, theta2, theta3) -> list[np.ndarray] | None:
    th = [np.ascontiguousarray(a, dtype=np.float64).reshape(-1) for a in (theta1, theta2, theta3)]
    n = th[0].size
    if n == 0 or any(a.size != n for a in th):
        return None
    return th


def _scores(cands, th: list[np.ndarray]) -> np.ndarray:
    out = np.empty(len(cands))
    cheirality_kernels.front_fractions(th[0], th[1], th[2], th[0].size, _candidate_poses(cands),
                                       len(cands), out)
    return out


def cheirality_score(cand: Candidate, theta1, theta2, theta3) -> float:
    """Fraction of bearing triplets (rad) whose least-squares triangulation lies in front of
    all three cameras (positive depth along each bearing) for the candidate geometry
    (compiled: `firmware_py.core.cheirality_kernels.front_fractions`); NaN without
    bearings or with arrays of different lengths."""
    th = _bearings(theta1, theta2, theta3)
    if th is None:
        return float("nan")
    return float(_scores([cand], th)[0])


def _prior_score(c: Candidate) -> float:
    """Without bearings: the current view is near the initial one (start of a run)."""
    n1 = math.hypot(*c.t1) or 1.0
    n2 = math.hypot(*c.t2) or 1.0
    cos_t = (c.t1[0] * c.t2[0] + c.t1[1] * c.t2[1]) / (n1 * n2)
    return cos_t + math.cos(c.phi2 - c.phi1)


def recover_geometry(estimate: TensorEstimate, phi1: float | None = None,
                     max_points: int = 200) -> Geometry:
    """The physically right geometry of an estimate.

    Sign: if `estimate.sign_known` only +1 is tried. Choice: highest cheirality score over the
    inlier bearings (at most `max_points`, evenly picked), then the smallest residual; without
    bearings, the near-start prior (`_prior_score`). Raises `TensorError` on a bad tensor.
    """
    T = _checked(estimate.tensor)
    signs = (1,) if estimate.sign_known else (1, -1)
    cands = decompose(T, phi1=phi1, signs=signs)
    th = [np.asarray(a, dtype=float).reshape(-1) for a in
          (estimate.theta1, estimate.theta2, estimate.theta3)]
    mask = np.asarray(estimate.inliers, dtype=bool).reshape(-1)
    have = th[0].size > 0 and mask.size == th[0].size and np.any(mask)
    if have:
        idx = np.flatnonzero(mask)
        if idx.size > max_points:
            idx = idx[np.linspace(0, idx.size - 1, max_points).astype(int)]
        th = [np.ascontiguousarray(a[idx]) for a in th]
        scores = _scores(cands, th)
        scored = [(float(sc), -c.residual, c) for sc, c in zip(scores, cands, strict=True)]
    else:
        scored = [(float("nan"), -c.residual, c) for c in cands]
    if have:
        best = max(scored, key=lambda s: (s[0], s[1]))
    else:
        best = max(scored, key=lambda s: (round(_prior_score(s[2]), 9), s[1]))
    c = best[2]
    n1 = math.hypot(*c.t1) or 1.0
    t1 = (c.t1[0] / n1, c.t1[1] / n1)
    t2 = (c.t2[0] / n1, c.t2[1] / n1)
    return Geometry(phi1=c.phi1, phi2=c.phi2, t1=t1, t2=t2, sign=c.sign, residual=c.residual,
                    pose1=pose_from_target(t1, c.phi1), pose2=pose_from_target(t2, c.phi2),
                    target_bearing=math.atan2(t2[0], t2[1]), score=best[0],
                    conditioning=conditioning(T), n_candidates=len(cands))


def orient(estimate: TensorEstimate, phi1: float | None = None) -> np.ndarray:
    """The estimate's tensor (2, 2, 2) with the physically right sign (cheirality)."""
    if estimate.sign_known:
        return np.asarray(_checked(estimate.tensor)).reshape(2, 2, 2).copy()
    g = recover_geometry(estimate, phi1=phi1)
    return g.sign * np.asarray(estimate.tensor, dtype=float).reshape(2, 2, 2)
