"""Run records: one directory per run, written incrementally.

    <root>/<YYYYmmdd-HHMMSS>-<name>/
        config.yaml      the resolved configuration (every default filled in)
        telemetry.csv    one row per loop cycle (columns: `TELEMETRY_COLUMNS`)
        events.jsonl     one JSON object per event (phase transitions, faults, overruns...)
        run.mcap         the same cycles and events as Foxglove channels, with the bearings,
                         the true pose and the scene (`firmware_py.runtime.mcap_record`)
        summary.json     result, final phase, fault cause, timing statistics

The loop never waits on the disk: `RunRecord.cycle` puts the row and the cycle's
`CycleSnapshot` (pushed by the loop, completed with the true pose and camera image of
`RunRecord.attach`) on a bounded queue (`QUEUE_SIZE` items) and a writer thread writes
the CSV row and the MCAP messages; the thread flushes and fsyncs the
telemetry at least every `flush_interval` s, so a crash or power loss loses at most about
that much of the CSV (of the MCAP: its open chunk, at most `MCAP_FLUSH_INTERVAL` s).
Events are rare and written (and flushed) at once to events.jsonl, and queued for the
MCAP; the loop's per-second counters are queued for the MCAP only. ``summary.json`` is
written at the start with result ``running`` (a run that never finished shows as such)
and replaced atomically at the end.

A record that cannot be written is lost, never a dead thread: a write error (any OSError:
ENOSPC, EIO...) of any file, or a full queue (the writer too slow), sets `RunRecord.lost`
("record lost: disk full", "record lost: <strerror>", "record lost: writer too slow ...")
with one error log line; after a write error nothing more is written but the final
``summary.json``, which `close` still tries (`summary_written`). With
``on_write_error="stop"`` (the default) `stop_on_loss` tells the loop to fault; with
"continue" the run goes on unrecorded. `counters`: ``write_errors``, ``dropped_rows``
(queue full), ``unrecorded_rows`` (after a write error), ``dropped_items`` (events and
counters not queued).
"""

from __future__ import annotations

import contextlib
import csv
import datetime as _dt
import errno
import json
import logging
import math
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Literal

import numpy as np
import yaml

from firmware_py.core.tensor import TensorError, TensorEstimate, normalize
from firmware_py.runtime.mcap_record import MCAP_NAME, McapRecord
from firmware_py.runtime.snapshot import CycleSnapshot, ImageTap, Pose
from firmware_py.runtime.telemetry_channels import TENSOR_NAMES

log = logging.getLogger("tt1d.records")

MCAP_FLUSH_INTERVAL = 5.0   # s between ends of MCAP chunks (compression vs. crash loss)
QUEUE_SIZE = 2048           # items between the loop and the writer (about 60 s at 30 Hz)
QUEUE_TIMEOUT = 10.0        # s `flush` and `close` wait for the writer at most

OnWriteError = Literal["stop", "continue"]

#: Telemetry columns (units: s, m/s, rad/s, ms, deg); missing values are empty cells.
TELEMETRY_COLUMNS: tuple[str, ...] = (
    "t", "cycle", "phase", "frame_seq", "frame_age", "n_triplets", "inliers",
    "residual_deg", "degeneracy", "trustworthy",
    *TENSOR_NAMES,
    "y1", "y2", "yd1", "yd2", "s1", "s2", "det",
    "v_cmd", "w_cmd", "v", "w", "fb_v", "fb_w",
    "jitter_ms", "compute_ms", "overrun",
)


#: controller diagnostics that are telemetry columns
CONTROL_COLUMNS = ("y1", "y2", "yd1", "yd2", "s1", "s2", "det")


def finite_or_nan(x) -> float:
    """``x`` as a float, NaN when it is not a finite number."""
    try:
        f = float(x)
    except (TypeError, ValueError):
        return math.nan
    return f if math.isfinite(f) else math.nan


def estimate_columns(estimate: TensorEstimate, previous=None) -> tuple[dict, np.ndarray | None]:
    """(the telemetry columns of an estimate, its normalised tensor): inliers, RMS
    residual (deg), degeneracy, trust and the 8 elements normalised by `tensor.normalize`
    with the sign continuous with ``previous`` (as recorded when not normalisable; then
    the tensor returned is ``previous``)."""
    row = {"inliers": estimate.n_inliers,
           "residual_deg": math.degrees(estimate.rms_residual_rad),
           "degeneracy": finite_or_nan(estimate.degeneracy),
           "trustworthy": bool(estimate.trustworthy)}
    flat = np.asarray(estimate.tensor, dtype=float)
    try:
        flat = normalize(flat, previous)
        previous = flat
    except TensorError:
        pass
    row.update({n: float(x) for n, x in zip(TENSOR_NAMES, flat.ravel(), strict=True)})
    return row, previous


def control_columns(diagnostics: dict) -> dict:
    """The telemetry columns among a controller's diagnostics (y, y_d, s, det, and tensor
    elements when it reports them: those replace the estimate's)."""
    return {k: finite_or_nan(diagnostics[k]) for k in (*CONTROL_COLUMNS, *TENSOR_NAMES)
            if k in diagnostics}


def _cell(x):
    if x is None:
        return ""
    if isinstance(x, bool):
        return int(x)
    if isinstance(x, float):
        return "" if math.isnan(x) else repr(x)
    return x


def _json_default(obj):
    if hasattr(obj, "item"):
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)


def finite_json(obj):
    """NaN and infinities become null (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if hasattr(obj, "item") and not hasattr(obj, "__len__"):
        return finite_json(obj.item())
    return obj


def record_lost(exc: BaseException) -> str:
    """The fault of a record that failed with ``exc``: "record lost: disk full" (ENOSPC),
    "record lost: <strerror>" (another OSError), "record lost: <type>: <message>"."""
    if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        return "record lost: disk full"
    if isinstance(exc, OSError) and exc.strerror:
        return f"record lost: {exc.strerror}"
    return f"record lost: {type(exc).__name__}: {exc}"


def open_record_file(path: Path, mode: str):
    """Open one file of a run record (`open`; text files UTF-8, the CSV without newline
    translation)."""
    if "b" in mode:
        return open(path, mode)
    return open(path, mode, encoding="utf-8", newline="")


def write_json_atomic(path: Path, data) -> None:
    """Write strict JSON (NaN -> null) to a temporary file, fsync, rename over `path`."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(finite_json(data), fh, indent=2, default=_json_default)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class RunRecord:
    """A run directory being written. Use `RunRecord.create`; call `close` at the end.

    mcap:    also write ``run.mcap`` (`McapRecord`); `telemetry` is it (None: not written).
    wall_ns: wall time of the run's start, ns since the epoch (MCAP log times; default now).
    on_write_error: "stop" (`stop_on_loss`: the loop faults when the record is lost) or
             "continue" (the run goes on unrecorded).
    queue_size: items the writer may lag behind (a full queue loses the record).
    opener:  ``opener(path, mode)`` opens telemetry.csv, events.jsonl and run.mcap
             (default `open_record_file`).
    `writer_cpu_s` is the CPU time (s) the writer thread used, once it ended (`close`).
    The loop calls `begin` when its run starts and `cycle` with each cycle's row and
    `CycleSnapshot`; `attach` adds the true pose, camera images and the scene."""

    def __init__(self, path: Path, config: dict | None, *, flush_interval: float = 1.0,
                 threaded: bool = True, mcap: bool = True, wall_ns: int | None = None,
                 on_write_error: OnWriteError = "stop", queue_size: int = QUEUE_SIZE,
                 opener: Callable | None = None):
        if on_write_error not in ("stop", "continue"):
            raise ValueError(f"on_write_error must be 'stop' or 'continue', got "
                             f"{on_write_error!r}")
        self.path = Path(path)
        self.flush_interval = float(flush_interval)
        self.stop_on_loss = on_write_error == "stop"
        self.lost: str | None = None
        self.counters: Counter = Counter()
        self.summary_written = False
        self._failed = False   # a write error: nothing more is written
        opener = opener or open_record_file
        self.path.mkdir(parents=True, exist_ok=False)
        config_yaml = yaml.safe_dump(config or {}, sort_keys=False)
        (self.path / "config.yaml").write_text(config_yaml, encoding="utf-8")
        # both files stay open for the life of the record (closed by `close`)
        self._tel = opener(self.path / "telemetry.csv", "w")
        self._csv = csv.writer(self._tel)
        self._csv.writerow(TELEMETRY_COLUMNS)
        self._events = opener(self.path / "events.jsonl", "a")
        self.telemetry: McapRecord | None = None
        if mcap:
            try:
                self.telemetry = McapRecord(self.path / MCAP_NAME, wall_ns=wall_ns,
                                            config_yaml=config_yaml,
                                            metadata={"run": self.path.name}, opener=opener)
            except OSError as exc:   # the disk is full already: the record is lost
                self._write_failed(exc)
        self._truth: Callable[[], Pose | None] | None = None
        self._images: ImageTap | None = None
        self._origin: float | None = None
        self._telemetry_failed = False
        self._lock = threading.Lock()          # the CSV and the MCAP's flush
        self._events_lock = threading.Lock()   # events.jsonl (written by the loop thread)
        self._last_flush = self._last_mcap_flush = time.monotonic()
        self.rows = 0
        self._dirty = False   # rows written since the last fsync
        self.closed = False
        self.writer_cpu_s: float | None = None
        write_json_atomic(self.path / "summary.json", {"result": "running"})
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._guarded(self._tel.flush)
        if threaded:
            self._queue = queue.Queue(maxsize=max(1, int(queue_size)))
            self._thread = threading.Thread(target=self._writer, name="tt1d-record",
                                            daemon=True)
            self._thread.start()

    @staticmethod
    def create(root, config: dict | None, name: str = "run", *, now=None,
               flush_interval: float = 1.0, threaded: bool = True, mcap: bool = True,
               wall_ns: int | None = None, on_write_error: OnWriteError = "stop",
               queue_size: int = QUEUE_SIZE, opener: Callable | None = None) -> "RunRecord":
        """New run directory under `root` named after the wall time (``now``: a datetime;
        ``wall_ns``, ``on_write_error``, ``queue_size``, ``opener``: see `RunRecord`)."""
        stamp = (now or _dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        for i in range(1000):
            path = root / (f"{stamp}-{name}" + (f"-{i}" if i else ""))
            if not path.exists():
                try:
                    return RunRecord(path, config, flush_interval=flush_interval,
                                     threaded=threaded, mcap=mcap, wall_ns=wall_ns,
                                     on_write_error=on_write_error, queue_size=queue_size,
                                     opener=opener)
                except FileExistsError:
                    continue
        raise OSError(f"cannot create a run directory under {root}")

    def attach(self, *, truth: Callable[[], Pose | None] | None = None,
               images: ImageTap | None = None, landmarks=None, image_encoder=None) -> None:
        """What the MCAP takes beside the loop's snapshots: ``truth`` () -> the true pose
        (m, m, rad) or None, each cycle; ``images``: the camera's `ImageTap` (its newest
        image, encoded by ``image_encoder``: grey image -> JPEG bytes); ``landmarks``:
        (ids, points (n, 2) m) of a simulated world for the scene."""
        if truth is not None:
            self._truth = truth
        if images is not None:
            self._images = images
        if self.telemetry is None:
            return
        if landmarks is not None:
            self.telemetry.publisher.set_landmarks(*landmarks)
        if image_encoder is not None:
            self.telemetry.publisher.image_encoder = image_encoder

    # ------------------------------------------------------------------ failures
    def counter_snapshot(self) -> dict[str, int]:
        """The record's counters so far (see the module docstring)."""
        return dict(self.counters)

    def _lose(self, cause: str, detail: str) -> None:
        """The record is lost (the first cause is kept): one error log line."""
        if self.lost is None:
            self.lost = cause
            then = ("the loop stops the robot" if self.stop_on_loss else
                    f"the run goes on {'unrecorded ' if self._failed else ''}"
                    f"(logging.on_write_error: continue)")
            log.error("run record %s: %s: %s; %s", self.path, cause, detail, then)

    def _write_failed(self, exc: BaseException) -> None:
        """A write of the record failed: nothing more is written (but summary.json)."""
        self.counters["write_errors"] += 1
        self._failed = True
        self._lose(record_lost(exc), f"{type(exc).__name__}: {exc}")
        if self.telemetry is not None and not self.telemetry.closed:
            # ends foxglove-sdk's attempts (and warnings) on every message; the MCAP is lost
            with contextlib.suppress(Exception):
                self.telemetry.close()

    def _guarded(self, fn, *args) -> bool:
        """``fn(*args)`` unless the record failed; False (the record lost) if it raised."""
        if self._failed:
            return False
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - a write error loses the record, no more
            self._write_failed(exc)
            return False
        mcap = self.telemetry
        if mcap is not None and mcap.error is not None and not self._failed:
            self._write_failed(mcap.error)
            return False
        return True

    def _put(self, item, what: str) -> None:
        """Queue ``item`` for the writer without waiting; a full queue loses it."""
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.counters[what] += 1
            if what == "dropped_rows":
                self._lose(f"record lost: writer too slow (queue of {self._queue.maxsize} "
                           f"items full)", f"{self.counters[what]} rows dropped so far")

    # ------------------------------------------------------------------ writing
    def begin(self, origin: float) -> None:
        """The run started at loop-clock time ``origin`` (s): events are placed on the
        MCAP's time relative to it."""
        self._origin = float(origin)

    def cycle(self, row: dict, snapshot: CycleSnapshot | None = None) -> None:
        """Record one loop cycle: a dict keyed by `TELEMETRY_COLUMNS` and its
        `CycleSnapshot` (None: none for the MCAP). Never blocks."""
        if self.closed:
            return
        if self._failed:
            self.counters["unrecorded_rows"] += 1
            return
        snap = None
        if self.telemetry is not None:
            try:
                snap = self._complete(snapshot)
            except Exception:  # noqa: BLE001 - the CSV row is recorded whatever the probe does
                self._telemetry_error("the true-pose or image probe failed")
        item = ("cycle", row, snap)
        if self._queue is not None:
            self._put(item, "dropped_rows")
        else:
            self._guarded(self._write, item)

    def _complete(self, snapshot: CycleSnapshot | None) -> CycleSnapshot | None:
        """``snapshot`` with the true pose and the newest image."""
        snap = snapshot
        if snap is None or (self._truth is None and self._images is None):
            return snap
        return replace(snap, truth=None if self._truth is None else self._truth(),
                       image=None if self._images is None else self._images.latest)

    def event(self, t: float, kind: str, message: str, **fields) -> None:
        """Append one event (kind: e.g. "phase", "fault", "overrun") and flush it."""
        if self.closed or self._failed:
            return
        rec = {"t": t, "wall": time.time(), "kind": kind, "message": message, **fields}
        line = json.dumps(finite_json(rec), default=_json_default)
        with self._events_lock:
            if not self._guarded(self._write_event, line):
                return
        if self.telemetry is not None:
            item = ("event", rec, self._origin)
            if self._queue is not None:
                self._put(item, "dropped_items")
            else:
                self._guarded(self._write, item)

    def counter_sample(self, t: float, counters: dict[str, int]) -> None:
        """The loop's counters at loop time ``t`` (s since the run started), for the MCAP
        (/tt1d/counters); about once per second."""
        if self.closed or self._failed or self.telemetry is None:
            return
        item = ("counters", {"t": t, "counters": dict(counters)}, None)
        if self._queue is not None:
            self._put(item, "dropped_items")
        else:
            self._guarded(self._write, item)

    def _write_event(self, line: str) -> None:
        self._events.write(line + "\n")
        self._events.flush()

    def _telemetry_error(self, what: str) -> None:
        if not self._telemetry_failed:
            self._telemetry_failed = True
            log.exception("run.mcap: %s (logged once; the CSV goes on)", what)

    def _write(self, item) -> None:
        """One queued item: ("cycle", row, snapshot), ("event", event, origin) or
        ("counters", sample, None). Raises OSError when a file cannot be written."""
        kind, payload, extra = item
        if kind == "cycle":
            self._write_row([_cell(payload.get(c)) for c in TELEMETRY_COLUMNS])
        if self.telemetry is None or self.telemetry.closed:
            return
        try:
            if kind == "cycle":
                self.telemetry.publisher.cycle(payload, extra)
            elif kind == "counters":
                self.telemetry.publisher.counters(payload)
            else:
                if extra is not None:
                    self.telemetry.publisher.origin = extra
                self.telemetry.publisher.event(payload)
        except Exception:  # noqa: BLE001 - a broken MCAP must not lose the CSV
            if self.telemetry.error is None:
                self._telemetry_error(f"cannot write the {kind}")

    def _write_row(self, cells) -> None:
        with self._lock:
            self._csv.writerow(cells)
            self.rows += 1
            self._dirty = True
            now = time.monotonic()
            if now - self._last_flush >= self.flush_interval:
                self._flush_locked(now)

    def _flush_locked(self, now: float, mcap: bool = False) -> None:
        """Flush and fsync the CSV when rows came since the last time (and the MCAP every
        `MCAP_FLUSH_INTERVAL`). Raises OSError when a file cannot be written."""
        if self._dirty:
            self._tel.flush()
            os.fsync(self._tel.fileno())
            self._dirty = False
        self._last_flush = now
        if self.telemetry is not None and not self.telemetry.closed and (
                mcap or now - self._last_mcap_flush >= MCAP_FLUSH_INTERVAL):
            try:
                self.telemetry.flush()
            except Exception:  # noqa: BLE001 - as in _write
                if self.telemetry.error is None:
                    self._telemetry_error("cannot flush")
            self._last_mcap_flush = now

    def flush(self) -> None:
        """Write out everything queued so far (waits for the writer thread, at most
        `QUEUE_TIMEOUT` s)."""
        if self._queue is not None and self._thread is not None and self._thread.is_alive():
            done = threading.Event()
            try:
                self._queue.put(done, timeout=QUEUE_TIMEOUT)
                done.wait(timeout=QUEUE_TIMEOUT)
            except queue.Full:
                pass
        with self._lock:
            if not self._tel.closed:
                self._guarded(self._flush_locked, time.monotonic(), True)

    def _writer(self) -> None:
        """Write each item as it comes: the loop queues a cycle at its end, so the
        thread works while the loop sleeps, never around its next deadline. A write
        error loses the record (`_write_failed`); the thread goes on draining the queue
        until `close`."""
        if self._queue is None:
            raise RuntimeError("the writer thread runs only for a threaded record")
        while True:
            try:
                item = self._queue.get(timeout=self.flush_interval / 2)
            except queue.Empty:
                with self._lock:
                    if time.monotonic() - self._last_flush >= self.flush_interval:
                        self._guarded(self._flush_locked, time.monotonic())
                continue
            if item is None:
                self.writer_cpu_s = time.thread_time()
                return
            if isinstance(item, threading.Event):
                item.set()
                continue
            if self._failed:
                if item[0] == "cycle":
                    self.counters["unrecorded_rows"] += 1
                continue
            self._guarded(self._write, item)

    def close(self, summary: dict) -> None:
        """Flush and close the files (run.mcap gets its summary section), then write
        summary.json (atomically; with ``record_lost`` and the final ``record.*`` entries
        of its ``counters`` when the record has counted anything). Never
        raises: a file that cannot be written loses the record (`lost`); a summary that
        cannot be written is logged and `summary_written` stays False."""
        if self.closed:
            return
        if self._queue is not None and self._thread is not None:
            try:
                self._queue.put(None, timeout=QUEUE_TIMEOUT)
            except queue.Full:
                log.error("run record %s: the writer thread is stuck; closing without it",
                          self.path)
            self._thread.join(timeout=QUEUE_TIMEOUT)
        locked = self._lock.acquire(timeout=QUEUE_TIMEOUT)
        try:
            if locked:
                self._guarded(self._flush_locked, time.monotonic())
            else:
                self._write_failed(TimeoutError(f"the writer thread is stuck for more than "
                                                f"{QUEUE_TIMEOUT:g} s"))
            with self._events_lock:
                self.closed = True
                for fh in ((self._tel,) if locked else ()) + (self._events,):
                    try:
                        fh.close()
                    except Exception as exc:  # noqa: BLE001 - a buffer that cannot be written
                        if not self._failed:
                            self._write_failed(exc)
        finally:
            if locked:
                self._lock.release()
        if self.telemetry is not None and not self.telemetry.closed:
            try:
                self.telemetry.close()
            except Exception as exc:  # noqa: BLE001 - as in _write
                if self.telemetry.error is not None:
                    self._write_failed(self.telemetry.error)
                else:
                    self._telemetry_error(f"cannot close: {type(exc).__name__}: {exc}")
        if self.lost is not None or self.counters:
            summary = {**summary, "record_lost": self.lost}
            if isinstance(summary.get("counters"), dict):
                summary["counters"] = {**summary["counters"], **{
                    f"record.{k}": v for k, v in self.counters.items()}}
        try:
            write_json_atomic(self.path / "summary.json", summary)
            self.summary_written = True
        except Exception as exc:  # noqa: BLE001 - the summary is the last thing to try
            log.error("run record %s: cannot write summary.json: %s: %s", self.path,
                      type(exc).__name__, exc)


def read_telemetry(run_dir) -> dict[str, list]:
    """Telemetry columns of a run directory: numeric columns as floats (NaN if empty),
    ``phase`` as strings. Raises FileNotFoundError / ValueError on a missing or bad file."""
    path = Path(run_dir) / "telemetry.csv"
    with open(path, encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path} is empty") from None
        cols: dict[str, list] = {h: [] for h in header}
        for lineno, row in enumerate(reader, start=2):
            if len(row) != len(header):
                if lineno > 2 and not any(row):
                    continue
                # a torn last line (crash while writing) is dropped, others are errors
                try:
                    next(reader)
                except StopIteration:
                    break
                raise ValueError(f"{path}:{lineno}: {len(row)} cells, expected {len(header)}")
            for h, cell in zip(header, row, strict=True):
                if h == "phase":
                    cols[h].append(cell)
                else:
                    try:
                        cols[h].append(float(cell) if cell != "" else math.nan)
                    except ValueError:
                        raise ValueError(f"{path}:{lineno}: column {h!r} is not a number: "
                                         f"{cell!r}") from None
    return cols


def read_events(run_dir) -> list[dict]:
    """Events of a run directory (unparseable lines, e.g. a torn last line, are skipped)."""
    out = []
    path = Path(run_dir) / "events.jsonl"
    if not path.exists():
        return out
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out
