"""The controller's side of a cycle: its time, the phase its output asks for, and whether
that output was valid (and if not, its `InvalidReason`)."""

from __future__ import annotations

from firmware_py.core.control import Controller, ControlResult
from firmware_py.core.reasons import InvalidReason
from firmware_py.core.tensor import TensorEstimate
from firmware_py.runtime.phases import Phase, controller_phase
from firmware_py.runtime.supervisor import Supervisor


class ControlStep:
    """Controller time ``t`` (s): 0 when bootstrap begins, standing still while the run
    holds (the references of eq. 17 wait for the robot); `output_valid` and
    `invalid_reason` of the last output (the supervisor holds on an invalid one)."""

    def __init__(self) -> None:
        self.t = 0.0
        self._last: float | None = None     # loop time of the last step, s
        self.output_valid = True
        self.invalid_reason: InvalidReason | None = None

    def restart(self) -> None:
        """A new run (bootstrap begins): t = 0."""
        self.t, self._last, self.output_valid = 0.0, None, True

    def pause(self) -> None:
        """The run holds: t stands still until the next step."""
        self._last = None

    def step(self, now: float, supervisor: Supervisor, controller: Controller,
             estimate: TensorEstimate | None) -> ControlResult | None:
        """The controller's output at loop time ``now`` (s), through
        `Supervisor.step_controller` (None: it raised; the supervisor latched the fault)."""
        if self._last is not None:
            self.t += max(0.0, now - self._last)
        self._last = now
        out = supervisor.step_controller(controller, self.t, estimate)
        if out is None:
            self.output_valid = False
        return out

    def judge(self, out: ControlResult) -> None:
        """Keep whether ``out`` is valid, and why not."""
        self.output_valid = bool(out.valid)
        if not self.output_valid:
            self.invalid_reason = out.invalid_reason


def target_phase(out: ControlResult) -> Phase:
    """The phase ``out`` asks for (done when done); raises `PhaseError` for a name that is
    not a controller phase."""
    target = controller_phase(out.phase)
    return Phase.DONE if out.done else target


def phase_cause(out: ControlResult, target: Phase) -> str:
    """Why the phase changes: the controller's own ``reason`` diagnostic, if any."""
    reason = out.diagnostics.get("reason")
    if isinstance(reason, str) and reason:
        return f"controller: {reason}"
    return f"controller entered {target}"
