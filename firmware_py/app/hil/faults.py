"""Fault injection of `tt1d hil`: the scenario's ``inject`` section at loop times.

``kill_simulator_at`` (SIGKILL of the simulator process) and ``stop_heartbeats_at``
(SIGUSR1: the CAN node stops its heartbeats) happen here, at simulated seconds of loop
time; ``refuse_mode`` / ``refuse_arm`` are the vehicle's own (its scenario file).
"""

from __future__ import annotations

import logging
import signal

log = logging.getLogger("tt1d.hil")

KILL_SIMULATOR = "kill_simulator"
STOP_HEARTBEATS = "stop_heartbeats"


class FaultSchedule:
    """The faults of ``injection`` (`hil_sim.scenario.Injection`) in time order;
    ``injected``: what was done (fault, scheduled time, loop time; s)."""

    def __init__(self, injection):
        self._pending: list[tuple[float, str]] = []
        if injection.kill_simulator_at is not None:
            self._pending.append((injection.kill_simulator_at, KILL_SIMULATOR))
        if injection.stop_heartbeats_at is not None:
            self._pending.append((injection.stop_heartbeats_at, STOP_HEARTBEATS))
        self._pending.sort()
        self.injected: list[dict] = []

    def inject_due(self, t: float | None, sim) -> None:
        """Apply to ``sim`` (a `processes.SimulatorProcess`) every fault due at loop time
        ``t`` (s; None: the loop has not started)."""
        while self._pending and t is not None and t >= self._pending[0][0]:
            at, what = self._pending.pop(0)
            if what == KILL_SIMULATOR:
                sim.sigkill()
            else:
                sim.signal(signal.SIGUSR1)
            self.injected.append({"fault": what, "at": at, "loop_t": t})
            log.warning("injected fault: %s at t=%.2f s", what, t)
