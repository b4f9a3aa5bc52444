"""`tt1d teach`: teach the target view by showing (stand the robot at the target, run it).

    tt1d teach --config robot.yaml --out target.npz [--frames 8] [--source 0]
    tt1d teach --config robot.yaml --out target.npz --camera rendered    # simulator

Grabs `--frames` frames (from the ``capture`` section's source, or the rendered camera
of `hil_sim.render` at the origin), keeps the features that are stable across them
(`Frontend.teach`) and writes the target view file (`firmware_py.vision.target_view`).

The YAML file is validated whole by `firmware_py.app.config.load_config`; teaching uses
its sections ``camera`` (`CameraConfig`), ``vision`` (`FrontendConfig`), ``capture``
(`CaptureConfig`), ``render`` (`RenderConfig`) and ``scene`` (`SceneConfig`) for
``--camera rendered``.
Exit codes: 0 taught, 1 teaching failed (camera, too few stable features), 2 bad usage
or configuration.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from drivers.camera import CameraCapture
from firmware_py.app.config import load_config
from firmware_py.app.usage import UsageError
from firmware_py.core.ports import DriverError
from firmware_py.core.schema import ConfigError
from firmware_py.vision.camera_model import CameraModel
from firmware_py.vision.frontend import BadImageError, Frontend, VisionError
from hil_sim.cli_args import count, fraction, positive


def read_sections(path: str | Path | None) -> dict[str, BaseModel]:
    """The vision sections of a validated configuration (`firmware_py.app.config.load_config`;
    without a path, the embedded default configuration); UsageError when unusable."""
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    return {"camera": cfg.camera, "vision": cfg.vision, "capture": cfg.capture,
            "render": cfg.render, "scene": cfg.scene}


def grab_frames(grab, n: int, timeout: float, sleep=time.sleep, clock=time.monotonic):
    """Collect `n` new frames from a grabber (``grab() -> frame | None``) within `timeout` s."""
    frames, deadline = [], clock() + timeout
    while len(frames) < n:
        f = grab()
        if f is not None:
            frames.append(f.image)
            continue
        if clock() > deadline:
            raise DriverError(f"camera gave {len(frames)} of {n} frames within {timeout} s")
        sleep(0.005)
    return frames


def teach(sections: dict, *, frames: int = 8, rendered: bool = False,
          min_fraction: float = 0.6, max_jitter_px: float = 1.0, seed: int = 0,
          timeout: float = 10.0):
    """Grab frames and build the `TargetView` (raises DriverError / VisionError)."""
    camera = CameraModel(sections["camera"])
    front = Frontend(camera, None, sections["vision"])
    if rendered:
        from hil_sim.render import Renderer, TexturedWorld  # the simulator: rendered only

        renderer = Renderer(TexturedWorld.from_scene(sections["scene"],
                                                    sections["render"].texture_resolution),
                            camera, sections["render"])
        rng = np.random.default_rng(seed)
        images = [renderer.render((0.0, 0.0, 0.0), rng).image for _ in range(frames)]
    else:
        with CameraCapture(sections["capture"]) as cap:
            images = grab_frames(cap.grab, frames, timeout)
    created = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    return front.teach(images, min_fraction=min_fraction, max_jitter_px=max_jitter_px,
                       created=created)


def _cmd(args: argparse.Namespace) -> int:
    try:
        sections = read_sections(args.config)
        if args.source is not None:
            sections["capture"] = sections["capture"].model_copy(update={"source": args.source})
    except UsageError as exc:
        print(f"tt1d teach: {exc}", file=sys.stderr)
        return 2
    try:
        view = teach(sections, frames=args.frames, rendered=args.camera == "rendered",
                     min_fraction=args.min_fraction, max_jitter_px=args.max_jitter,
                     seed=args.seed)
        path = view.save(args.out)
    except (DriverError, VisionError, BadImageError, OSError) as exc:
        print(f"tt1d teach: {exc}", file=sys.stderr)
        return 1
    summary = {"out": str(path), "features": len(view), "frames": view.frames,
               "detector": view.detector, **view.stability}
    print(json.dumps(summary) if args.json else
          f"taught {len(view)} stable features from {view.frames} frames -> {path}")
    return 0


def _source(text: str):
    return int(text) if text.strip().isdigit() else text


def register(subparsers) -> None:
    p = subparsers.add_parser("teach", help="teach the target view by showing",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="YAML file (camera, vision, capture, render, scene)")
    p.add_argument("--out", required=True, help="target view file to write (.npz)")
    p.add_argument("--frames", type=count, default=8, help="frames to grab (8)")
    p.add_argument("--source", type=_source, default=None,
                   help="override capture.source (device index, file, URL, directory)")
    p.add_argument("--camera", choices=("capture", "rendered"), default="capture",
                   help="real capture (default) or the simulator's rendered camera")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed (rendered)")
    p.add_argument("--min-fraction", type=fraction, default=0.6,
                   help="a feature must be matched in this fraction of the frames (0.6)")
    p.add_argument("--max-jitter", type=positive, default=1.0,
                   help="largest RMS position jitter of a kept feature, px (1.0)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=_cmd)
