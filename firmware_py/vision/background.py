"""A vision bearing source on its own thread: the loop's `poll` never waits for an image.

`VisionBearingSource.poll` grabs an image and runs the front end in the caller's thread
(20 ms of wall time per rendered frame on a quiet machine, 80-300 ms on a loaded one).
In the loop's thread that is a stalled control cycle: no command, no heartbeat for the
base's command watchdog. `BackgroundBearingSource` runs the inner source's `poll` in a
worker thread and hands each new frame to the loop once; the frame keeps the stamp of
its capture (the loop clock at `grab`), so the time spent on the image shows as frame
age (the loop holds past ``loop.max_frame_age``), never as a late command. OpenCV and
numpy release the interpreter lock for their work, so the loop thread keeps its rate.
"""

from __future__ import annotations

import logging
import threading

from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import BearingSource

log = logging.getLogger("tt1d.vision")


class BackgroundBearingSource(BearingSource):
    """`inner` (a `VisionBearingSource`) polled by a worker thread.

    idle_wait: wall s the worker waits after a poll that gave no frame (the camera's next
    frame is not due yet). The worker starts on the first `poll` (or `start`) and stops
    on `close`. An exception from ``inner.poll`` ends the worker and is raised by the
    next `poll` (the loop faults: "bearing source failed"). `status`, `reason`,
    `status_counts`, `target_frame`, `initial_frame` are the inner source's, as of its
    last completed poll; `reset` is carried out by the worker before its next poll."""

    def __init__(self, inner: BearingSource, *, idle_wait: float = 0.002):
        if not idle_wait > 0:
            raise ValueError("idle_wait must be > 0 s")
        self.inner = inner
        self.idle_wait = float(idle_wait)
        self.frames = 0            # frames handed to the loop
        self.replaced = 0          # frames superseded by a newer one before the loop took them
        self._lock = threading.Lock()
        self._newest: BearingFrame | None = None
        self._error: BaseException | None = None
        self._generation = 0       # reset() count: a frame of an older run is dropped
        self._done_generation = 0  # the generation the inner source was last reset for
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the worker thread (idempotent; `poll` calls it)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="tt1d-vision",
                                            daemon=True)
            self._thread.start()

    def _work(self) -> None:
        while not self._stop.is_set():
            generation = self._generation
            if generation != self._done_generation:
                self.inner.reset()
                self._done_generation = generation
            try:
                frame = self.inner.poll()
            except BaseException as exc:  # noqa: BLE001 - handed to the loop by poll()
                with self._lock:
                    self._error = exc
                return
            if frame is None:
                self._stop.wait(self.idle_wait)
                continue
            with self._lock:
                if generation != self._generation:
                    continue
                if self._newest is not None:
                    self.replaced += 1
                self._newest = frame

    def poll(self) -> BearingFrame | None:
        """The newest frame the worker made since the last call (None: none). Never
        blocks beyond a lock held for a reference swap."""
        self.start()
        with self._lock:
            if self._error is not None:
                exc, self._error = self._error, None
                raise exc
            frame, self._newest = self._newest, None
        if frame is not None:
            self.frames += 1
        return frame

    @property
    def status(self) -> str | None:
        return self.inner.status

    @property
    def reason(self) -> str | None:
        return self.inner.reason

    @property
    def status_counts(self) -> dict[str, int]:
        return dict(getattr(self.inner, "status_counts", {}))

    @property
    def target_frame(self) -> BearingFrame:
        return self.inner.target_frame

    @property
    def initial_frame(self) -> BearingFrame | None:
        return self.inner.initial_frame

    def reset(self) -> None:
        """Start a new run: the worker resets the inner source before its next poll; a
        frame made before is dropped."""
        with self._lock:
            self._newest = None
            self._generation += 1
            if self._thread is None:
                self.inner.reset()
                self._done_generation = self._generation

    def close(self, timeout: float = 2.0) -> None:
        """Stop the worker (waits up to `timeout` wall s for the image in progress), then
        close the inner source."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("vision worker still busy %.1f s after close", timeout)
        self.inner.close()

    def counter_snapshot(self) -> dict[str, int]:
        out = self.inner.counter_snapshot()
        out.update(background_frames=self.frames, background_replaced=self.replaced)
        return out
