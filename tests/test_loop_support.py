"""Shared fixtures of the loop / supervisor tests (no tests here): a scripted controller, a fake
estimator, frames, and a rig that steps a `FirmwareLoop` on a `SimClock`."""

from __future__ import annotations

import math
import threading

import numpy as np

from drivers.fakes import FakeBase
from firmware_py.core.clock import SimClock
from firmware_py.core.control import ControlOutput
from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import BearingSource
from firmware_py.core.robot import RobotConfig
from firmware_py.core.tensor import TensorEstimate
from firmware_py.runtime.loop import FirmwareLoop, LoopConfig
from firmware_py.runtime.supervisor import Supervisor, SupervisorConfig

N_FEATURES = 20


class QueueBearingSource(BearingSource):
    """Frames pushed with `push` (thread-safe); `poll` returns the newest, drops older."""

    def __init__(self):
        self._lock = threading.Lock()
        self._newest: BearingFrame | object | None = None
        self.dropped = 0
        self.closed = False

    def push(self, frame) -> None:
        """Queue a frame (anything: the loop must cope with garbage too)."""
        with self._lock:
            if self._newest is not None:
                self.dropped += 1
            self._newest = frame

    def poll(self):
        with self._lock:
            frame, self._newest = self._newest, None
        return frame

    def close(self) -> None:
        self.closed = True



def frame(stamp: float, n: int = N_FEATURES, seq: int = 0, offset: float = 0.0) -> BearingFrame:
    ids = np.arange(n)
    return BearingFrame.create(ids, np.linspace(-2.5, 2.5, n) + offset, stamp=stamp, seq=seq)


def estimate(n: int = N_FEATURES, inliers: int | None = None, trustworthy: bool = True):
    inl = np.zeros(n, bool)
    inl[: n if inliers is None else inliers] = True
    t = np.arange(1.0, 9.0).reshape(2, 2, 2)
    z = np.zeros(n)
    return TensorEstimate(tensor=t / np.linalg.norm(t), inliers=inl, residuals_rad=z,
                          trustworthy=trustworthy, degeneracy=0.0, theta1=z, theta2=z, theta3=z)


class FakeEstimator:
    """Returns `quality()` estimates; counts calls. ``fail`` raises instead."""

    def __init__(self):
        self.calls = 0
        self.resets = 0
        self.inliers = None
        self.trustworthy = True
        self.fail: Exception | None = None

    def reset(self):
        """A new run (new initial view): the loop calls this when it starts one."""
        self.resets += 1

    def __call__(self, theta1, theta2, theta3):
        self.calls += 1
        if self.fail is not None:
            raise self.fail
        return estimate(len(theta1), self.inliers, self.trustworthy)


class ScriptedController:
    """Phases by controller time: ``schedule`` = [(t_from, phase), ...]; ``done_at`` (s)
    reports done; commands (v, w) from ``command(t)``; ``raise_at`` (s) raises."""

    def __init__(self, schedule=None, done_at=None, command=None, raise_at=None, clock=None,
                 slow=None):
        self.schedule = schedule or [(0.0, "bootstrap")]
        self.done_at = done_at
        self.command = command or (lambda t: (0.1, 0.05))
        self.raise_at = raise_at
        self.valid = True
        self.calls: list[tuple[float, object]] = []
        self.resets = 0
        self.clock = clock
        self.slow = slow  # (t, seconds): advance the sim clock to model a slow cycle

    def reset(self):
        self.resets += 1
        self.calls.clear()

    def step(self, t, est):
        self.calls.append((t, est))
        if self.raise_at is not None and t >= self.raise_at:
            raise RuntimeError("boom")
        if self.slow is not None and self.clock is not None and abs(t - self.slow[0]) < 1e-9:
            self.clock.advance(self.slow[1])
        phase = [p for t0, p in self.schedule if t >= t0 - 1e-12][-1]
        done = self.done_at is not None and t >= self.done_at - 1e-12
        v, w = self.command(t)
        return ControlOutput(v=v, w=w, phase="done" if done else phase, done=done,
                             valid=self.valid, diagnostics={"y1": 0.5, "det": 0.1})


class Rig:
    """A loop on a SimClock with fake base, queue source, fake estimator."""

    def __init__(self, controller=None, *, rate_hz=10.0, supervisor=None, robot=None,
                 record=None, estops=(), arm_polls=2, max_frame_age=0.35, initial_frames=1):
        self.clock = SimClock(100.0)
        self.base = FakeBase(arm_polls=arm_polls)
        self.source = QueueBearingSource()
        self.estimator = FakeEstimator()
        self.controller = controller or ScriptedController(clock=self.clock)
        if getattr(self.controller, "clock", "x") is None:
            self.controller.clock = self.clock
        cfg = LoopConfig(rate_hz=rate_hz, max_frame_age=max_frame_age, min_triplets=8,
                         initial_frames=initial_frames)
        self.supervisor = Supervisor(robot or RobotConfig(), supervisor or SupervisorConfig(),
                                     max_frame_age=max_frame_age)
        self.loop = FirmwareLoop(config=cfg, supervisor=self.supervisor,
                                 controller=self.controller, driver=self.base,
                                 source=self.source, target=frame(0.0), clock=self.clock,
                                 estimator=self.estimator, record=record, estops=estops)
        self.period = 1.0 / rate_hz
        self.frames = True
        self.seq = 0

    def auto_frames(self):
        """For `FirmwareLoop.run`: a fresh frame at every poll."""
        rig = self

        class Auto(QueueBearingSource):
            def poll(self):
                rig.seq += 1
                return frame(rig.clock.now(), seq=rig.seq)

        self.source = self.loop.source = Auto()

    def step(self, frames: bool | None = None):
        """Push a fresh frame (unless frames is False), run one cycle, advance a period."""
        now = self.clock.now()
        if self.frames if frames is None else frames:
            self.seq += 1
            self.source.push(frame(now, seq=self.seq))
        res = self.loop.run_cycle(now, now)
        self.clock.advance(self.period)
        return res

    def until(self, phase, max_cycles=1000):
        for _ in range(max_cycles):
            res = self.step()
            if str(res.phase) == str(phase):
                return res
        raise AssertionError(f"never reached {phase}; at {self.loop.phases.phase}")

    def sent_zero_at(self, t) -> bool:
        return any(abs(c[0] - t) < 1e-12 and c[1] == 0.0 and c[2] == 0.0
                   for c in self.base.commands)


def is_zero(cmd) -> bool:
    return cmd is not None and cmd.v == 0.0 and cmd.w == 0.0 and math.isfinite(cmd.v)
