"""The homing control law (paper section III), reproduced and hardened.

`HomingController.step(t, estimate)` is called once per cycle with the newest tensor
estimate and returns body velocities (v m/s, w rad/s) plus diagnostics. Pure and
deterministic: the time is an argument, no clock, no I/O.

Strategies (docs/control.md):
* ``paper``: step 1 = decoupling law (15) (equivalent control + switching + pole
  placement) on y = (T112 + T121, T212 + T221) tracking references (17) built from the
  initial tensor, switching (latched) to the bounded law (16) with g(T) = T222 - T211 when
  the scale-free |det(M) * T_N^m| < Th; step 2 (t > tau) = eq. (18).
* ``aligned`` (default): bootstrap (a short bounded arc until the estimate is trustworthy
  and phi1 is determined; a 90 deg dogleg if that takes long) -> align (rotate in place
  until the target is straight ahead) -> position (step 1 on the outputs rotated into the
  initial view's target frame, references from the tensor at that moment; after tau the
  final approach, `firmware_py.core.final_approach`: measure still, turn, drive) ->
  orientation (w = -k_w * heading, any heading up to +-180 deg, heading = atan2 from the
  tensor) -> done.

Departures from the printed paper, each configurable and tested (docs/control.md): M from
eq. (7) (lower-left +sin(phi1)/T_N, not the printed minus), scale-free switching test,
T_N^m in M replaced by the gain `metric_normaliser`, optional boundary layer sat(s/eps),
a heading law instead of eq. (18) when |phi2| is near or above 90 deg, the final
approach after tau.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from firmware_py.core import tensor_pose
from firmware_py.core.config import ControllerConfig
from firmware_py.core.final_approach import FinalApproach
from firmware_py.core.reasons import InvalidReason
from firmware_py.core.tensor import TensorError, TensorEstimate, normalize, tensor_rate

__all__ = ["ControlResult", "Controller", "ControllerConfig", "ControlOutput",
           "HomingController", "LAW_CODES", "decoupling_matrix"]

#: Numeric code of each law, as reported in `ControlOutput.diagnostics["law"]`.
LAW_CODES = {"none": 0.0, "bootstrap": 1.0, "align": 2.0, "decoupling": 3.0, "bounded": 4.0,
             "eq18": 5.0, "heading": 6.0, "done": 7.0, "final": 8.0}


class ControlResult(Protocol):
    """What one controller step returns, as the firmware loop and supervisor read it.

    v, w:                body velocity command, m/s and rad/s (the supervisor limits it).
    phase:               the controller's phase: "bootstrap", "align", "position",
                         "orientation" or "done".
    done:                the run is over (the loop stops the base).
    valid:               False: command zero, the estimate did not allow a command.
    invalid_reason:      why not valid (an `InvalidReason`; None when valid or unknown).
    diagnostics:         numbers for the run record (y1, y2, yd1, yd2, s1, s2, det, ...).
    fault:               "" or why the run cannot go on (with valid=False, latched until
                         `reset`): a phase outlasted its duration or its commanded path
                         (`ControllerConfig.phase_bounds`), e.g. "bootstrap: no trustworthy
                         estimate after 40.0 s / 4.00 m travelled (bounds 40 s, 6 m)". The
                         loop faults; an offline run ends.
    """

    v: float
    w: float
    phase: str
    done: bool
    valid: bool
    diagnostics: dict[str, float]
    fault: str
    invalid_reason: InvalidReason | None


class Controller(Protocol):
    """The homing law as the firmware loop drives it (`HomingController`)."""

    def reset(self) -> None:
        """Back to the start of a run (a new initial view)."""

    def step(self, t: float, estimate: TensorEstimate | None) -> ControlResult:
        """One cycle at controller time t (s) with the newest estimate (None: none)."""


@dataclass
class ControlOutput:
    """One cycle's command (a `ControlResult`). valid=False means "command zero"
    (v = w = 0), ``invalid_reason`` says why; law: the law that produced it (a
    `LAW_CODES` key)."""

    v: float
    w: float
    phase: str
    done: bool
    valid: bool
    diagnostics: dict[str, float] = field(default_factory=dict)
    law: str = "none"
    fault: str = ""
    invalid_reason: InvalidReason | None = None


def decoupling_matrix(T, phi1: float, normaliser: float, m21_sign: str = "derived"
                      ) -> np.ndarray:
    """M(T, phi1) of e' = M (v, w) - yd' for y = (T112 + T121, T212 + T221), from eq. (7):
    [[-cos(phi1)/T_N, T122 - T111], [+sin(phi1)/T_N, T222 - T211]] (T normalised, T_N in m).
    m21_sign='printed' gives eq. (9)'s -sin(phi1)/T_N."""
    t = np.asarray(T, dtype=float).reshape(8)
    s = 1.0 if m21_sign == "derived" else -1.0
    return np.array([[-math.cos(phi1) / normaliser, t[3] - t[0]],
                     [s * math.sin(phi1) / normaliser, t[7] - t[4]]])


def _sat(x: float, eps: float) -> float:
    """sat(x / eps), or sign(x) when eps == 0."""
    if eps > 0.0:
        return max(-1.0, min(1.0, x / eps))
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def _clip(x: float, lim: float) -> float:
    return max(-lim, min(lim, x))



class HomingController:
    """Stateful homing law; see the module docstring. Never raises on bad estimates."""

    def __init__(self, config: ControllerConfig | None = None, phi1: float | None = None):
        self.config = config or ControllerConfig()
        if phi1 is not None:
            phi1 = float(phi1)
            if not math.isfinite(phi1):
                raise ValueError("phi1 must be finite (rad)")
        elif self.config.phi1_mode == "known":
            raise ValueError("phi1_mode 'known' needs phi1 (rad)")
        self._phi1_given = phi1
        c = self.config
        self._eps = (c.boundary_layer if c.boundary_layer is not None else
                     (0.0 if c.strategy == "paper" else c.default_boundary_layer))
        self._norm_mode = (c.normalisation if c.normalisation != "auto" else
                           ("paper" if c.strategy == "paper" else "geometric"))
        self._bounds = c.phase_bounds()
        self._overtime = c.overtime()
        self._final = FinalApproach(
            window=c.settle_window, settle=c.position_settle, scale=c.metric_normaliser,
            time_constant=c.terminal_time_constant, max_speed=c.bounded_v,
            turn_gain=c.align_gain, max_turn_rate=c.heading_rate_max,
            turn_tolerance=math.radians(c.final_turn_tolerance_deg),
            iterations=c.final_iterations)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the start of a run (bootstrap / step 1 not yet initialised)."""
        self.phase = "bootstrap" if self.config.strategy == "aligned" else "position"
        self._t0: float | None = None          # first step time
        self._t_phase = 0.0                    # start time of the current phase
        self._prev_unit: np.ndarray | None = None   # previous oriented unit tensor (sign)
        self._prev: np.ndarray | None = None   # previous normalised tensor
        self._phi1: float | None = (self._phi1_given if self._phi1_given is not None else
                                    (0.0 if self.config.phi1_mode == "zero" else None))
        self._phi1_latched = self._phi1_given is not None or self.config.phi1_mode == "zero"
        self._t1: tuple[float, float] | None = None   # target in view 1, unit, right sign
        self._y_ini: tuple[float, float] | None = None
        self._bounded = False
        self._t_switch: float | None = None
        self._done = False
        self._last_t: float | None = None
        self._beta_prev: float | None = None    # target bearing of the last align cycle, rad
        # (unit tensor (8,), v, w, t) of the last bootstrap cycle
        self._boot_last: tuple | None = None
        self._fault = ""                         # latched `ControlOutput.fault`
        self._fault_diag: dict[str, float] = {}
        self._path = 0.0                         # commanded path of the current phase, m
        self._path_phase = self.phase            # the phase _path belongs to
        self._cmd: tuple[float, float, float] | None = None  # (v m/s, w rad/s, t s) last out
        self._dogleg: float | None = None        # bootstrap: turned so far in the dogleg, rad
        self._final_on = False                   # the final approach is running

    @property
    def phi1(self) -> float | None:
        """phi1 used by the law, rad (None until determined)."""
        return self._phi1

    @property
    def switch_time(self) -> float | None:
        """Time (s, controller clock) of the switch to the bounded law, or None."""
        return self._t_switch

    # ------------------------------------------------------------------ helpers
    def _invalid(self, reason: InvalidReason, **diag: float) -> ControlOutput:
        """Zero, valid=False, for ``reason`` (also the diagnostic ``invalid_<reason>``)."""
        d = {f"invalid_{reason.value}": 1.0, "law": 0.0}
        d.update(diag)
        return ControlOutput(0.0, 0.0, self.phase, self._done, False, d, "none",
                             invalid_reason=reason)

    def _out(self, v: float, w: float, law: str, diag: dict[str, float]) -> ControlOutput:
        c = self.config
        if not (math.isfinite(v) and math.isfinite(w)):
            return self._invalid(InvalidReason.NONFINITE_COMMAND, **diag)
        v = _clip(v, c.max_linear_velocity)
        w = _clip(w, c.max_angular_velocity)
        diag["law"] = LAW_CODES[law]
        return ControlOutput(float(v), float(w), self.phase, self._done, True, diag, law)

    def _oriented_unit(self, estimate: TensorEstimate) -> np.ndarray:
        """Unit tensor with the physically right sign: `orient` at the start, continuity after."""
        t = np.asarray(estimate.tensor, dtype=float).reshape(2, 2, 2)
        t = t / math.sqrt(sum(e * e for e in t.ravel().tolist()))
        if self._prev_unit is None:
            if not estimate.sign_known:
                t = tensor_pose.orient(estimate, phi1=self._phi1)
                t = t / float(np.linalg.norm(t))
        elif float(np.vdot(t, self._prev_unit)) < 0.0:
            t = -t
        return t

    def _normalised(self, unit: np.ndarray) -> tuple[np.ndarray, float]:
        """Scale the oriented unit tensor; returns (T, normaliser)."""
        if self._norm_mode == "paper":
            tn = normalize(unit, self._prev)
            return tn, float(np.linalg.norm(unit) / np.linalg.norm(tn))
        phi1 = self._phi1 if self._phi1 is not None else 0.0
        mu, p, q = tensor_pose.complex_parts(unit)
        z = complex(math.cos(2 * phi1), math.sin(2 * phi1)) * mu
        a, b = p + z, q - 1j * z
        nrm = 0.5 * math.sqrt(abs(a) ** 2 + abs(b) ** 2)
        if not nrm > 1e-12:
            raise TensorError("geometric normaliser |t1| vanishes")
        return unit / nrm, nrm

    def _heading(self, T: np.ndarray) -> float:
        """phi2 (rad, any value in (-pi, pi]) from the tensor and the memorised t1:
        arg(tz1 A + tx1 B) with A = tz1 e^{i phi2}, B = tx1 e^{i phi2}."""
        phi1 = self._phi1 or 0.0
        mu, p, q = tensor_pose.complex_parts(T)
        z = complex(math.cos(2 * phi1), math.sin(2 * phi1)) * mu
        a, b = (p + z) / 2.0, (q - 1j * z) / 2.0
        tx1, tz1 = self._t1
        h = tz1 * a + tx1 * b
        return math.atan2(h.imag, h.real)

    def _target_xz(self, T: np.ndarray) -> tuple[float, float]:
        """(tx2, tz2) in the normalised units: e^{i phi1} mu."""
        phi1 = self._phi1 or 0.0
        t = T.reshape(8).tolist()
        mu = complex(t[1] + t[2], t[0] - t[3])
        r = complex(math.cos(phi1), math.sin(phi1)) * mu
        return r.imag, r.real

    def _from_estimator(self, estimate: TensorEstimate | None) -> bool:
        """Take phi1 and t1 from an estimate that carries them (resection estimates:
        `firmware_py.core.estimator`), unless phi1 is given or fixed. True when taken."""
        if (estimate is None or estimate.phi1 is None or estimate.t1 is None
                or self._phi1_given is not None or self.config.phi1_mode == "zero"):
            return False
        phi1, (tx1, tz1) = float(estimate.phi1), (float(e) for e in estimate.t1)
        n = math.hypot(tx1, tz1)
        if not (math.isfinite(phi1) and math.isfinite(n) and n > 0.0):
            return False
        self._phi1, self._t1 = phi1, (tx1 / n, tz1 / n)
        self._phi1_latched = True
        return True

    def _init_geometry(self, estimate: TensorEstimate, T: np.ndarray) -> None:
        """Memorise t1 (target in the initial view, unit, right sign)."""
        if self._from_estimator(estimate):
            return
        g = tensor_pose.recover_geometry(
            TensorEstimate(tensor=T / np.linalg.norm(T), inliers=estimate.inliers,
                           residuals_rad=estimate.residuals_rad, trustworthy=True,
                           degeneracy=estimate.degeneracy, theta1=estimate.theta1,
                           theta2=estimate.theta2, theta3=estimate.theta3, sign_known=True),
            phi1=self._phi1)
        self._t1 = g.t1

    def _try_estimate_phi1(self, estimate: TensorEstimate, unit: np.ndarray,
                           t: float | None = None) -> bool:
        if self._from_estimator(estimate) or self._phi1_latched:
            return True
        cond = tensor_pose.conditioning(unit)
        if cond < self.config.bootstrap_min_conditioning:
            return False
        g = tensor_pose.recover_geometry(
            TensorEstimate(tensor=unit, inliers=estimate.inliers,
                           residuals_rad=estimate.residuals_rad, trustworthy=True,
                           degeneracy=estimate.degeneracy, theta1=estimate.theta1,
                           theta2=estimate.theta2, theta3=estimate.theta3, sign_known=True))
        phi1 = g.phi1
        if np.asarray(estimate.theta1).size == 0:
            # no bearings (a metric tensor): the candidates (two roots, phi1 or phi1 + pi)
            # give the same tensor and the near-start prior cannot split the two roots on a
            # short baseline; the tensor's response to the last cycle's motion does
            phi1 = self._motion_branch(unit, t)
            if phi1 is None:
                return False
        self._phi1 = phi1
        self._phi1_latched = True
        return True

    def _motion_branch(self, unit: np.ndarray, t: float | None) -> float | None:
        """The candidate phi1 (`tensor_pose.decompose`) that best predicts the change of the
        unit tensor since the last bootstrap cycle by eq. (7): the turn part (independent of
        phi1) plus a positive multiple (1 / |T| in m, unknown) of the forward part. None
        when there was no forward motion to judge by."""
        if self._boot_last is None or t is None:
            return None
        u0, v, w, t0 = self._boot_last
        dt = t - t0
        if not (dt > 0.0 and abs(v) > 0.0):
            return None
        u = unit.reshape(8)
        proj = np.eye(8) - np.outer(u, u)          # changes of a unit tensor are tangential
        r = (u - u0) / dt - proj @ tensor_rate(unit, 0.0, 0.0, w).reshape(8)
        best, best_res = None, math.inf
        for cand in tensor_pose.decompose(unit, signs=(1,)):
            fwd = proj @ tensor_rate(unit, cand.phi1, v, 0.0).reshape(8)
            ff = float(fwd @ fwd)
            if not ff > 0.0:
                continue
            a = float(fwd @ r) / ff
            res = float(np.linalg.norm(r - a * fwd)) if a > 0.0 else math.inf
            if res < best_res:
                best, best_res = cand.phi1, res
        return best

    # ------------------------------------------------------------------ step
    def step(self, t: float, estimate: TensorEstimate | None) -> ControlOutput:
        """One control cycle at time t (s) with the newest estimate (None = none this cycle)."""
        try:
            t = float(t)
        except (TypeError, ValueError):
            return self._invalid(InvalidReason.TIME)
        if not math.isfinite(t) or (self._last_t is not None and t < self._last_t):
            return self._invalid(InvalidReason.TIME)
        out = self._step_at(t, estimate)
        self._cmd = (out.v, out.w, t)
        return out

    def _step_at(self, t: float, estimate: TensorEstimate | None) -> ControlOutput:
        """`step` at a valid time t (s)."""
        if self._done:
            self._last_t = t
            return ControlOutput(0.0, 0.0, "done", True, True, {"law": LAW_CODES["done"]},
                                 "done")
        if self._fault:
            return self._faulted()
        self._travel(t)
        if self._t0 is not None and self._beyond_bounds(t, at_limit=False):
            return self._faulted()
        if estimate is None or not isinstance(estimate, TensorEstimate):
            return self._invalid(InvalidReason.NO_ESTIMATE)
        try:
            raw = np.asarray(estimate.tensor, dtype=float).reshape(-1).tolist()
            ok = len(raw) == 8 and all(math.isfinite(e) for e in raw) and any(raw)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            return self._invalid(InvalidReason.NONFINITE_TENSOR)
        self._last_t = t
        if self._t0 is None:
            self._t0 = t
            self._t_phase = t
        try:
            return self._dispatch(t, estimate)
        except (TensorError, ValueError, ZeroDivisionError, FloatingPointError) as exc:
            return self._invalid(InvalidReason.GEOMETRY, error=float(len(str(exc)) > 0))

    def _dispatch(self, t: float, estimate: TensorEstimate) -> ControlOutput:
        """The current phase's law on a well-formed estimate."""
        if self.phase == "bootstrap":
            return self._bootstrap(t, estimate)
        if not estimate.trustworthy:
            return self._invalid(InvalidReason.UNTRUSTWORTHY)
        if self._t1 is not None:
            self._from_estimator(estimate)    # the estimator may refine phi1 and t1
        unit = self._oriented_unit(estimate)
        if self.config.strategy == "paper" and not self._phi1_latched:
            self._try_estimate_phi1(estimate, unit)
        T, nrm = self._normalised(unit)
        if self._y_ini is None and self.config.strategy == "paper":
            self._start_position(t, estimate, T)
        self._prev_unit, self._prev = unit, T
        if self.phase == "align":
            return self._align(t, T, nrm)
        if self.phase == "position":
            return self._position(t, T, nrm)
        return self._orientation(t, T, nrm)

    # ------------------------------------------------------------------ bounds
    def _travel(self, t: float) -> None:
        """Add the last output's commanded path (|v| x elapsed, m) to the current phase's."""
        if self._path_phase != self.phase:
            self._path, self._path_phase = 0.0, self.phase
        if self._cmd is not None:
            v, _, t_cmd = self._cmd
            self._path += abs(v) * max(0.0, t - t_cmd)

    def _beyond_bounds(self, t: float, at_limit: bool) -> bool:
        """Latch the fault when the current phase has outlasted its duration (at_limit:
        or reached it) or its commanded path (`ControllerConfig.phase_bounds`)."""
        if self._path_phase != self.phase:
            self._path, self._path_phase = 0.0, self.phase
        bound = self._bounds.get(self.phase)
        if bound is None:
            return False
        max_s, max_m = bound
        elapsed = t - self._t_phase
        late = elapsed >= max_s if at_limit else elapsed > max_s
        if not (late or self._path > max_m):
            return False
        what = ("no trustworthy estimate" if self.phase == "bootstrap"
                else "not finished")
        self._fault = (f"{self.phase}: {what} after {elapsed:.1f} s / {self._path:.2f} m "
                       f"travelled (bounds {max_s:g} s, {max_m:g} m)")
        self._fault_diag = {"phase_elapsed": elapsed, "path_m": self._path}
        return True

    def _faulted(self) -> ControlOutput:
        """The latched fault: zero, valid=False, `fault` = the reason."""
        out = self._invalid(InvalidReason.FAULT, **self._fault_diag)
        out.fault = self._fault
        return out

    # ------------------------------------------------------------------ phases
    def _bootstrap(self, t: float, estimate: TensorEstimate) -> ControlOutput:
        c = self.config
        elapsed = t - self._t_phase
        diag = {"bootstrap_elapsed": elapsed}
        ready = estimate.trustworthy and elapsed >= c.bootstrap_min_duration
        if ready:
            unit = self._oriented_unit(estimate)
            if self._try_estimate_phi1(estimate, unit, t):
                T, nrm = self._normalised(unit)
                self._init_geometry(estimate, T)
                self._prev_unit, self._prev = unit, T
                self.phase, self._t_phase = "align", t
                return self._align(t, T, nrm)
        if self._beyond_bounds(t, at_limit=True):
            return self._faulted()
        diag["conditioning"] = tensor_pose.conditioning(estimate.tensor)
        speed, turn = self._bootstrap_motion(t, elapsed)
        out = self._out(speed, turn, "bootstrap", diag)
        if estimate.sign_known:   # for `_motion_branch`: this cycle's tensor and command
            u = np.asarray(estimate.tensor, dtype=float).reshape(8)
            self._boot_last = (u / float(np.linalg.norm(u)), out.v, out.w, t)
        return out

    def _bootstrap_motion(self, t: float, elapsed: float) -> tuple[float, float]:
        """(v m/s, w rad/s) of the bootstrap: the arc, then straight; after
        `bootstrap_dogleg_after` a 90 deg turn in place (at heading_rate_max, the arc's
        sense), then straight again."""
        c = self.config
        if c.bootstrap_dogleg_after is not None and elapsed >= c.bootstrap_dogleg_after:
            if self._dogleg is None:
                self._dogleg = 0.0
            elif self._cmd is not None:
                _, w_prev, t_prev = self._cmd
                self._dogleg += abs(w_prev) * max(0.0, t - t_prev)
            if self._dogleg < 0.5 * math.pi:
                sense = 1.0 if c.bootstrap_turn_rate >= 0.0 else -1.0
                return 0.0, sense * c.heading_rate_max
            return c.bootstrap_speed, 0.0
        turn = c.bootstrap_turn_rate if elapsed < c.bootstrap_turn_duration else 0.0
        return c.bootstrap_speed, turn

    def _align(self, t: float, T: np.ndarray, nrm: float) -> ControlOutput:
        c = self.config
        tx, tz = self._target_xz(T)
        beta = math.atan2(tx, tz)
        diag = {"target_bearing": beta, "phi1": self._phi1 or 0.0, "normaliser": nrm}
        crossed = (self._beta_prev is not None and beta * self._beta_prev < 0.0
                   and abs(beta) < 0.5 * math.pi)     # through 0, not through +-180 deg
        self._beta_prev = beta
        if (abs(beta) < math.radians(c.align_tolerance_deg) or crossed
                or t - self._t_phase > c.align_timeout):
            self._start_position(t, None, T)
            return self._position(t, T, nrm)
        return self._out(0.0, -_clip(c.align_gain * beta, c.heading_rate_max), "align", diag)

    def _outputs(self, T: np.ndarray) -> tuple[float, float]:
        t = T.reshape(8).tolist()
        if self.config.strategy == "paper":
            return t[1] + t[2], t[5] + t[6]
        tx, tz = self._target_xz(T)   # aligned: outputs rotated into the phi1 = 0 frame
        return tz, tx

    def _start_position(self, t: float, estimate: TensorEstimate | None, T: np.ndarray) -> None:
        if self._t1 is None:
            self._init_geometry(estimate, T) if estimate is not None else None
        self._y_ini = self._outputs(T)
        self.phase, self._t_phase = "position", t
        self._bounded = False
        self._final_on = False

    def _position(self, t: float, T: np.ndarray, nrm: float) -> ControlOutput:
        c = self.config
        tp = t - self._t_phase
        if tp > c.tau and (c.strategy == "paper" or tp > c.tau + self._overtime):
            self.phase, self._t_phase = "orientation", t
            return self._orientation(t, T, nrm)
        y1, y2 = self._outputs(T)
        r = min(tp, c.tau)                      # the reference (17) rests at 0 after tau
        k = 0.5 * (1.0 + math.cos(math.pi * r / c.tau))
        kd = -0.5 * math.pi / c.tau * math.sin(math.pi * r / c.tau)
        yd1, yd2 = self._y_ini[0] * k, self._y_ini[1] * k
        dyd1, dyd2 = self._y_ini[0] * kd, self._y_ini[1] * kd
        s1, s2 = y1 - yd1, y2 - yd2
        if tp > c.tau and self._bounded and c.strategy == "aligned":
            return self._final_approach(t, T, nrm)
        g = c.metric_normaliser
        if c.strategy == "paper":
            m11, m12, m21, m22 = decoupling_matrix(T, self._phi1 or 0.0, g,
                                                   c.m21_sign).ravel().tolist()
        else:                                   # virtual phi1 = 0 frame: y = (tz2, tx2)/N
            m11, m12, m21, m22 = -1.0 / g, -y2, 0.0, y1
        det = m11 * m22 - m12 * m21
        det_test = det * g if c.switch_test == "scale_free" else det
        eps = self._eps
        diag = {"y1": y1, "y2": y2, "yd1": yd1, "yd2": yd2, "s1": s1, "s2": s2,
                "det": det, "det_scale_free": det * g, "V": 0.5 * (s1 * s1 + s2 * s2),
                "phi1": self._phi1 or 0.0, "normaliser": nrm}
        if not self._bounded and abs(det_test) < c.th:
            self._bounded = True
            self._t_switch = t
        if self._bounded:
            v = c.bounded_v * _sat(s1, eps)
            w = -c.bounded_w * _sat(s2, eps) * ((m22 > 0.0) - (m22 < 0.0))
            return self._out(v, w, "bounded", diag)
        u1 = dyd1 - c.ksm1 * _sat(s1, eps) - c.k1 * s1
        u2 = dyd2 - c.ksm2 * _sat(s2, eps) - c.k2 * s2
        v = (m22 * u1 - m12 * u2) / det
        w = (-m21 * u1 + m11 * u2) / det
        return self._out(v, w, "decoupling", diag)

    def _final_approach(self, t: float, T: np.ndarray, nrm: float) -> ControlOutput:
        """The final approach (`FinalApproach`) on the target's position and the heading;
        orientation once it is over."""
        if not self._final_on:
            self._final.reset()
            self._final_on = True
        tx, tz = self._target_xz(T)
        cmd = self._final.step(tx, tz, self._heading(T))
        if cmd.done:
            self.phase, self._t_phase = "orientation", t
            return self._orientation(t, T, nrm)
        diag = {**cmd.diagnostics, "phi1": self._phi1 or 0.0, "normaliser": nrm}
        return self._out(cmd.v, cmd.w, "final", diag)

    def _orientation(self, t: float, T: np.ndarray, nrm: float) -> ControlOutput:
        c = self.config
        heading = self._heading(T)
        diag = {"heading": heading, "phi1": self._phi1 or 0.0, "normaliser": nrm}
        tol = math.radians(c.done_tolerance_deg)
        e = T.reshape(8).tolist()
        settled = abs(heading) < tol
        if c.strategy == "paper" and e[1] != 0.0:   # eq. (18) settles T122 / T112, not phi2
            settled = settled or (abs(heading) < 0.5 * math.pi and abs(e[3] / e[1]) < tol)
        if settled or t - self._t_phase > c.orientation_timeout:
            self._done = True
            self.phase = "done"
            return self._out(0.0, 0.0, "done", diag)
        if c.strategy == "paper" and abs(heading) < math.radians(c.heading_switch_deg) \
                and e[1] != 0.0:
            return self._out(0.0, c.k_w * e[3] / e[1], "eq18", diag)
        return self._out(0.0, -_clip(c.k_w * heading, c.heading_rate_max), "heading", diag)
