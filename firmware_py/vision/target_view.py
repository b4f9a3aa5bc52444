"""The taught target view (view 3) and its file format.

File format ("tt1d-target-view", version 1): a NumPy ``.npz`` archive (zip, no pickles)
with these members:

============  ==========  ===============================================================
member        dtype       content
============  ==========  ===============================================================
header        uint8 (m,)  UTF-8 JSON object (below)
uv            f8 (n, 2)   keypoint positions (u, v), px, sub-pixel, full-resolution image
size          f4 (n,)     keypoint diameter, px
angle         f4 (n,)     keypoint orientation, deg (OpenCV convention, -1: none)
response      f4 (n,)     detector response
octave        i4 (n,)     pyramid level the keypoint was found at
descriptors   u1 or f4    (n, d) descriptors (binary: ORB/AKAZE uint8; SIFT float32)
bearings      f8 (n,)     bearing of each keypoint, rad, NOTES §1 convention
image         u1 (h, w)   the grey image the keypoints come from
============  ==========  ===============================================================

JSON header: ``format`` ("tt1d-target-view"), ``version`` (1), ``detector`` ("orb",
"akaze", "sift"), ``n_features``, ``image_shape`` [h, w], ``calibration`` (the resolved
`CameraModel.calibration()` dict), ``fingerprint`` (its short hash), ``frames`` (frames
used at teaching), ``created`` (ISO time, informative) and ``stability`` (teaching
statistics, informative).

The feature id of keypoint i is i: the bearing frames of the front end use these ids,
so `firmware_py.core.views.form_triplets` joins views on them.

Loading checks everything: a wrong format, a newer version, missing members,
inconsistent shapes, non-finite values, bearings that do not follow from the stored
calibration, or (given the current camera) a calibration that differs, each raise a
`TargetViewError` that says what is wrong. Files are outside data: an archive larger
than `MAX_FILE_BYTES` or expanding to more than `MAX_EXPANDED_BYTES`, a corrupt or
encrypted member, a header of the wrong types, and a JSON view over `MAX_FILE_BYTES`,
nested too deep or with non-integer ids are `TargetViewError`s too (docs/fuzzing.md).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_py.core.angles import wrap_array
from firmware_py.core.frames import BadFrameError, BearingFrame
from firmware_py.vision.camera_model import CameraConfig, CameraModel

FORMAT_NAME = "tt1d-target-view"
FORMAT_VERSION = 1
DETECTORS = ("orb", "akaze", "sift")
_MEMBERS = ("header", "uv", "size", "angle", "response", "octave", "descriptors",
            "bearings", "image")
#: Largest target view file read, bytes (a taught 640x480 view is about 0.4 MB).
MAX_FILE_BYTES = 64 << 20
#: Most bytes the members of an archive may expand to (a 16384 px square image: 256 MiB).
MAX_EXPANDED_BYTES = 320 << 20
#: What reading a damaged archive raises (zlib, zipfile, numpy's format reader).
_READ_ERRORS = (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError, zlib.error,
                NotImplementedError, RuntimeError, OverflowError, MemoryError)


class TargetViewError(ValueError):
    """A target view file is unusable: corrupt, wrong version, or another calibration."""


@dataclass(frozen=True)
class TargetView:
    """Keypoints, descriptors and bearings of the taught target view (see module doc)."""

    uv: np.ndarray
    size: np.ndarray
    angle: np.ndarray
    response: np.ndarray
    octave: np.ndarray
    descriptors: np.ndarray
    bearings: np.ndarray
    image: np.ndarray
    calibration: dict
    detector: str = "orb"
    frames: int = 1
    created: str = ""
    stability: dict = field(default_factory=dict)

    def __post_init__(self):
        _validate(self)

    def __len__(self) -> int:
        return int(self.uv.shape[0])

    @property
    def ids(self) -> np.ndarray:
        """Feature ids: keypoint indices 0..n-1 (int64)."""
        return np.arange(len(self), dtype=np.int64)

    def frame(self, stamp: float = 0.0) -> BearingFrame:
        """The target's bearing frame (view 3)."""
        return BearingFrame.create(self.ids, self.bearings, stamp=stamp)

    def check_camera(self, camera: CameraModel) -> None:
        """Raise `TargetViewError` if `camera` is not the calibration the target was taught
        with."""
        diff = camera.same_calibration(self.calibration)
        if diff:
            detail = ", ".join(f"{k}: taught {self.calibration.get(k)!r} vs now "
                               f"{camera.calibration().get(k)!r}" for k in diff)
            raise TargetViewError(f"target view was taught with another camera calibration "
                                  f"({detail}); teach it again with this camera")

    # ------------------------------------------------------------------ file I/O
    def save(self, path: str | os.PathLike) -> Path:
        """Write the file atomically at exactly `path` (no suffix added). Returns the path."""
        path = Path(path)
        header = {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "detector": self.detector,
            "n_features": len(self), "image_shape": list(self.image.shape),
            "calibration": self.calibration,
            "fingerprint": CameraModel(_config_of(self.calibration)).fingerprint(),
            "frames": int(self.frames), "created": self.created,
            "stability": self.stability,
        }
        buf = io.BytesIO()
        np.savez_compressed(
            buf, header=np.frombuffer(json.dumps(header).encode(), np.uint8),
            uv=self.uv, size=self.size, angle=self.angle, response=self.response,
            octave=self.octave, descriptors=self.descriptors, bearings=self.bearings,
            image=self.image)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(buf.getvalue())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @staticmethod
    def load(path: str | os.PathLike, camera: CameraModel | None = None) -> "TargetView":
        """Read and check a target file; with `camera`, also check its calibration."""
        path = Path(path)
        try:
            _check_archive(path)
            with np.load(path, allow_pickle=False) as z:
                if not isinstance(z, np.lib.npyio.NpzFile):
                    raise TargetViewError(f"{path}: not a target view file (not an .npz "
                                          "archive)")
                missing = [m for m in _MEMBERS if m not in z.files]
                if missing:
                    raise TargetViewError(f"{path}: not a target view file (missing "
                                          f"{', '.join(missing)})")
                data = {m: z[m] for m in _MEMBERS}
        except TargetViewError:
            raise
        except FileNotFoundError:
            raise TargetViewError(f"{path}: no such target view file") from None
        except _READ_ERRORS as exc:
            raise TargetViewError(f"{path}: corrupt target view file "
                                  f"({type(exc).__name__}: {_short(exc)})") from None
        try:
            header = json.loads(np.ascontiguousarray(data["header"]).tobytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise TargetViewError(f"{path}: corrupt target view header "
                                  f"({type(exc).__name__}: {_short(exc)})") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
            raise TargetViewError(f"{path}: not a {FORMAT_NAME} file")
        problem = _header_problem(header)
        if problem:
            raise TargetViewError(f"{path}: target view header: {problem}")
        version = header.get("version")
        if not isinstance(version, int) or version < 1 or version > FORMAT_VERSION:
            raise TargetViewError(f"{path}: target view format version {version!r} is not "
                                  f"supported (this build reads up to {FORMAT_VERSION})")
        calibration = header.get("calibration")
        if not isinstance(calibration, dict):
            raise TargetViewError(f"{path}: target view header has no calibration")
        try:
            view = TargetView(
                uv=data["uv"], size=data["size"], angle=data["angle"],
                response=data["response"], octave=data["octave"],
                descriptors=data["descriptors"], bearings=data["bearings"],
                image=data["image"], calibration=calibration,
                detector=str(header.get("detector")), frames=int(header.get("frames", 1)),
                created=str(header.get("created", "")),
                stability=dict(header.get("stability") or {}))
        except TargetViewError as exc:
            raise TargetViewError(f"{path}: {exc}") from None
        except (ValueError, TypeError, OverflowError) as exc:  # members of unusable dtypes
            raise TargetViewError(f"{path}: invalid target view data "
                                  f"({type(exc).__name__}: {_short(exc)})") from None
        if header.get("n_features") != len(view):
            raise TargetViewError(f"{path}: header says {header.get('n_features')} features, "
                                  f"file holds {len(view)}")
        if camera is not None:
            view.check_camera(camera)
        return view


def _short(exc: Exception) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return text if len(text) <= 120 else text[:117] + "..."


def _check_archive(path: Path) -> None:
    """Refuse an archive too large on disk or expanded (before numpy reads a member)."""
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise TargetViewError(f"{path}: larger than {MAX_FILE_BYTES} bytes ({size} bytes): "
                              "not a target view file")
    if not zipfile.is_zipfile(path):
        return  # numpy says what it is
    with zipfile.ZipFile(path) as archive:
        expanded = sum(info.file_size for info in archive.infolist())
    if expanded > MAX_EXPANDED_BYTES:
        raise TargetViewError(f"{path}: members expand to {expanded} bytes (more than "
                              f"{MAX_EXPANDED_BYTES}): not a target view file")


_HEADER_TYPES = {"detector": str, "frames": int, "created": str, "stability": dict,
                 "n_features": int, "calibration": dict}


def _header_problem(header: dict) -> str | None:
    """What is wrong with the types of a header's keys (None: nothing)."""
    for key, kind in _HEADER_TYPES.items():
        value = header.get(key)
        if value is None and key in ("created", "stability", "frames"):
            continue
        if not isinstance(value, kind) or isinstance(value, bool):
            return f"{key} must be {kind.__name__}, got {type(value).__name__}"
    if not all(isinstance(k, str) for k in header["calibration"]):
        return "calibration keys must be strings"
    if header.get("frames") is not None and header["frames"] < 1:
        return f"frames must be >= 1, got {header['frames']}"
    return None


def _config_of(calibration: dict) -> CameraConfig:
    try:
        return CameraConfig(**calibration)
    except (ValueError, TypeError) as exc:  # pydantic's ValidationError is a ValueError
        raise TargetViewError(f"target view calibration is invalid ({exc})") from None


def _validate(v: TargetView) -> None:
    if v.detector not in DETECTORS:
        raise TargetViewError(f"unknown detector {v.detector!r}")
    n = np.asarray(v.uv).shape[0] if np.asarray(v.uv).ndim == 2 else -1
    if n < 1 or np.asarray(v.uv).shape != (n, 2):
        raise TargetViewError(f"keypoints must have shape (n, 2) with n >= 1, got "
                              f"{np.asarray(v.uv).shape}")
    for name in ("size", "angle", "response", "octave", "bearings"):
        if np.asarray(getattr(v, name)).shape != (n,):
            raise TargetViewError(f"{name} must have shape ({n},), got "
                                  f"{np.asarray(getattr(v, name)).shape}")
    d = np.asarray(v.descriptors)
    if d.ndim != 2 or d.shape[0] != n or d.shape[1] < 1:
        raise TargetViewError(f"descriptors must have shape ({n}, d), got {d.shape}")
    want = np.float32 if v.detector == "sift" else np.uint8
    if d.dtype != want:
        raise TargetViewError(f"{v.detector} descriptors must be {np.dtype(want)}, got "
                              f"{d.dtype}")
    img = np.asarray(v.image)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise TargetViewError(f"target image must be a 2-D uint8 grey image, got "
                              f"{img.dtype} {img.shape}")
    for name in ("uv", "bearings", "size", "response"):
        if not np.all(np.isfinite(np.asarray(getattr(v, name), dtype=float))):
            raise TargetViewError(f"{name} holds non-finite values")
    model = CameraModel(_config_of(v.calibration))
    if img.shape != (model.config.height, model.config.width):
        raise TargetViewError(f"target image is {img.shape[1]}x{img.shape[0]} but the "
                              f"calibration is {model.config.width}x{model.config.height}")
    err = np.abs(wrap_array(model.bearings(v.uv) - np.asarray(v.bearings, dtype=float)))
    if np.any(err > 1e-6):
        raise TargetViewError("stored bearings do not follow from the stored keypoints and "
                              "calibration (file altered or corrupt)")


def load_target_view(path) -> BearingFrame:
    """A target view file -> BearingFrame: a `TargetView` archive (``.npz``) or a JSON
    file ``{"ids": [int...], "bearings_rad": [float...]}`` (bearings only, as the
    simulators measure it). Raises TargetViewError saying what is wrong."""
    p = Path(path)
    if p.suffix.lower() == ".npz":
        return TargetView.load(p).frame()
    try:
        if "\0" in str(p):
            raise OSError("the path contains a NUL character")
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise OSError(f"larger than {MAX_FILE_BYTES} bytes ({size} bytes)")
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise TargetViewError(f"{p}: target view: cannot read: {_short(exc)}") from None
    if not isinstance(data, dict) or "ids" not in data or "bearings_rad" not in data:
        raise TargetViewError(f"{p}: target view: expected an object with 'ids' and "
                              "'bearings_rad'")
    ids, bearings = data["ids"], data["bearings_rad"]
    if not (isinstance(ids, list) and all(isinstance(i, int) and not isinstance(i, bool)
                                          for i in ids)):
        raise TargetViewError(f"{p}: target view: 'ids' must be a list of integers")
    if not (isinstance(bearings, list) and all(
            isinstance(b, (int, float)) and not isinstance(b, bool) for b in bearings)):
        raise TargetViewError(f"{p}: target view: 'bearings_rad' must be a list of numbers")
    try:
        return BearingFrame.create(data["ids"], data["bearings_rad"], stamp=0.0)
    except BadFrameError as exc:
        raise TargetViewError(f"{p}: target view: {exc}") from None


def save_target_view(path, frame: BearingFrame) -> None:
    """Write a BearingFrame as a JSON target view file (bearings only)."""
    Path(path).write_text(json.dumps({"ids": np.asarray(frame.ids).tolist(),
                                      "bearings_rad": np.asarray(frame.bearings).tolist()}),
                          encoding="utf-8")
