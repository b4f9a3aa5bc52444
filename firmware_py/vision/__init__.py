"""Vision path: omnidirectional (or panoramic) images -> bearing frames.

* `camera_model`: calibration (`CameraConfig`) and pixel -> bearing (`CameraModel`);
* `frontend`:     features, matching against the target and initial views, optional
                  Lucas-Kanade tracking (`Frontend`, `VisionBearingSource`);
* `target_view`:  the taught target view and its versioned file format (`TargetView`).

Capture lives in `drivers.camera`, the rendered camera of the simulator in
`hil_sim.render`. See docs/vision.md.
"""

from firmware_py.vision.camera_model import CameraConfig, CameraModel, wrap_angle
from firmware_py.vision.frontend import (BadImageError, Frontend, FrontendConfig,
                                         FrontendResult, VisionBearingSource, VisionError)
from firmware_py.vision.target_view import TargetView, TargetViewError

__all__ = ["BadImageError", "CameraConfig", "CameraModel", "Frontend", "FrontendConfig",
           "FrontendResult", "TargetView", "TargetViewError", "VisionBearingSource",
           "VisionError", "wrap_angle"]
