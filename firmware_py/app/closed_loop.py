"""One simulated homing run through the firmware loop the robot runs.

`simulate(cfg)` builds the run with `wiring.build_loop` on the sim transport
(``transport.kind: sim``: the simulated base, the landmark world and the bearing sensor of
`hil_sim`) and a `SimClock`: virtual time, so the loop never sleeps and runs its cycles as
fast as the CPU allows, deterministic for one ``transport.seed``. Everything of the
configuration acts, as on a robot: the supervisor's limits and holds, arming and the
initial view collected by the loop, the phase machine. `tt1d simulate`, `tt1d paper-table`,
offline campaign runs and the benchmarks run through here; nothing else steps a
controller outside `firmware_py.runtime`.

The run ends when the loop ends (done, fault, a stop) or after ``duration_s`` simulated
seconds (`SimulationConfig`; then it is "stopped", not done). Its result is judged
against the simulated robot's true pose (the target is the origin, heading 0). Times in
the result are loop times from the start of the run (arming included) unless named
otherwise; the switch time is counted from the start of bootstrap, the controller's
t = 0.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, Field

from firmware_py.app.config import Tt1dConfig
from firmware_py.app.wiring import build_loop, build_transport
from firmware_py.core.angles import wrap
from firmware_py.core.clock import SimClock
from firmware_py.core.control import LAW_CODES
from firmware_py.core.reasons import FaultReason, InvalidReason
from firmware_py.core.schema import STRICT, ConfigError
from firmware_py.core.tensor import TensorError, metric_tensor, normalize
from firmware_py.runtime.loop import CycleResult, LoopResult
from firmware_py.runtime.phases import Phase
from firmware_py.runtime.records import RunRecord

#: Phases in which the controller acts (its estimates count as failures when missing).
ACTIVE = frozenset({Phase.BOOTSTRAP, Phase.ALIGN, Phase.POSITION, Phase.ORIENTATION})


class SimulationConfig(BaseModel):
    """What a simulated run adds to the robot's configuration (section ``simulation`` of
    a `tt1d simulate` file).

    duration_s:   longest run, simulated s (then the run is stopped, not done).
    success_position_m, success_heading_deg: a run succeeds when the loop ends done and
                  the final |x|, |z| (m) and |phi| (deg) are within these.
    """

    model_config = STRICT

    duration_s: float = Field(default=200.0, gt=0.0, le=100_000.0)
    success_position_m: float = Field(default=0.10, gt=0.0)
    success_heading_deg: float = Field(default=1.0, gt=0.0)


@dataclass
class Trace:
    """Per-cycle record (arrays of equal length n; times s, poses m/rad, commands m/s
    rad/s as sent to the base).

    phase: the loop's phase; valid: the controller's output was valid (False when the
    controller did not step); tensor_true: (n, 2, 2, 2) metric tensor of eq. (3), m;
    tensor_est: (n, 2, 2, 2) the loop's estimate (unit norm, sign as estimated; NaN when
    none); n_inliers, trustworthy, degeneracy: of that estimate (0 / False / NaN when
    none); diagnostics: the controller's, one array per key (NaN where missing).
    """

    t: np.ndarray
    pose: np.ndarray
    v: np.ndarray
    w: np.ndarray
    phase: list[str]
    valid: np.ndarray
    tensor_true: np.ndarray
    tensor_est: np.ndarray
    n_inliers: np.ndarray
    trustworthy: np.ndarray
    degeneracy: np.ndarray
    diagnostics: dict[str, np.ndarray]

    def estimate_error_deg(self) -> np.ndarray:
        """Angle (deg) between the estimated and the metric tensor as 8-vectors, sign-free
        (0: the estimate is the truth up to scale and sign); NaN where there is no estimate."""
        a = self.tensor_true.reshape(-1, 8)
        b = self.tensor_est.reshape(-1, 8)
        with np.errstate(invalid="ignore", divide="ignore"):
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
    """Summary of one run (poses m, m, rad; times s).

    result: the loop's ("done", "fault", "stopped", "error"); fault: the supervisor's
    latched fault ("" when none), fault_reason its `FaultReason`; controller_fault: the
    controller's own `ControlResult.fault` when it faulted (a phase bound); stop_cause:
    why a stopped run stopped ("" when it did not: the duration or the wall-time limit);
    phase_durations: loop time per phase;
    invalid_cycles: controller outputs that were invalid; estimate_failures: cycles of an
    active phase without an estimate; max_speed, max_turn_rate: largest |v| (m/s) and |w|
    (rad/s) sent to the base; last_phase: the last active phase; last_invalid: why the
    last controller output was invalid (None: it was valid); counters: the loop's final
    counters; record_dir: the run record's directory (None: no record)."""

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
    result: str = ""
    fault: str = ""
    fault_reason: FaultReason | None = None
    controller_fault: str = ""
    stop_cause: str = ""
    max_speed: float = 0.0
    max_turn_rate: float = 0.0
    last_phase: str = ""
    last_invalid: InvalidReason | None = None
    counters: dict[str, int] = field(default_factory=dict, repr=False)
    record_dir: str | None = None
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
            "result": self.result, "duration_s": self.duration_s,
            "phase_durations": self.phase_durations, "chattering": self.chattering,
            "chattering_v": self.chattering_v, "chattering_w": self.chattering_w,
            "invalid_cycles": self.invalid_cycles,
            "estimate_failures": self.estimate_failures, "max_speed": self.max_speed,
            "max_turn_rate": self.max_turn_rate, "tensor": self.tensor,
            "strategy": self.strategy, "phi1": self.phi1_mode, "seed": self.seed,
            "rate_hz": self.rate_hz, "fault": self.fault or None,
            "fault_reason": None if self.fault_reason is None else self.fault_reason.value,
            "stop_cause": self.stop_cause or None,
        }


def sign_changes_per_second(u: np.ndarray, duration_s: float, eps: float = 1e-9) -> float:
    """Chattering measure: sign changes of the samples u whose |u| > eps, per second."""
    u = np.asarray(u, dtype=float)
    s = np.sign(u[np.abs(u) > eps])
    if duration_s <= 0.0 or s.size < 2:
        return 0.0
    return float(np.count_nonzero(s[1:] != s[:-1])) / duration_s


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


class CycleLog:
    """The loop's observer in a simulated run: per cycle the command sent, the phase and
    the controller's output; with ``keep_trace`` also the true pose, the tensors and the
    diagnostics (`Trace`). ``stop`` (a `FirmwareLoop.request_stop`) is asked once
    ``wall_clock()`` passes ``wall_limit_s`` after construction."""

    def __init__(self, truth: Callable[[], tuple[float, float, float]],
                 initial: tuple[float, float, float], period: float, keep_trace: bool,
                 wall_limit_s: float | None = None,
                 wall_clock: Callable[[], float] = time.monotonic):
        self.truth = truth
        self.initial = initial
        self.period = period
        self.keep_trace = keep_trace
        self.wall_clock = wall_clock
        self.wall_deadline = None if wall_limit_s is None else wall_clock() + wall_limit_s
        self.wall_limit_s = wall_limit_s
        self.stop: Callable[[str], None] | None = None
        self.v: list[float] = []
        self.w: list[float] = []
        self.phase_time: dict[str, float] = {}
        self.t_bootstrap: float | None = None
        self.switch_time: float | None = None
        self.invalid = 0
        self.failures = 0
        self.last_phase = str(Phase.IDLE)
        self.last_invalid: InvalidReason | None = None
        self.controller_fault = ""
        self.rows: dict[str, list] = {k: [] for k in ("t", "pose", "phase", "valid", "tt",
                                                      "te", "nin", "trust", "deg", "diag")}

    def __call__(self, res: CycleResult) -> None:
        cmd, out, est = res.command, res.output, res.estimate
        v = w = 0.0
        if res.sent and cmd is not None:
            v, w = cmd.v, cmd.w
        self.v.append(v)
        self.w.append(w)
        phase = str(res.phase)
        self.phase_time[phase] = self.phase_time.get(phase, 0.0) + self.period
        if res.phase is Phase.BOOTSTRAP and self.t_bootstrap is None:
            self.t_bootstrap = res.t
        if res.phase in ACTIVE:
            self.last_phase = phase
            if est is None:
                self.failures += 1
        diag = {} if out is None else (out.diagnostics or {})
        if out is not None:
            if not out.valid:
                self.invalid += 1
            self.last_invalid = out.invalid_reason
            if out.fault:
                self.controller_fault = out.fault
            if self.switch_time is None and _number(diag.get("law")) == LAW_CODES["bounded"]:
                self.switch_time = res.t - (self.t_bootstrap or 0.0)
        if self.keep_trace:
            self._row(res, est, out, diag)
        if (self.wall_deadline is not None and self.stop is not None
                and self.wall_clock() > self.wall_deadline):
            self.stop(f"wall-time limit {self.wall_limit_s:g} s")
            self.wall_deadline = None

    def _row(self, res: CycleResult, est, out, diag: dict) -> None:
        pose = self.truth()
        r = self.rows
        r["t"].append(res.t)
        r["pose"].append(pose)
        r["phase"].append(str(res.phase))
        r["valid"].append(bool(out.valid) if out is not None else False)
        r["tt"].append(metric_tensor(self.initial, pose))
        r["te"].append(est.tensor if est is not None else np.full((2, 2, 2), np.nan))
        r["nin"].append(est.n_inliers if est is not None else 0)
        r["trust"].append(bool(est.trustworthy) if est is not None else False)
        r["deg"].append(float(est.degeneracy) if est is not None else math.nan)
        r["diag"].append(diag)

    def trace(self) -> Trace:
        r = self.rows
        keys = sorted({k for d in r["diag"] for k, v in d.items()
                       if not math.isnan(_number(v))})
        diags = {k: np.array([_number(d.get(k, math.nan)) for d in r["diag"]]) for k in keys}
        return Trace(
            t=np.array(r["t"]), pose=np.array(r["pose"]).reshape(-1, 3),
            v=np.array(self.v), w=np.array(self.w), phase=r["phase"],
            valid=np.array(r["valid"], bool),
            tensor_true=np.array(r["tt"]).reshape(-1, 2, 2, 2),
            tensor_est=np.array(r["te"]).reshape(-1, 2, 2, 2),
            n_inliers=np.array(r["nin"], int), trustworthy=np.array(r["trust"], bool),
            degeneracy=np.array(r["deg"], float), diagnostics=diags)


def simulate(cfg: Tt1dConfig, sim: SimulationConfig | None = None, *, trace: bool = False,
             record: RunRecord | bool = False, record_name: str = "simulate",
             config_dump: dict | None = None, wall_limit_s: float | None = None,
             wall_clock: Callable[[], float] = time.monotonic) -> SimulationResult:
    """One homing run of ``cfg`` (transport kind sim) on virtual time; see the module
    docstring. ``trace``: keep the per-cycle `Trace`; ``record``: write a run record
    (True: under ``cfg.logging.root_dir``, ``<date-time>-<record_name>/``, written on this
    thread); ``wall_limit_s``: stop the run after this much wall time (s, ``wall_clock``).
    Raises ConfigError for another transport."""
    if cfg.transport.kind != "sim":
        raise ConfigError("transport.kind", [f"a simulated run needs transport kind 'sim', "
                                             f"got {cfg.transport.kind!r}"])
    sim = sim or SimulationConfig()
    clock = SimClock()
    transport = build_transport(cfg, clock)
    c1 = transport.truth()               # the start pose (x m, z m, phi rad)
    log = CycleLog(transport.truth, c1, 1.0 / cfg.loop.rate_hz, trace, wall_limit_s,
                   wall_clock)
    built = build_loop(cfg, clock=clock, transport=transport, record=record,
                       record_threaded=False, record_name=record_name,
                       config_dump=config_dump, observer=log)
    log.stop = built.loop.request_stop
    try:
        result = built.loop.run(max_cycles=int(math.floor(sim.duration_s * cfg.loop.rate_hz
                                                          + 1e-9)) + 1)
    finally:
        transport.close()
    out = _summary(cfg, sim, c1, log, result, built.loop.t_start or 0.0, clock.now())
    out.record_dir = None if built.record is None else str(built.record.path)
    return out


def _summary(cfg: Tt1dConfig, sim: SimulationConfig, c1, log: CycleLog, result: LoopResult,
             t_start: float, t_end: float) -> SimulationResult:
    final = tuple(float(p) for p in log.truth())
    done = result.result == "done"
    ok = (done and abs(final[0]) <= sim.success_position_m
          and abs(final[1]) <= sim.success_position_m
          and math.degrees(abs(wrap(final[2]))) <= sim.success_heading_deg)
    duration = max(0.0, t_end - t_start)
    v, w = np.asarray(log.v), np.asarray(log.w)
    cv = sign_changes_per_second(v, duration)
    cw = sign_changes_per_second(w, duration)
    return SimulationResult(
        initial=c1, final=final, done=done, success=bool(ok), duration_s=duration,
        switch_time=log.switch_time, phase_durations=log.phase_time, chattering=cv + cw,
        chattering_v=cv, chattering_w=cw, invalid_cycles=log.invalid,
        estimate_failures=log.failures, tensor=cfg.transport.tensor,
        strategy=cfg.controller.strategy, phi1_mode=cfg.controller.phi1_mode,
        seed=int(cfg.transport.seed), rate_hz=cfg.loop.rate_hz, result=result.result,
        fault=result.fault or "", fault_reason=result.fault_reason,
        controller_fault=log.controller_fault, stop_cause=result.stop_cause or "",
        max_speed=float(np.max(np.abs(v))) if v.size else 0.0,
        max_turn_rate=float(np.max(np.abs(w))) if w.size else 0.0,
        last_phase=log.last_phase, last_invalid=log.last_invalid,
        counters=dict(result.counters), trace=log.trace() if log.keep_trace else None)
