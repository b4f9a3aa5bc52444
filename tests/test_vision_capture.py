"""Camera capture (drivers/camera.py): directories, video files, unreadable sources."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from drivers.camera import CameraCapture, to_grey
from drivers.config import CaptureConfig
from firmware_py.core.ports import DriverError


def _images(n, h=48, w=64):
    out = []
    for k in range(n):
        img = np.zeros((h, w), np.uint8)
        cv2.putText(img, str(k), (5, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.2, 255, 2)
        img[0, 0] = k      # frame number, exactly
        out.append(img)
    return out


def _wait_frame(cap, timeout=2.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        f = cap.grab()
        if f is not None:
            return f
        time.sleep(0.002)
    raise AssertionError("no frame within the timeout")


@pytest.fixture
def image_dir(tmp_path):
    for k, img in enumerate(_images(5)):
        cv2.imwrite(str(tmp_path / f"f{k:03d}.png"), img)
    (tmp_path / "notes.txt").write_text("ignored")
    return tmp_path


def test_directory_frames_in_order_each_handed_once(image_dir):
    ticks = iter(range(1000))
    cap = CameraCapture(CaptureConfig(source=str(image_dir), fps=200.0),
                        clock=lambda: float(next(ticks)))
    with cap:
        seen = []
        while True:
            try:
                f = _wait_frame(cap)
            except DriverError as exc:   # the directory ended
                assert "ended" in str(exc)
                break
            assert f.image.ndim == 2 and f.image.dtype == np.uint8
            seen.append((int(f.image[0, 0]), f.seq, f.stamp))
    nums = [s[0] for s in seen]
    assert nums == sorted(nums) and nums[-1] == 4      # newest frames, in order
    seqs = [s[1] for s in seen]
    assert len(set(seqs)) == len(seqs)                 # never the same frame twice
    assert all(s[2] == float(s[1] - 1) for s in seen)  # stamped by the injected clock


def test_newest_frame_wins(image_dir):
    cap = CameraCapture(CaptureConfig(source=str(image_dir), fps=50.0))
    with cap:
        first = _wait_frame(cap)
        deadline = time.monotonic() + 5.0
        while cap.error is None and time.monotonic() < deadline:   # let the source run out
            time.sleep(0.005)
        assert cap.error is not None
        if first.seq < 5:
            last = cap.grab()        # the newest frame, not the next queued one
            assert last.seq == 5 and int(last.image[0, 0]) == 4
        with pytest.raises(DriverError, match="ended"):
            cap.grab()


def test_video_file(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for img in _images(6):
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    cap = CameraCapture(CaptureConfig(source=str(path), fps=500.0))
    with cap:
        f = _wait_frame(cap)
        assert f.image.shape == (48, 64)
        with pytest.raises(DriverError, match="ended"):
            for _ in range(100):
                _wait_frame(cap)


@pytest.mark.parametrize("source, msg", [
    ("/nonexistent/video.avi", "not a device, file, directory or URL"),
    (97, "cannot open camera source 97"),
])
def test_unreadable_sources(source, msg):
    with pytest.raises(DriverError, match=msg):
        CameraCapture(CaptureConfig(source=source, open_timeout=0.5)).open()


def test_empty_directory_and_garbage_file(tmp_path):
    with pytest.raises(DriverError, match="cannot open"):
        CameraCapture(CaptureConfig(source=str(tmp_path))).open()
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"\x00garbage" * 64)
    with pytest.raises(DriverError):
        CameraCapture(CaptureConfig(source=str(junk), open_timeout=0.5)).open()


def test_corrupt_image_in_directory(tmp_path):
    (tmp_path / "a.png").write_bytes(b"not a png")
    with pytest.raises(DriverError, match="cannot read image file"):
        CameraCapture(CaptureConfig(source=str(tmp_path), open_timeout=1.0)).open()


def test_grab_before_open_is_an_error():
    with pytest.raises(DriverError, match="not open"):
        CameraCapture(CaptureConfig(source=0)).grab()


def test_to_grey():
    g = np.full((4, 5), 7, np.uint8)
    assert to_grey(g) is g
    assert to_grey(np.dstack([g, g, g])).shape == (4, 5)
    assert to_grey(np.dstack([g, g, g, g])).shape == (4, 5)
    assert to_grey(None) is None and to_grey(np.zeros((4, 5), np.float32)) is None
    assert to_grey(np.zeros((0,), np.uint8)) is None
