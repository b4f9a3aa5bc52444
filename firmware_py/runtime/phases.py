"""The run's phases as an explicit state machine; every transition is logged with its cause.

    idle -> arming -> bootstrap -> (align) -> position -> orientation -> done
                         \\___________ hold (zero command, resumable) ______/
    any phase -> fault (zero command, latched until `reset`, which returns to idle)

The active phases (bootstrap, align, position, orientation) mirror the controller's own
phase (`firmware_py.core.control.ControlOutput.phase`); they only move forward. `hold` goes
back to the active phase it interrupted. `done` is terminal.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable
from dataclasses import dataclass

from firmware_py.core.reasons import FaultReason, HoldReason

log = logging.getLogger("tt1d.phases")


class Phase(str, enum.Enum):
    IDLE = "idle"
    ARMING = "arming"
    BOOTSTRAP = "bootstrap"
    ALIGN = "align"
    POSITION = "position"
    ORIENTATION = "orientation"
    DONE = "done"
    HOLD = "hold"
    FAULT = "fault"

    def __str__(self) -> str:
        return self.value


#: The controller's phases, in the order a run goes through them.
ACTIVE: tuple[Phase, ...] = (Phase.BOOTSTRAP, Phase.ALIGN, Phase.POSITION, Phase.ORIENTATION)

_ALLOWED: dict[Phase, frozenset[Phase]] = {
    Phase.IDLE: frozenset({Phase.ARMING, Phase.FAULT}),
    Phase.ARMING: frozenset({Phase.BOOTSTRAP, Phase.HOLD, Phase.FAULT}),
    Phase.BOOTSTRAP: frozenset({Phase.ALIGN, Phase.POSITION, Phase.ORIENTATION, Phase.DONE,
                                Phase.HOLD, Phase.FAULT}),
    Phase.ALIGN: frozenset({Phase.POSITION, Phase.ORIENTATION, Phase.DONE, Phase.HOLD,
                            Phase.FAULT}),
    Phase.POSITION: frozenset({Phase.ORIENTATION, Phase.DONE, Phase.HOLD, Phase.FAULT}),
    Phase.ORIENTATION: frozenset({Phase.DONE, Phase.HOLD, Phase.FAULT}),
    Phase.HOLD: frozenset(set(ACTIVE) | {Phase.FAULT}),
    Phase.DONE: frozenset(),
    Phase.FAULT: frozenset({Phase.IDLE}),
}


class PhaseError(RuntimeError):
    """A transition the state machine does not allow (a bug, or a controller that went back)."""


@dataclass(frozen=True)
class Transition:
    """t: loop time, s; cause: why (human readable); reason: why, typed, for a hold or a
    fault (None for other transitions)."""

    t: float
    source: Phase
    target: Phase
    cause: str
    reason: HoldReason | FaultReason | None = None


def allowed(source: Phase, target: Phase) -> bool:
    return target in _ALLOWED[source]


def controller_phase(name: str) -> Phase:
    """The `Phase` of a controller phase name; raises PhaseError for anything else."""
    try:
        phase = Phase(str(name))
    except ValueError:
        raise PhaseError(f"controller reported an unknown phase {name!r}") from None
    if phase not in ACTIVE and phase is not Phase.DONE:
        raise PhaseError(f"controller reported phase {name!r}, which is not a controller phase")
    return phase


class PhaseMachine:
    """Current phase plus the full history of transitions.

    ``on_transition`` (optional) is called with every `Transition` (the run record uses it).
    """

    def __init__(self, on_transition: Callable[[Transition], None] | None = None):
        self.phase = Phase.IDLE
        self.resume_phase: Phase | None = None  # the active phase a hold interrupted
        self.history: list[Transition] = []
        self._on_transition = on_transition
        self.origin = 0.0  # loop time of the run start, s (for log messages)

    def go(self, target: Phase, t: float, cause: str,
           reason: HoldReason | FaultReason | None = None) -> Transition | None:
        """Move to `target` (no-op when already there) for ``cause`` (and its typed
        ``reason``); raises PhaseError if not allowed."""
        target = Phase(target)
        if target is self.phase:
            return None
        if not allowed(self.phase, target):
            raise PhaseError(f"transition {self.phase} -> {target} is not allowed ({cause})")
        if target is Phase.HOLD:
            self.resume_phase = self.phase if self.phase in ACTIVE else None
        elif self.phase is Phase.HOLD or target in (Phase.FAULT, Phase.IDLE):
            self.resume_phase = None
        tr = Transition(float(t), self.phase, target, str(cause), reason)
        self.phase = target
        self.history.append(tr)
        log.info("phase %s -> %s at t=%.3f s: %s", tr.source, tr.target, tr.t - self.origin,
                 tr.cause)
        if self._on_transition is not None:
            self._on_transition(tr)
        return tr

    @property
    def active(self) -> bool:
        return self.phase in ACTIVE
