"""Vision path: omnidirectional (or panoramic) images -> bearing frames.

* `camera_model`: calibration (`CameraConfig`) and pixel -> bearing (`CameraModel`);
* `frontend`:     features, matching against the target and initial views, optional
                  Lucas-Kanade tracking (`Frontend`, `VisionBearingSource`), configured
                  by `config.FrontendConfig`;
* `target_view`:  the taught target view and its versioned file format (`TargetView`).
* `background`:   a bearing source polled on its own thread (`BackgroundBearingSource`:
                  the loop's poll never waits for an image).

Capture lives in `drivers.camera`, the rendered camera of the simulator in
`hil_sim.render`. See docs/vision.md.
"""
