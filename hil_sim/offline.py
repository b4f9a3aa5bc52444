"""Offline closed-loop simulation: controller -> plant -> sensor -> triplets -> estimator.

Deterministic and not real time: one cycle per 1/rate_hz simulated seconds,
    estimate (of the pose the robot is at now) -> controller.step(t, estimate) -> (v, w)
    -> plant held at (v, w) for one period (exact arc, `hil_sim.plant`).
Two tensor sources:
* ``metric``:   the ground-truth tensor of eq. (3) from the initial and the current pose,
                wrapped by `TensorEstimate.from_metric` (the paper's section V);
* ``bearings``: a seeded landmark world seen by a seeded noisy bearing sensor; the target
                view is taken at the origin (heading 0) before the run, the initial view
                at the initial pose, each the `views.average_frames` of
                ``reference_frames`` frames of the still camera
                (`BearingSensor.measure_still`); each cycle's frame is
                joined with both (`views.form_triplets`) and estimated by
                `estimator.OnlineEstimator` (tensor RANSAC, then resection; own seeded rng).
Everything random comes from one integer seed (numpy SeedSequence spawned into the world,
the sensor and the estimator streams), so a run is reproducible bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from pydantic import BaseModel, Field

from firmware_py.core.angles import wrap
from firmware_py.core.control import ControllerConfig, ControlResult, HomingController
from firmware_py.core.estimator import OnlineEstimator
from firmware_py.core.schema import STRICT
from firmware_py.core.tensor import (
    EstimationConfig,
    TensorError,
    TensorEstimate,
    metric_tensor,
    normalize,
)
from firmware_py.core.views import REFERENCE_FRAMES, average_frames, form_triplets
from hil_sim.config import PAPER_SCENE, PlantConfig, SensorConfig, WorldConfig, check_start_pose
from hil_sim.plant import Unicycle
from hil_sim.sensor import BearingSensor
from hil_sim.world import LandmarkWorld

#: The paper's four initial poses (section V, Table I): x m, z m, phi deg.
PAPER_POSES: tuple[tuple[float, float, float], ...] = (
    (-8.0, -12.0, -33.69), (-4.0, -14.0, -24.0), (0.0, -10.0, 0.0), (2.0, -19.0, -5.0))


class SimulationConfig(BaseModel):
    """Offline simulation settings (config section `simulation`).

    rate_hz:      control and sensing rate, Hz (the plant is exact between cycles).
    duration_s:   longest simulated run, s (the run ends earlier when the controller is done).
    tensor:       "metric" (ground truth, eq. 3) or "bearings" (estimated from the sensor).
    world:        how the landmark world is drawn (bearings mode).
    sensor:       bearing-sensor imperfections (bearings mode).
    reference_outliers: also put wrong matches in the target and initial views. Off by
                  default, so that `sensor.outlier_ratio` is the fraction of wrong triplets;
                  on, about 1 - (1 - r)^3 of the triplets are wrong (a wrong match of a
                  still camera persists over its frames: averaging keeps it).
    reference_frames: frames of the still camera averaged into the target view and into
                  the initial view (`views.average_frames`); 1: one frame each (the paper).
    success_position_m, success_heading_deg: a run succeeds when the controller reports done
                  and the final |x|, |z| and |phi| are within these.
    """

    model_config = STRICT

    rate_hz: float = Field(default=100.0, gt=0.0, le=10_000.0)
    duration_s: float = Field(default=200.0, gt=0.0, le=100_000.0)
    tensor: Literal["metric", "bearings"] = "metric"
    world: WorldConfig = PAPER_SCENE
    sensor: SensorConfig = SensorConfig(noise_deg=0.2, outlier_ratio=0.2)
    reference_outliers: bool = False
    reference_frames: int = Field(default=REFERENCE_FRAMES, ge=1, le=1000)
    success_position_m: float = Field(default=0.10, gt=0.0)
    success_heading_deg: float = Field(default=1.0, gt=0.0)


class StepOutput(ControlResult, Protocol):
    """A controller step as the loop reads it (`firmware_py.core.control.ControlResult`)
    plus the active law's name, for the switch time ("none" when it has none; then
    ``diagnostics["law"]``, a name or a `control.LAW_CODES` value, is read)."""

    law: str


class Controller(Protocol):
    """What the runner drives (`firmware_py.core.control.HomingController`): only
    `step`, a fresh controller per run (no `reset`)."""

    def step(self, t: float, estimate: TensorEstimate | None) -> StepOutput: ...


class CycleObserver(Protocol):
    """Sees every cycle of `run` before the plant moves (e.g. a run record): time t (s),
    the true pose, the estimate (or None), the controller's output, the (v, w) applied,
    and in bearings mode the views (initial, current, target frames) and the world."""

    def cycle(self, t: float, pose, estimate: TensorEstimate | None, output: StepOutput,
              v: float, w: float, views: tuple | None, world: LandmarkWorld | None) -> None: ...


@dataclass
class Trace:
    """Per-cycle record (arrays of equal length n; times s, poses m/rad, inputs m/s rad/s).

    tensor_true: (n, 2, 2, 2) metric tensor of eq. (3), m; tensor_est: (n, 2, 2, 2) the
    estimate handed to the controller (unit norm, sign as estimated; NaN when none);
    n_triplets, n_inliers, trustworthy, degeneracy: of each estimate (0 / False / NaN when
    none; degeneracy as in TensorEstimate);
    diagnostics: the controller's diagnostics, one array per key (NaN where missing).
    """

    t: np.ndarray
    pose: np.ndarray
    v: np.ndarray
    w: np.ndarray
    phase: list[str]
    valid: np.ndarray
    tensor_true: np.ndarray
    tensor_est: np.ndarray
    n_triplets: np.ndarray
    n_inliers: np.ndarray
    trustworthy: np.ndarray
    degeneracy: np.ndarray
    diagnostics: dict[str, np.ndarray]

    def estimate_error_deg(self) -> np.ndarray:
        """Angle (deg) between the estimated and the metric tensor as 8-vectors, sign-free
        (0: the estimate is the truth up to scale and sign); NaN where there is no estimate."""
        a = self.tensor_true.reshape(-1, 8)
        b = self.tensor_est.reshape(-1, 8)
        c = np.abs(np.einsum("ni,ni->n", a, b)) / (np.linalg.norm(a, axis=1)
                                                   * np.linalg.norm(b, axis=1))
        return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))

    def normalised(self, which: str = "true") -> np.ndarray:
        """Tensors normalised as the controller does (`tensor.normalize`), (n, 2, 2, 2).

        which="true": the metric tensor; "est": the estimate with its sign chosen to agree
        with the metric tensor (the simulation knows the truth; for plots and analysis).
        NaN rows where a tensor is missing or T_N vanishes."""
        out = np.full(self.tensor_true.shape, np.nan)
        for k in range(self.t.size):
            try:
                ref = normalize(self.tensor_true[k])
                if which == "true":
                    out[k] = ref
                elif np.all(np.isfinite(self.tensor_est[k])):
                    out[k] = normalize(self.tensor_est[k], previous=ref)
            except TensorError:
                pass
        return out


@dataclass
class SimulationResult:
    """Summary of one run (poses m, m, rad; times s). fault: the controller's
    `ControlResult.fault` that ended the run ("" when none; then done is False)."""

    initial: tuple[float, float, float]
    final: tuple[float, float, float]
    done: bool
    success: bool
    duration_s: float
    switch_time: float | None
    phase_durations: dict[str, float]
    chattering: float
    chattering_v: float
    chattering_w: float
    invalid_cycles: int
    estimate_failures: int
    tensor: str
    strategy: str
    phi1_mode: str
    seed: int
    rate_hz: float
    fault: str = ""
    trace: Trace | None = field(default=None, repr=False)

    @property
    def position_error_m(self) -> float:
        return math.hypot(self.final[0], self.final[1])

    @property
    def heading_error_deg(self) -> float:
        return math.degrees(abs(wrap(self.final[2])))

    def to_dict(self) -> dict:
        """JSON-ready summary: final {x, z, phi_deg}, switch_time, success, chattering..."""
        def pose(p):
            return {"x": p[0], "z": p[1], "phi_deg": math.degrees(wrap(p[2]))}
        return {
            "initial": pose(self.initial), "final": pose(self.final),
            "position_error_m": self.position_error_m,
            "heading_error_deg": self.heading_error_deg,
            "switch_time": self.switch_time, "success": self.success, "done": self.done,
            "duration_s": self.duration_s, "phase_durations": self.phase_durations,
            "chattering": self.chattering, "chattering_v": self.chattering_v,
            "chattering_w": self.chattering_w, "invalid_cycles": self.invalid_cycles,
            "estimate_failures": self.estimate_failures, "tensor": self.tensor,
            "strategy": self.strategy, "phi1": self.phi1_mode, "seed": self.seed,
            "rate_hz": self.rate_hz, "fault": self.fault or None,
        }


def sign_changes_per_second(u: np.ndarray, duration_s: float, eps: float = 1e-9) -> float:
    """Chattering measure: sign changes of the samples u whose |u| > eps, per second."""
    u = np.asarray(u, dtype=float)
    s = np.sign(u[np.abs(u) > eps])
    if duration_s <= 0.0 or s.size < 2:
        return 0.0
    return float(np.count_nonzero(s[1:] != s[:-1])) / duration_s


def _diag_value(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def landmark_world(seed, config: WorldConfig, initial_pose) -> LandmarkWorld:
    """The landmark world of `run` (bearings mode) for the run's seed (an int) or its
    world stream (the first of the seed's three `SeedSequence` children) and start pose."""
    if not isinstance(seed, np.random.SeedSequence):
        seed = np.random.SeedSequence(int(seed)).spawn(3)[0]
    return LandmarkWorld.random(np.random.default_rng(seed), config,
                                path=[tuple(initial_pose[:2]), (0.0, 0.0)])


def make_controller(controller_config, initial_pose):
    """A `HomingController` for the config; phi1 (rad) is passed only in phi1_mode "known"."""
    phi1 = float(initial_pose[2]) if controller_config.phi1_mode == "known" else None
    return HomingController(controller_config, phi1=phi1)


def run(initial_pose, controller_config=None, config: SimulationConfig | None = None, *,
        estimation: EstimationConfig | None = None, plant: PlantConfig | None = None,
        seed: int = 0, record: bool = True, controller: Controller | None = None,
        observer: CycleObserver | None = None) -> SimulationResult:
    """Simulate one homing run from initial_pose (x m, z m, phi rad) to the origin.

    controller_config: `firmware_py.core.control.ControllerConfig` (default: its defaults);
    `controller` overrides the controller built from it (any object with `step`).
    record=False skips the per-cycle trace (faster; the summary is the same);
    `observer` sees every cycle (`CycleObserver`).
    """
    cfg = config or SimulationConfig()
    try:
        c1 = tuple(float(p) for p in initial_pose)
    except (TypeError, ValueError):
        raise ValueError(f"initial pose must be three numbers, got {initial_pose!r}") from None
    if len(c1) != 3:
        raise ValueError(f"initial pose must be three numbers, got {initial_pose!r}")
    check_start_pose(c1)
    if controller is None:
        if controller_config is None:
            controller_config = ControllerConfig()
        controller = make_controller(controller_config, c1)
    strategy, phi1_mode = ((controller_config.strategy, controller_config.phi1_mode)
                           if controller_config is not None else ("custom", "custom"))

    world_ss, sensor_ss, est_ss = np.random.SeedSequence(int(seed)).spawn(3)
    est_rng = np.random.default_rng(est_ss)
    estimator = OnlineEstimator(estimation, est_rng)
    bearings = cfg.tensor == "bearings"
    if bearings:
        world = landmark_world(world_ss, cfg.world, c1)
        sensor = BearingSensor(world, cfg.sensor, np.random.default_rng(sensor_ss))
        k_ref, wrong = cfg.reference_frames, cfg.reference_outliers
        target_view = average_frames(sensor.measure_still((0.0, 0.0, 0.0), k_ref, 0.0,
                                                          outliers=wrong))
        initial_view = average_frames(sensor.measure_still(c1, k_ref, 0.0, outliers=wrong))

    dt = 1.0 / cfg.rate_hz
    n_max = int(math.floor(cfg.duration_s * cfg.rate_hz + 1e-9)) + 1
    body = Unicycle(c1, plant)
    rec: dict[str, list] = {k: [] for k in ("t", "pose", "v", "w", "phase", "valid", "tt",
                                             "te", "ntr", "nin", "trust", "deg",
                                             "diag")}
    vs, ws = np.zeros(n_max), np.zeros(n_max)
    phase_time: dict[str, float] = {}
    switch_time = None
    invalid = failures = 0
    done = False
    fault = ""
    k = 0
    nan_t = np.full((2, 2, 2), np.nan)
    for k in range(n_max):
        t = k * dt
        pose = body.pose
        T_true = metric_tensor(c1, pose)
        n_tr = n_in = 0
        if bearings:
            frame = initial_view if k == 0 else sensor.measure(pose, t)
            tr = form_triplets(initial_view, frame, target_view)
            n_tr = len(tr)
            try:
                est = estimator(tr.theta1, tr.theta2, tr.theta3)
                n_in = est.n_inliers
            except TensorError:
                est = None
                failures += 1
        else:
            try:
                est = TensorEstimate.from_metric(T_true)
            except TensorError:
                est = None
                failures += 1
        out = controller.step(t, est)
        v, w = float(out.v), float(out.w)
        if not (math.isfinite(v) and math.isfinite(w)):
            v = w = 0.0          # the plant never moves on garbage (it would raise)
        if not out.valid:
            invalid += 1
        diag = out.diagnostics or {}
        if switch_time is None and _is_bounded(out, diag):
            switch_time = t
        vs[k], ws[k] = v, w
        if observer is not None:
            observer.cycle(t, pose, est, out, v, w,
                           (initial_view, frame, target_view) if bearings else None,
                           world if bearings else None)
        if record:
            rec["t"].append(t)
            rec["pose"].append(pose)
            rec["v"].append(v)
            rec["w"].append(w)
            rec["phase"].append(str(out.phase))
            rec["valid"].append(bool(out.valid))
            rec["tt"].append(T_true)
            rec["te"].append(est.tensor if est is not None else nan_t)
            rec["ntr"].append(n_tr)
            rec["nin"].append(n_in)
            rec["trust"].append(bool(est.trustworthy) if est is not None else False)
            rec["deg"].append(float(est.degeneracy) if est is not None else math.nan)
            rec["diag"].append(diag)
        if out.done:
            done = True
            break
        fault = out.fault
        if fault:                # the controller gave up: the run ends where it stands
            break
        phase_time[str(out.phase)] = phase_time.get(str(out.phase), 0.0) + dt
        body.step(v, w, dt)

    n = k + 1
    duration = n * dt if not (done or fault) else k * dt
    final = body.pose
    ok = (done and abs(final[0]) <= cfg.success_position_m
          and abs(final[1]) <= cfg.success_position_m
          and math.degrees(abs(wrap(final[2]))) <= cfg.success_heading_deg)
    cv = sign_changes_per_second(vs[:n], duration)
    cw = sign_changes_per_second(ws[:n], duration)
    trace = _trace(rec) if record else None
    return SimulationResult(
        initial=c1, final=final, done=done, success=bool(ok), duration_s=duration,
        switch_time=switch_time, phase_durations=phase_time, chattering=cv + cw,
        chattering_v=cv, chattering_w=cw, invalid_cycles=invalid, estimate_failures=failures,
        tensor=cfg.tensor, strategy=strategy, phi1_mode=phi1_mode, seed=int(seed),
        rate_hz=cfg.rate_hz, fault=fault, trace=trace)


def _is_bounded(out: StepOutput, diag: dict) -> bool:
    """True when the controller says the bounded law (16) is active: `StepOutput.law`
    (or, when that is "none", diagnostics["law"] as a name or as control.LAW_CODES)."""
    law = out.law
    if not isinstance(law, str) or law == "none":
        law = diag.get("law")
    if isinstance(law, str):
        return law == "bounded"
    return _diag_value(law) == 4.0   # firmware_py.core.control.LAW_CODES["bounded"]


def _trace(rec: dict) -> Trace:
    keys = sorted({k for d in rec["diag"] for k, v in d.items()
                   if not math.isnan(_diag_value(v))})
    diags = {k: np.array([_diag_value(d.get(k, math.nan)) for d in rec["diag"]]) for k in keys}
    return Trace(
        t=np.array(rec["t"]), pose=np.array(rec["pose"]).reshape(-1, 3),
        v=np.array(rec["v"]), w=np.array(rec["w"]), phase=rec["phase"],
        valid=np.array(rec["valid"], bool),
        tensor_true=np.array(rec["tt"]).reshape(-1, 2, 2, 2),
        tensor_est=np.array(rec["te"]).reshape(-1, 2, 2, 2),
        n_triplets=np.array(rec["ntr"], int), n_inliers=np.array(rec["nin"], int),
        trustworthy=np.array(rec["trust"], bool), degeneracy=np.array(rec["deg"], float),
        diagnostics=diags)


def spread_poses(n: int = 20, d_min: float = 3.0, d_max: float = 25.0
                 ) -> list[tuple[float, float, float]]:
    """n deterministic initial poses (x m, z m, phi deg) spread over distances d_min..d_max
    from the target, the target at every bearing: distances evenly spaced, positions at
    golden-angle steps around the target, and the target's bearing in the initial view
    (hence the heading) stepping through (-180, 180) in an order unrelated to the distance."""
    out = []
    golden = math.pi * (3.0 - math.sqrt(5.0))
    for i in range(n):
        d = d_min + (d_max - d_min) * i / max(n - 1, 1)
        a = i * golden
        x, z = d * math.sin(a), -d * math.cos(a)
        beta = -math.pi + 2.0 * math.pi * (((7 * i) % n) + 0.5) / n   # target bearing, rad
        phi = wrap(math.atan2(x, -z) + beta)   # bearing theta = phi - direction to target
        out.append((round(x, 3), round(z, 3), round(math.degrees(phi), 2)))
    return out
