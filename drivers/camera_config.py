"""The camera capture section (YAML ``capture``), apart from the capture code so that
reading a configuration does not load OpenCV."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class CaptureConfig(BaseModel):
    """Capture section (YAML ``capture``).

    source:       device index (int), video file, stream URL, or directory of images.
    fps:          pacing of files and directories, frames/s (None: the file's rate, 10 for
                  directories); for devices a requested rate (0/None: leave as is).
    loop:         rewind a file / directory at its end (else the source ends: error).
    width, height: requested device resolution, px (None: leave as is).
    open_timeout: s to wait for the first frame in `open()`.
    """

    model_config = ConfigDict(extra="forbid")

    source: int | str = 0
    fps: float | None = Field(None, ge=0.0, le=1000.0)
    loop: bool = False
    width: int | None = Field(None, ge=1)
    height: int | None = Field(None, ge=1)
    open_timeout: float = Field(3.0, gt=0.0, le=60.0)
