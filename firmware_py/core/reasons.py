"""Why a run holds, faults, rejects a frame or gets no command: typed reasons.

Each reason travels as an enum member (with a human-readable detail beside it) from where
it arises to where it is counted, recorded and shown; nothing parses a reason out of
text. The members are strings (``class X(str, Enum)``, Python 3.10 has no ``StrEnum``)
whose value is the name counters and records use: ``loop.holds_stale_frames``,
``loop.bad_frames_type``, ``bearing.bad_magic``, the controller's ``invalid_geometry``
diagnostic, ``"fault_reason": "estop"`` in summary.json.
"""

from __future__ import annotations

import enum


class Reason(str, enum.Enum):
    """A typed reason; `str` and `format` give its value."""

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)


class HoldReason(Reason):
    """Why the supervisor holds (`firmware_py.runtime.supervisor.Supervisor.assess`);
    a hold entered for a reason counts as ``loop.holds_<value>``."""

    STALE_FRAMES = "stale_frames"        # the newest frame is older than max_frame_age
    NO_ESTIMATE = "no_estimate"          # no estimate for longer than estimate_timeout
    FEW_INLIERS = "few_inliers"          # fewer than min_inliers RANSAC inliers
    UNTRUSTWORTHY = "untrustworthy"      # an untrustworthy estimate outside bootstrap
    OUTPUT_INVALID = "output_invalid"    # the controller's output is invalid (`InvalidReason`)
    STOP = "stop"                        # a stop was requested (SIGINT, SIGTERM)
    RECOVERING = "recovering"            # in hold: waiting for fresh frames, usable estimate
    NO_RESUME_PHASE = "no_resume_phase"  # in hold: no active phase to go back to


class FaultReason(Reason):
    """Why a run faults (latched by `Supervisor.trip` until reset)."""

    ESTOP = "estop"                                # an e-stop input, or a failing one
    MAX_RUN_TIME = "max_run_time"                  # the run lasted longer than max_run_time
    ARM_TIMEOUT = "arm_timeout"                    # base not ready arm_timeout after start
    NO_FEEDBACK = "no_feedback"                    # the base never reported feedback
    BASE_ERROR = "base_error"                      # `BaseFeedback.error` after arming
    FEEDBACK_LOST = "feedback_lost"                # nothing from the base for feedback_timeout
    BASE_NOT_READY = "base_not_ready"              # the base is no longer ready
    HOLD_TOO_LONG = "hold_too_long"                # a hold lasted longer than max_hold_time
    CONTROLLER_EXCEPTION = "controller_exception"  # the controller raised
    CONTROLLER_FAULT = "controller_fault"          # `ControlResult.fault` (a phase bound)
    CONTROLLER_PHASE = "controller_phase"          # an unknown phase, or one going back
    DRIVER_FAILED = "driver_failed"                # the base driver raised (open/arm/poll/send)
    SOURCE_FAILED = "source_failed"                # the bearing source raised
    RESET_FAILED = "reset_failed"                  # the controller or estimator reset raised
    RECORD_LOST = "record_lost"                    # the run record is lost (stop_on_loss)
    INTERNAL_ERROR = "internal_error"              # any other exception inside a cycle


class BadFrameReason(Reason):
    """Why outside data was rejected (`firmware_py.core.frames.BadFrameError.reason`):
    a bearing frame (counted as ``loop.bad_frames_<value>`` by the loop, as
    ``bearing.bad_<value>`` by a bearing source) or a CANSimple message (counted as
    ``base.garbage_<value>``, `drivers.cansimple`)."""

    TYPE = "type"              # the bearing source returned something not a BearingFrame
    FUTURE = "future"          # the frame is stamped in the future
    CONTENT = "content"        # ids / bearings / stamp invalid (`BearingFrame.create`)
    SIZE = "size"              # bearing datagram: wrong length
    MAGIC = "magic"            # bearing datagram: not b"TT1B"
    VERSION = "version"        # bearing datagram: another wire version
    FLAGS = "flags"            # bearing datagram: reserved flag bits set
    AUTH = "auth"              # bearing datagram: missing or wrong authentication tag
    STAMP = "stamp"            # bearing datagram: non-finite stamp or negative age
    OTHER = "other"            # a BadFrameError of another kind
    EXTENDED_ID = "extended_id"          # CAN: a 29-bit id
    REMOTE_OR_ERROR = "remote_or_error"  # CAN: a remote or error frame tt1d does not take
    UNKNOWN_CMD = "unknown_cmd"          # CAN: a command id outside the tt1d subset
    DLC = "dlc"                          # CAN: too few data bytes for the message
    NON_FINITE = "non_finite"            # CAN: a non-finite float signal
    DECODE = "decode"                    # CAN: the DBC cannot decode the payload


class InvalidReason(Reason):
    """Why a controller output is invalid (`ControlResult.invalid_reason`; the
    controller also records it as the diagnostic ``invalid_<value>`` = 1)."""

    TIME = "time"                            # a non-finite or backwards controller time
    NO_ESTIMATE = "no_estimate"              # no estimate (or not a TensorEstimate)
    NONFINITE_TENSOR = "nonfinite_tensor"    # the estimate's tensor is not finite
    GEOMETRY = "geometry"                    # the law raised a tensor or numeric error
    UNTRUSTWORTHY = "untrustworthy"          # an untrustworthy estimate past bootstrap
    NONFINITE_COMMAND = "nonfinite_command"  # the law gave a non-finite (v, w)
    FAULT = "fault"                          # the controller's fault is latched
