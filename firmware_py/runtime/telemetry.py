"""Messages of the telemetry channels (`firmware_py.runtime.telemetry_channels`) from the
run record's rows, snapshots and events.

`TelemetryPublisher` logs onto the channels of one `foxglove.Context`; whatever sinks
the context has (the ``run.mcap`` writer, a live WebSocket server) receive them. It is
called from one thread, the record's writer, never from the loop. Per cycle: cmd_vel,
tensor, control, timing, diagnostics, and with a true pose truth and tf; per new bearing
frame, at most every `FRAME_PERIOD_S`: bearings and their rays; periodically: the scene
(landmarks, target), the true path and a camera image; about once per second the loop's
counters. Non-finite numbers go out as null.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable

import foxglove
import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CompressedImage,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from firmware_py.core.views import form_triplets
from firmware_py.runtime.snapshot import CycleSnapshot
from firmware_py.runtime.telemetry_channels import (
    ROBOT_FRAME,
    TENSOR_NAMES,
    WORLD_FRAME,
    open_channels,
    pose_yaw,
)

FRAME_PERIOD_S = 0.1     # loop s between bearing frames (and their rays) at least
SCENE_PERIOD_S = 2.0     # loop s between repeats of the static scene (late live clients)
PATH_PERIOD_S = 1.0      # loop s between path updates
PATH_STEP_M = 0.01       # a new path point once the robot moved this far
PATH_MAX_POINTS = 2000   # beyond: every other point is dropped
IMAGE_PERIOD_S = 0.5     # loop s between camera images
RAY_LENGTH_M = 5.0
TIME_SLACK_S = 1e-6      # a period counts as elapsed this early (loop times are sums)

INLIER, OUTLIER, UNMATCHED = (Color(r=0.1, g=0.8, b=0.2, a=1.0), Color(r=0.9, g=0.2, b=0.1, a=1.0),
                              Color(r=0.6, g=0.6, b=0.6, a=0.5))

_LOG_LEVELS = {"fault": LogLevel.Error, "overrun": LogLevel.Warning,
               "bad_frame": LogLevel.Warning, "estimate_failed": LogLevel.Warning}


#: the telemetry-row columns of each per-cycle topic
CMD_VEL_KEYS = ("t", "cycle", "v_cmd", "w_cmd", "v", "w", "fb_v", "fb_w")
TENSOR_KEYS = ("t", "cycle", *TENSOR_NAMES, "trustworthy", "degeneracy", "inliers",
               "n_triplets", "residual_deg")
CONTROL_KEYS = ("t", "cycle", "y1", "y2", "yd1", "yd2", "s1", "s2", "det")
TIMING_KEYS = ("t", "cycle", "jitter_ms", "compute_ms", "overrun")
DIAGNOSTICS_KEYS = ("t", "cycle", "phase", "frame_seq", "frame_age")

_INF, _NINF = math.inf, -math.inf
_NO_SNAPSHOT = CycleSnapshot()
_encode = json.JSONEncoder(allow_nan=False, separators=(",", ":")).encode


def _pick(row: dict, keys: tuple[str, ...]) -> dict:
    """``row``'s values of ``keys``; NaN / infinities (and missing keys) as None."""
    out = {}
    for k in keys:
        v = row.get(k)
        out[k] = v if v == v and v != _INF and v != _NINF else None
    return out


def finite(x):
    """x, with NaN / infinities as None."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _json(payload: dict) -> bytes:
    return _encode({k: finite(v) for k, v in payload.items()}).encode()


def _quat_yaw(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def estimate_stage(estimate) -> str | None:
    """The estimator stage of an estimate ("baseline", "resection", or its method)."""
    if estimate is None:
        return None
    return str(estimate.info.get("stage", estimate.method))


NO_FLAG, OUTLIER_FLAG, INLIER_FLAG = 0, 1, 2
_FLAG_JSON = ("null", "false", "true")


def inlier_codes(snap: CycleSnapshot) -> np.ndarray:
    """Per feature of ``snap.frame`` (int8): `INLIER_FLAG` / `OUTLIER_FLAG` when the
    estimate was made from this frame's triplets, `NO_FLAG` for a feature that is not a
    triplet or when the estimate belongs to another frame."""
    frame, est = snap.frame, snap.estimate
    codes = np.zeros(len(frame), dtype=np.int8)
    if est is None or snap.initial is None or snap.target is None or not est.inliers.size:
        return codes
    tri = form_triplets(snap.initial, frame, snap.target)
    if len(tri) == est.inliers.size and np.array_equal(tri.theta2, est.theta2):
        order = np.argsort(frame.ids)
        at = order[np.searchsorted(frame.ids, tri.ids, sorter=order)]
        codes[at] = OUTLIER_FLAG + est.inliers.astype(np.int8)
    return codes


def bearings_json(t, frame, codes: np.ndarray, ids: str | None = None) -> bytes:
    """The /tt1d/bearings payload (bearings rounded to 1e-6 rad; inlier: true, false or
    null per feature), formatted directly: a frame has hundreds of numbers. ``ids``: the
    frame's ids already joined by commas."""
    n = len(frame)
    if ids is None:
        ids = ",".join(map(str, frame.ids.tolist()))
    bearings = ("%.6f," * n)[:-1] % tuple(frame.bearings.tolist())
    flags = ",".join([_FLAG_JSON[c] for c in codes.tolist()])
    head = _encode({"t": finite(t), "seq": int(frame.seq), "stamp": finite(frame.stamp)})
    return (f'{head[:-1]},"ids":[{ids}],"bearings_rad":[{bearings}],'
            f'"inlier":[{flags}]}}').encode()


class TelemetryPublisher:
    """Messages on the channels of ``context`` (a new one when None).

    wall_ns:       wall time of the run's start, ns since the epoch (log times are
                   wall_ns + loop time).
    image_encoder: grey image (h, w) uint8 -> JPEG bytes (vision mode; None: no images).
    """

    def __init__(self, context: foxglove.Context | None = None, *, wall_ns: int | None = None,
                 image_encoder: Callable[[np.ndarray], bytes] | None = None):
        self.context = context if context is not None else foxglove.Context()
        self.channels = open_channels(self.context)
        self.wall_ns = time.time_ns() if wall_ns is None else int(wall_ns)
        self.image_encoder = image_encoder
        self.origin = 0.0
        self.landmarks: tuple[np.ndarray, np.ndarray] | None = None
        self.counts = dict.fromkeys(self.channels, 0)
        self._last_ns = self.wall_ns
        self._frame_key = None
        self._next = {"frame": -math.inf, "scene": -math.inf, "path": -math.inf,
                      "image": -math.inf}
        self._image_seq = None
        self._path: list[tuple[float, float]] = []
        self._ids: tuple[np.ndarray, str] = (np.zeros(0, dtype=np.int64), "")

    # ------------------------------------------------------------------ plumbing
    def _ns(self, t) -> int:
        """Log time of loop time t (s since the start); never earlier than the last one."""
        if isinstance(t, (int, float)) and math.isfinite(t):
            self._last_ns = max(self._last_ns, self.wall_ns + int(round(t * 1e9)))
        return self._last_ns

    def _log(self, topic: str, msg, ns: int) -> None:
        self.channels[topic].log(msg, log_time=ns)
        self.counts[topic] += 1

    @staticmethod
    def _stamp(ns: int) -> Timestamp:
        return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def set_landmarks(self, ids, points) -> None:
        """Scene landmarks: ids (n,), points (n, 2) = (X, Z) m (simulation)."""
        self.landmarks = (np.asarray(ids, dtype=np.int64).reshape(-1),
                          np.asarray(points, dtype=float).reshape(-1, 2))

    # ------------------------------------------------------------------ cycles
    def cycle(self, row: dict, snap: CycleSnapshot | None = None) -> None:
        """Messages of one cycle: ``row`` keyed as `records.TELEMETRY_COLUMNS`."""
        t = row.get("t")
        ns = self._ns(t)
        s = snap or _NO_SNAPSHOT
        self._log("/tt1d/cmd_vel", _encode(_pick(row, CMD_VEL_KEYS)).encode(), ns)
        tensor = _pick(row, TENSOR_KEYS)
        tensor["stage"] = estimate_stage(s.estimate)
        self._log("/tt1d/tensor", _encode(tensor).encode(), ns)
        self._log("/tt1d/control", _encode(_pick(row, CONTROL_KEYS)).encode(), ns)
        timing = _pick(row, TIMING_KEYS)
        timing["overruns"], timing["missed_deadlines"] = s.overruns, s.missed_deadlines
        self._log("/tt1d/timing", _encode(timing).encode(), ns)
        diag = _pick(row, DIAGNOSTICS_KEYS)
        diag.update(fault=s.fault, stop_cause=s.stop_cause, source_status=s.source_status,
                    source_reason=s.source_reason, base_ready=s.base_ready,
                    base_error=s.base_error, bad_frames=s.bad_frames)
        self._log("/tt1d/diagnostics", _json(diag), ns)
        if snap is None:
            return
        if snap.frame is not None and (snap.frame.seq, snap.frame.stamp) != self._frame_key \
                and t is not None and t >= self._next["frame"]:
            self._frame_key = (snap.frame.seq, snap.frame.stamp)
            self._next["frame"] = t + FRAME_PERIOD_S - TIME_SLACK_S
            self._bearings(t, ns, snap)
        if snap.truth is not None:
            self._truth(t, ns, snap.truth)
        if t is not None and t >= self._next["scene"]:
            self._next["scene"] = t + SCENE_PERIOD_S - TIME_SLACK_S
            self._scene(ns)
        if snap.image is not None and self.image_encoder is not None:
            self._image(t, ns, snap.image)

    def _bearings(self, t, ns: int, snap: CycleSnapshot) -> None:
        frame = snap.frame
        codes = inlier_codes(snap)
        if not np.array_equal(self._ids[0], frame.ids):   # the same features frame to frame
            self._ids = (frame.ids, ",".join(map(str, frame.ids.tolist())))
        self._log("/tt1d/bearings", bearings_json(t, frame, codes, self._ids[1]), ns)
        origin = Point3(x=0.0, y=0.0, z=0.0)
        lines = []
        for code, colour in ((INLIER_FLAG, INLIER), (OUTLIER_FLAG, OUTLIER),
                             (NO_FLAG, UNMATCHED)):
            theta = frame.bearings[codes == code]
            ends = [Point3(x=x, y=y, z=0.0) for x, y in zip(
                (RAY_LENGTH_M * np.cos(theta)).tolist(),
                (-RAY_LENGTH_M * np.sin(theta)).tolist(), strict=True)]
            if ends:
                lines.append(LinePrimitive(
                    type=LinePrimitiveLineType.LineList, points=[origin, *ends],
                    indices=[i for k in range(len(ends)) for i in (0, k + 1)],
                    thickness=0.01 if code == NO_FLAG else 0.02, color=colour))
        entity = SceneEntity(timestamp=self._stamp(ns), frame_id=ROBOT_FRAME, id="rays",
                             frame_locked=True, lines=lines)
        self._log("/tt1d/rays", SceneUpdate(entities=[entity]), ns)

    def _truth(self, t, ns: int, pose) -> None:
        x, z, phi = (float(p) for p in pose)
        stamp = self._stamp(ns)
        rot = _quat_yaw(pose_yaw(phi))
        self._log("/tt1d/truth", PoseInFrame(timestamp=stamp, frame_id=WORLD_FRAME, pose=Pose(
            position=Vector3(x=x, y=z, z=0.0), orientation=rot)), ns)
        self._log("/tt1d/tf", FrameTransform(timestamp=stamp, parent_frame_id=WORLD_FRAME,
                                             child_frame_id=ROBOT_FRAME,
                                             translation=Vector3(x=x, y=z, z=0.0),
                                             rotation=rot), ns)
        if not self._path or math.dist(self._path[-1], (x, z)) >= PATH_STEP_M:
            self._path.append((x, z))
            if len(self._path) > PATH_MAX_POINTS:
                self._path = self._path[:-1:2] + self._path[-1:]
        if t is not None and t >= self._next["path"]:
            self._next["path"] = t + PATH_PERIOD_S - TIME_SLACK_S
            line = LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.03,
                                 points=[Point3(x=px, y=pz, z=0.0) for px, pz in self._path],
                                 color=Color(r=0.2, g=0.4, b=1.0, a=1.0))
            self._log("/tt1d/path", SceneUpdate(entities=[SceneEntity(
                timestamp=stamp, frame_id=WORLD_FRAME, id="path", lines=[line])]), ns)

    def _scene(self, ns: int) -> None:
        stamp = self._stamp(ns)
        target = SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="target", arrows=[
            ArrowPrimitive(pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0),
                                     orientation=_quat_yaw(pose_yaw(0.0))),
                           shaft_length=0.3, shaft_diameter=0.05, head_length=0.15,
                           head_diameter=0.12, color=Color(r=1.0, g=0.6, b=0.0, a=1.0))])
        entities = [target]
        if self.landmarks is not None:
            ids, pts = self.landmarks
            size = Vector3(x=0.12, y=0.12, z=0.12)
            unit = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
            entities.append(SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id="landmarks",
                                        spheres=[SpherePrimitive(pose=Pose(
                                            position=Vector3(x=float(p[0]), y=float(p[1]),
                                                             z=0.0), orientation=unit),
                                            size=size, color=Color(r=0.3, g=0.3, b=0.3, a=1.0))
                                            for p in pts]))
        self._log("/tt1d/scene", SceneUpdate(entities=entities), ns)

    def _image(self, t, ns: int, image) -> None:
        if image.seq == self._image_seq or t is None or t < self._next["image"]:
            return
        self._image_seq = image.seq
        self._next["image"] = t + IMAGE_PERIOD_S - TIME_SLACK_S
        data = self.image_encoder(image.image)
        self._log("/tt1d/camera", CompressedImage(timestamp=self._stamp(ns), frame_id="camera",
                                                  data=data, format="jpeg"), ns)

    # ------------------------------------------------------------------ counters
    def counters(self, sample: dict) -> None:
        """A /tt1d/counters message from the loop's sample ``{"t": s, "counters":
        {"origin.name": n}}``: the names grouped by origin (``bearing``, ``base``,
        ``loop``, ``record``)."""
        t = sample.get("t")
        groups: dict[str, dict] = {}
        for name, n in sample.get("counters", {}).items():
            origin, _, key = str(name).partition(".")
            groups.setdefault(origin, {})[key or origin] = int(n)
        self._log("/tt1d/counters", _encode({"t": finite(t), **groups}).encode(), self._ns(t))

    # ------------------------------------------------------------------ events
    def event(self, event: dict) -> None:
        """An event of the record (``t``: loop-clock s, ``kind``, ``message``...): a Log
        message, and for phase transitions a /tt1d/phase message."""
        t = event.get("t")
        rel = t - self.origin if isinstance(t, (int, float)) else None
        ns = self._ns(rel)
        kind = str(event.get("kind", ""))
        level = _LOG_LEVELS.get(kind, LogLevel.Info)
        if kind == "phase" and event.get("target") == "fault":
            level = LogLevel.Error
        self._log("/tt1d/log", Log(timestamp=self._stamp(ns), level=level,
                                   message=str(event.get("message", "")), name=f"tt1d.{kind}"),
                  ns)
        if kind == "phase":
            self._log("/tt1d/phase", _json({"t": rel, "from": event.get("source"),
                                            "to": event.get("target"),
                                            "cause": event.get("cause"),
                                            "reason": event.get("reason")}), ns)

    def close(self) -> None:
        """Close the channels (live clients see them unadvertised)."""
        for channel in self.channels.values():
            channel.close()
