"""Camera capture: a device index, a video file, a stream URL or a directory of images.

`CameraCapture` reads frames in a background thread and keeps only the newest one;
`grab()` never blocks and hands over each new frame once (None when nothing new).
Frames are converted to 2-D uint8 grey images and stamped with the injected clock
(the loop's clock) when they are read.

* device index (``source: 0``) or stream URL (``rtsp://...``, ``http://...``): read as
  fast as the device delivers;
* video file: paced at `fps` (default: the file's own rate), `loop` to rewind at the end;
* directory: its image files (``.png``, ``.jpg``, ``.jpeg``, ``.bmp``, ``.tif``,
  ``.tiff``, ``.pgm``) in name order, paced at `fps`.

`open()` raises `firmware_py.core.ports.DriverError` if the source cannot be opened or gives no
first frame within `open_timeout`; a source that fails later sets `error` and makes
`grab()` raise `DriverError` (the vision bearing source turns that into "no frame" and
a status, so the loop holds with zero command).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from drivers.config import CaptureConfig
from firmware_py.core.ports import CapturedFrame, DriverError, FrameGrabber

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")


def to_grey(image) -> np.ndarray | None:
    """A BGR / BGRA / grey frame as a 2-D uint8 grey array (None if it is not an image)."""
    if image is None:
        return None
    img = np.asarray(image)
    if img.size == 0 or img.dtype != np.uint8:
        return None
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    if img.ndim == 3 and img.shape[2] == 1:
        return np.ascontiguousarray(img[:, :, 0])
    return img if img.ndim == 2 else None


class _DirectoryReader:
    """cv2.VideoCapture-like reader of the image files of a directory."""

    def __init__(self, path: Path, loop: bool):
        self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        self.loop = loop
        self.i = 0

    def isOpened(self) -> bool:  # mirrors cv2.VideoCapture
        return bool(self.files)

    def read(self):
        if self.i >= len(self.files):
            if not self.loop:
                return False, None
            self.i = 0
        path = self.files[self.i]
        self.i += 1
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DriverError(f"cannot read image file {path}")
        return True, img

    def release(self) -> None:
        self.files = []


class CameraCapture(FrameGrabber):
    """Threaded capture that always hands over the newest frame (see module doc)."""

    def __init__(self, config: CaptureConfig | None = None, *, clock=time.monotonic):
        self.config = config or CaptureConfig()
        self.clock = clock
        self.error: str | None = None
        self._cap = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: CapturedFrame | None = None
        self._handed = 0
        self._seq = 0
        self._period = 0.0
        self._kind = ""

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "CameraCapture":
        src = self.config.source
        if isinstance(src, str) and src.strip().isdigit():
            src = int(src)
        if isinstance(src, str) and Path(src).is_dir():
            self._kind = "directory"
            cap = _DirectoryReader(Path(src), self.config.loop)
            self._period = 1.0 / (self.config.fps or 10.0)
        elif isinstance(src, int):
            self._kind = "device"
            cap = cv2.VideoCapture(src)
            if self.config.width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.config.width)
            if self.config.height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.config.height)
            if self.config.fps:
                cap.set(cv2.CAP_PROP_FPS, self.config.fps)
        else:
            is_url = "://" in src
            if not is_url and not Path(src).is_file():
                raise DriverError(f"camera source {src!r} is not a device, file, directory "
                                  f"or URL")
            self._kind = "stream" if is_url else "file"
            cap = cv2.VideoCapture(src)
            if self._kind == "file":
                rate = self.config.fps or cap.get(cv2.CAP_PROP_FPS) or 10.0
                self._period = 1.0 / rate if rate > 0 and math.isfinite(rate) else 0.1
        if not cap.isOpened():
            cap.release()
            raise DriverError(f"cannot open camera source {self.config.source!r}")
        self._cap = cap
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="camera-capture", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.config.open_timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self._latest is not None or self.error is not None:
                    break
            time.sleep(0.005)
        with self._lock:
            got, err = self._latest is not None, self.error
        if not got:
            self.close()
            raise DriverError(f"camera source {self.config.source!r} gave no frame"
                              + (f": {err}" if err else f" within {self.config.open_timeout} s"))
        return self

    def close(self) -> None:
        """Stop the thread (bounded wait) and release the source."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if self._cap is not None:
            with contextlib.suppress(Exception):   # releasing must never raise
                self._cap.release()
            self._cap = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ reading
    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                ok, img = self._cap.read()
                if not ok and self._kind == "file" and self.config.loop:
                    self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    ok, img = self._cap.read()
            except DriverError as exc:
                self._fail(str(exc))
                return
            except Exception as exc:  # noqa: BLE001 - any backend failure ends the source
                self._fail(f"camera read failed: {exc}")
                return
            if not ok:
                self._fail(f"camera source {self.config.source!r} "
                           + ("ended" if self._kind in ("file", "directory") else
                              "stopped delivering frames"))
                return
            grey = to_grey(img)
            if grey is None:
                self._fail(f"camera source {self.config.source!r} delivered a non-image")
                return
            stamp = float(self.clock())
            with self._lock:
                self._seq += 1
                self._latest = CapturedFrame(grey, stamp, self._seq)
            if self._period > 0:
                next_t += self._period
                delay = next_t - time.monotonic()
                if delay < -self._period:
                    next_t = time.monotonic()
                elif delay > 0:
                    self._stop.wait(delay)

    def _fail(self, message: str) -> None:
        with self._lock:
            self.error = message

    def grab(self) -> CapturedFrame | None:
        """The newest frame if not handed over before, else None. Never blocks.
        Raises `DriverError` once the source has failed and every frame was handed."""
        with self._lock:
            latest, err = self._latest, self.error
            if latest is not None and latest.seq > self._handed:
                self._handed = latest.seq
                return latest
        if err is not None:
            raise DriverError(err)
        if self._cap is None:
            raise DriverError("camera is not open")
        return None
