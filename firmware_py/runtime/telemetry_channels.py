"""The telemetry channels: one table of topics and schemas for the run record's
``run.mcap`` (`firmware_py.runtime.mcap_record`) and the live Foxglove server
(`firmware_py.app.live`); both are sinks of the same `foxglove.Context`, so they carry
the same channels by construction.

Foxglove types (protobuf) where one fits, JSON with a JSON schema otherwise. Times: every
message is logged at ``log_time = wall time of the record's start + loop time`` (ns), the
JSON payloads carry the loop time ``t`` (s since the run started) and the ``cycle``.

3-D frames: ``world`` is the task plane with x = the paper's x and y = its z (m), z up;
the target pose is its origin, facing +y. ``base_link`` is the robot, x forward, y left
(body -x), z up: the transform world -> base_link is the pose (x, z, phi) with yaw
``phi + pi/2`` (`pose_yaw`). A bearing theta (rad, toward body +x) is the direction
``(cos theta, -sin theta)`` in base_link.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import foxglove
from foxglove import channels as fgc

WORLD_FRAME = "world"
ROBOT_FRAME = "base_link"

TENSOR_NAMES = tuple(f"T{i}{j}{k}" for i in (1, 2) for j in (1, 2) for k in (1, 2))

NUMBER = {"type": ["number", "null"]}
INTEGER = {"type": ["integer", "null"]}
BOOLEAN = {"type": ["boolean", "null"]}
STRING = {"type": ["string", "null"]}


def _doc(base: dict, text: str) -> dict:
    return {**base, "description": text}


def _schema(title: str, description: str, props: dict) -> dict:
    return {"type": "object", "title": title, "description": description,
            "properties": {"t": _doc(NUMBER, "loop time since the run started, s"),
                           "cycle": _doc(INTEGER, "loop cycle number"), **props}}


CMD_VEL = _schema("tt1d.CmdVel", "velocity command of the cycle", {
    "v_cmd": _doc(NUMBER, "linear velocity asked by the controller, m/s"),
    "w_cmd": _doc(NUMBER, "angular velocity asked by the controller, rad/s"),
    "v": _doc(NUMBER, "linear velocity sent after the supervisor's limits, m/s"),
    "w": _doc(NUMBER, "angular velocity sent after the supervisor's limits, rad/s"),
    "fb_v": _doc(NUMBER, "base's measured linear velocity, m/s"),
    "fb_w": _doc(NUMBER, "base's measured angular velocity, rad/s"),
})

TENSOR = _schema("tt1d.Tensor", "the tensor estimate in use", {
    **{n: _doc(NUMBER, f"{n} of the tensor normalised by tensor.normalize") for n in TENSOR_NAMES},
    "trustworthy": _doc(BOOLEAN, "the estimator's trust flag"),
    "degeneracy": _doc(NUMBER, "start degeneracy, 0..1"),
    "inliers": _doc(INTEGER, "RANSAC inliers"),
    "n_triplets": _doc(INTEGER, "features seen in the three views"),
    "residual_deg": _doc(NUMBER, "RMS transfer residual of the inliers, deg"),
    "stage": _doc(STRING, "estimator stage: baseline, resection, metric"),
})

CONTROL = _schema("tt1d.Control", "the controller's outputs (paper, step 1)", {
    "y1": _doc(NUMBER, "output y1 = T112 + T121"), "y2": _doc(NUMBER, "output y2 = T212 + T221"),
    "yd1": _doc(NUMBER, "reference of y1"), "yd2": _doc(NUMBER, "reference of y2"),
    "s1": _doc(NUMBER, "sliding surface s1"), "s2": _doc(NUMBER, "sliding surface s2"),
    "det": _doc(NUMBER, "det(M) of the decoupling matrix"),
})

TIMING = _schema("tt1d.Timing", "loop timing of the cycle", {
    "jitter_ms": _doc(NUMBER, "wake-up jitter (wake - deadline), ms"),
    "compute_ms": _doc(NUMBER, "cycle compute time, ms"),
    "overrun": _doc(BOOLEAN, "the cycle ended after the next deadline"),
    "overruns": _doc(INTEGER, "overruns so far"),
    "missed_deadlines": _doc(INTEGER, "deadlines skipped so far"),
})

DIAGNOSTICS = _schema("tt1d.Diagnostics", "phase, supervisor and inputs", {
    "phase": _doc(STRING, "loop phase after the cycle"),
    "frame_seq": _doc(INTEGER, "sequence number of the newest bearing frame"),
    "frame_age": _doc(NUMBER, "age of the newest bearing frame, s"),
    "fault": _doc(STRING, "the supervisor's latched fault"),
    "stop_cause": _doc(STRING, "why a stop was requested"),
    "source_status": _doc(STRING, "bearing source status (ok, camera_error, ...)"),
    "source_reason": _doc(STRING, "bearing source's account of its status"),
    "base_ready": _doc(BOOLEAN, "base reports ready"),
    "base_error": _doc(STRING, "base error"),
    "bad_frames": _doc(INTEGER, "malformed frames so far"),
})

COUNTER_GROUP = {"type": "object", "additionalProperties": {"type": "integer"}}
COUNTERS = {"type": "object", "title": "tt1d.Counters",
            "description": "counters so far, by origin (names: docs/runtime.md, Counters)",
            "properties": {"t": _doc(NUMBER, "loop time since the run started, s"),
                           "bearing": _doc(COUNTER_GROUP, "the bearing source's counters"),
                           "base": _doc(COUNTER_GROUP, "the base driver's counters"),
                           "loop": _doc(COUNTER_GROUP, "the loop's counters"),
                           "record": _doc(COUNTER_GROUP, "the run record's counters")}}

PHASE = {"type": "object", "title": "tt1d.Phase", "description": "a phase transition",
         "properties": {"t": _doc(NUMBER, "loop time since the run started, s"),
                        "from": STRING, "to": STRING, "cause": STRING,
                        "reason": _doc(STRING, "why, typed: a HoldReason or FaultReason "
                                               "value (null for other transitions)")}}

BEARINGS = {"type": "object", "title": "tt1d.Bearings",
            "description": "the current bearing frame",
            "properties": {"t": _doc(NUMBER, "loop time since the run started, s"),
                           "seq": INTEGER, "stamp": _doc(NUMBER, "capture time, loop clock s"),
                           "ids": {"type": "array", "items": {"type": "integer"}},
                           "bearings_rad": {"type": "array", "items": {"type": "number"},
                                            "description": "rad, rounded to 1e-6"},
                           "inlier": {"type": "array", "items": BOOLEAN,
                                      "description": "RANSAC inlier (null: not a triplet)"}}}


@dataclass(frozen=True)
class Topic:
    """A channel: topic name, its schema (a JSON schema dict, or the foxglove channel
    class of a foxglove.* message) and when it is written."""

    name: str
    schema: dict | type
    when: str

    @property
    def schema_name(self) -> str:
        if isinstance(self.schema, dict):
            return self.schema["title"]
        return "foxglove." + self.schema.__name__.removesuffix("Channel")


TOPICS: tuple[Topic, ...] = (
    Topic("/tt1d/cmd_vel", CMD_VEL, "every cycle"),
    Topic("/tt1d/tensor", TENSOR, "every cycle"),
    Topic("/tt1d/control", CONTROL, "every cycle"),
    Topic("/tt1d/timing", TIMING, "every cycle"),
    Topic("/tt1d/diagnostics", DIAGNOSTICS, "every cycle"),
    Topic("/tt1d/phase", PHASE, "every phase transition"),
    Topic("/tt1d/counters", COUNTERS, "every second"),
    Topic("/tt1d/log", fgc.LogChannel, "every event (phase, fault, overrun, ...)"),
    Topic("/tt1d/bearings", BEARINGS, "new bearing frames, at most 10 Hz"),
    Topic("/tt1d/truth", fgc.PoseInFrameChannel, "every cycle with a true pose (simulation)"),
    Topic("/tt1d/tf", fgc.FrameTransformChannel, "every cycle with a true pose: world -> "
          "base_link"),
    Topic("/tt1d/scene", fgc.SceneUpdateChannel, "landmarks and target, at the start and "
          "every 2 s"),
    Topic("/tt1d/rays", fgc.SceneUpdateChannel, "inlier / outlier bearing rays in "
          "base_link, with /tt1d/bearings"),
    Topic("/tt1d/path", fgc.SceneUpdateChannel, "the true path so far, every 1 s"),
    Topic("/tt1d/camera", fgc.CompressedImageChannel, "camera frames (vision mode), JPEG, "
          "at most 2 Hz"),
)

TOPIC_NAMES = tuple(t.name for t in TOPICS)


def open_channels(context: foxglove.Context) -> dict:
    """Every channel of `TOPICS` on ``context``, by topic name."""
    out = {}
    for topic in TOPICS:
        if isinstance(topic.schema, dict):
            out[topic.name] = foxglove.Channel(topic.name, schema=topic.schema, context=context)
        else:
            out[topic.name] = topic.schema(topic.name, context=context)
    return out


def pose_yaw(phi: float) -> float:
    """Yaw (rad, from world +x, counter-clockwise) of base_link for the heading phi (rad)."""
    return phi + 0.5 * math.pi
