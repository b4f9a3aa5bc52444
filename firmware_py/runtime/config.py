"""The runtime's configuration sections, light to import (no numba, no estimator): the
loop's (`LoopConfig`, section ``loop``) and the supervisor's (`SupervisorConfig`, section
``supervisor``). `firmware_py.runtime.loop` and `firmware_py.runtime.supervisor` use them
from here.
"""

from __future__ import annotations

from pydantic import BaseModel, Field

from firmware_py.core.clock import TimeScale
from firmware_py.core.config import REFERENCE_FRAMES
from firmware_py.core.schema import STRICT, SafePath


class LoopConfig(BaseModel):
    """The fixed-rate loop.

    rate_hz:           cycle rate, Hz.
    max_frame_age:     a bearing frame older than this is stale (hold), s.
    min_triplets:      the initial view needs this many features shared with the target.
    initial_frames:    consecutive fresh frames of the still robot averaged into the
                       initial view (`views.average_frames`; 1: the first usable frame).
    spin_s:            busy-wait at the end of each sleep to cut wake-up jitter, s.
    time_scale:        simulated seconds per wall second (sim transport, or a HIL simulator
                       peer with ``transport.hil``; 1 = real time; `check_time_scale`).
    realtime_priority: SCHED_FIFO priority to request (1-99; None: normal scheduling).
    """

    model_config = STRICT

    rate_hz: float = Field(default=30.0, gt=0.0, le=1000.0)
    max_frame_age: float = Field(default=0.5, gt=0.0)
    min_triplets: int = Field(default=8, ge=5)
    initial_frames: int = Field(default=REFERENCE_FRAMES, ge=1, le=1000)
    spin_s: float = Field(default=0.002, ge=0.0, le=0.01)
    time_scale: TimeScale = 1.0
    realtime_priority: int | None = Field(default=None, ge=1, le=99)


class SupervisorConfig(BaseModel):
    """Safety policy (times in s, loop clock).

    min_inliers:        fewer RANSAC inliers than this makes the estimate unusable.
    estimate_timeout:   hold after the estimate has been unusable this long.
    feedback_timeout:   fault when the base has sent nothing for this long.
    arm_timeout:        fault when the base is not ready this long after the start.
    max_run_time:       fault when the run lasts longer (None: no limit).
    max_hold_time:      fault when a hold lasts longer (None: hold forever).
    hold_recovery_time: frames fresh and no unusable stretch over estimate_timeout this
                        long since a usable estimate ends a hold (on a usable one).
    estop_file:         e-stop while this file exists (None: no file input).
    """

    model_config = STRICT

    min_inliers: int = Field(default=8, ge=5)
    estimate_timeout: float = Field(default=1.0, ge=0.0)
    feedback_timeout: float = Field(default=0.5, gt=0.0)
    arm_timeout: float = Field(default=10.0, gt=0.0)
    max_run_time: float | None = Field(default=600.0, gt=0.0)
    max_hold_time: float | None = Field(default=30.0, gt=0.0)
    hold_recovery_time: float = Field(default=0.5, ge=0.0)
    estop_file: SafePath | None = None
