"""The thread beside the loop of `tt1d hil`: fault injection at loop times
(`faults.FaultSchedule`), the wall-time limit, and the progress display on stderr."""

from __future__ import annotations

import logging
import sys
import threading
import time

from firmware_py.app.hil.faults import FaultSchedule
from hil_sim.scenario import pose_error

log = logging.getLogger("tt1d.hil")

PROGRESS_PERIOD = 1.0     # wall s between progress lines
POLL_PERIOD = 0.02        # wall s between checks of the loop time


class Monitor:
    """Reads the loop's phase and clock and the simulator's last true pose; touches
    nothing of the loop but `trigger_estop` (after ``max_wall_time`` wall s). On a
    terminal the progress refreshes one line; elsewhere it prints one line per update."""

    def __init__(self, loop, sim, sc, stream=None):
        self.loop = loop
        self.sim = sim
        self.sc = sc
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.faults = FaultSchedule(sc.inject)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hil-monitor", daemon=True)
        self.wall0 = time.monotonic()
        self.progress_lines = 0

    @property
    def injected(self) -> list[dict]:
        return self.faults.injected

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if self.tty and self.progress_lines:
            self.stream.write("\n")
            self.stream.flush()

    def loop_time(self) -> float | None:
        """Simulated s since the loop started (None before)."""
        t0 = self.loop.t_start
        return None if t0 is None else self.loop.clock.now() - t0

    def _run(self) -> None:
        next_progress = time.monotonic()
        while not self._stop.wait(POLL_PERIOD):
            t = self.loop_time()
            self.faults.inject_due(t, self.sim)
            if time.monotonic() - self.wall0 > self.sc.max_wall_time:
                self.loop.trigger_estop(f"tt1d hil: max_wall_time {self.sc.max_wall_time:g} s "
                                        "exceeded")
            if time.monotonic() >= next_progress:
                next_progress += PROGRESS_PERIOD
                try:
                    self._progress(t)
                except Exception:
                    log.exception("hil: progress display failed")

    def progress_text(self, t: float | None) -> str:
        pose = self.sim.truth.pose
        if pose is not None:
            d, h = pose_error(pose)
            where = f"true distance {d:6.3f} m  heading {h:+7.2f} deg"
        else:
            where = "true distance   ?"
        ts = "-" if t is None else f"{t:6.1f}"
        return (f"hil {self.sc.transport} x{self.sc.time_scale:g}: phase "
                f"{str(self.loop.phases.phase):<11} {where}  t {ts} s "
                f"(wall {time.monotonic() - self.wall0:5.1f} s)")

    def _progress(self, t: float | None) -> None:
        text = self.progress_text(t)
        try:
            if self.tty:
                self.stream.write("\r\x1b[K" + text)
            else:
                self.stream.write(text + "\n")
            self.stream.flush()
            self.progress_lines += 1
        except (OSError, ValueError):
            pass
