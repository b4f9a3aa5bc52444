"""The ``loop`` section of the configuration: the fixed-rate loop's rate and timing, when
a bearing frame is stale, and how the initial view is taken (`firmware_py.runtime.loop`)."""

from __future__ import annotations

from pydantic import BaseModel, Field

from firmware_py.core.clock import TimeScale
from firmware_py.core.schema import STRICT
from firmware_py.core.views import REFERENCE_FRAMES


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
