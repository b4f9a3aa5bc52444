"""Acceptance (issue 7): homing from rendered images end to end, within 5 cm and 2 deg.

Teach by showing first: `tt1d teach --camera rendered` writes the target view file at the
origin (the target); the file is loaded back (`TargetView.load`, calibration checked) and
the full image path runs in the simulator (`firmware_py.app.rendered.build_rendered_loop`): true
pose -> rendered image -> front end -> triplets -> online estimator -> controller ->
supervisor -> FakeBase -> plant. A `SimClock` makes the run exact and faster than real
time (about 200 frames per run). The configuration is config/default.yaml (room scale)
with one documented change: ``render.frame_rate_hz: 5`` (docs/vision.md, "Homing from
rendered images"). The error is the TRUE plant pose against the target.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from firmware_py.app.cli import main
from firmware_py.app.config import load_config
from firmware_py.app.rendered import build_rendered_loop
from firmware_py.core.clock import SimClock
from firmware_py.runtime.phases import Phase
from firmware_py.vision.camera_model import CameraModel
from firmware_py.vision.target_view import TargetView
from hil_sim.scenario import pose_error

ROOT = Path(__file__).resolve().parents[1]

#: initial poses (x m, z m, phi rad), 1.4-1.8 m from the target: the default.yaml start,
#: one behind the target facing away, one to the side facing across.
POSES = [(-0.55, -1.35, math.radians(-35.0)), (1.0, 1.1, 2.4), (-1.73, -0.40, 1.52)]


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    """config/default.yaml + render.frame_rate_hz 5, and its taught target view file."""
    data = yaml.safe_load((ROOT / "config" / "default.yaml").read_text())
    data.setdefault("render", {})["frame_rate_hz"] = 5.0
    d = tmp_path_factory.mktemp("rendered-homing")
    path = d / "room-rendered.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = load_config(path)
    target = d / "target.npz"
    assert main(["teach", "--config", str(path), "--camera", "rendered", "--frames", "3",
                 "--out", str(target), "--seed", "7"]) == 0
    return cfg, target


@pytest.mark.parametrize("pose", POSES, ids=["default-start", "behind", "side"])
def test_homes_from_rendered_images(scenario, pose, capsys):
    cfg, target_file = scenario
    target = TargetView.load(target_file, CameraModel(cfg.camera))
    clock = SimClock()
    hil = build_rendered_loop(cfg, pose, clock=clock, target=target, seed=11)
    assert hil.target is target and len(hil.loop.target) == len(target)
    t0 = time.perf_counter()
    res = hil.loop.run()
    wall = time.perf_counter() - t0
    pos_err, head_err = pose_error(hil.plant.pose)
    with capsys.disabled():
        print(f"\n{pose}: {res.result} after {clock.now():.1f} s simulated ({wall:.1f} s "
              f"wall, {hil.source.status_counts.get('ok', 0)} images): final error "
              f"{100 * pos_err:.2f} cm, {head_err:+.3f} deg")
    assert res.result == "done", (res.fault, [str(t.target) for t in res.transitions])
    assert res.final_phase is Phase.DONE
    phases = [t.target for t in res.transitions]
    for p in (Phase.BOOTSTRAP, Phase.ALIGN, Phase.POSITION, Phase.ORIENTATION):
        assert p in phases
    # the estimate came from images: resection against the taught target view
    assert hil.loop.estimate is not None and hil.loop.estimate.method == "resection"
    assert hil.source.status_counts.get("ok", 0) >= 100
    assert np.all(np.isfinite([c[1:] for c in hil.base.commands]))
    assert pos_err <= 0.05
    assert abs(head_err) <= 2.0
