"""End to end offline: teach (CLI, rendered camera) -> images -> triplets -> tensor."""

from __future__ import annotations

import json

import numpy as np
import pytest

from firmware_py.app.cli import main
from firmware_py.core.angles import wrap_array
from firmware_py.core.tensor import (
    bearings_of_points,
    estimate_tensor,
    metric_tensor,
    transfer_residuals,
)
from firmware_py.core.views import form_triplets
from firmware_py.vision.camera_model import CameraConfig, CameraModel
from firmware_py.vision.frontend import Frontend
from firmware_py.vision.target_view import TargetView, TargetViewError
from hil_sim.config import SceneConfig
from hil_sim.render import Renderer, TexturedWorld


@pytest.fixture(scope="module")
def taught(tmp_path_factory):
    out = tmp_path_factory.mktemp("teach") / "target.npz"
    assert main(["teach", "--camera", "rendered", "--frames", "3", "--out", str(out),
                 "--seed", "4"]) == 0
    cam = CameraModel(CameraConfig())
    return out, cam, TargetView.load(out, cam)


def tensor_angle_deg(a, b) -> float:
    """Angle between two tensors as 8-vectors, up to sign, deg."""
    a, b = np.ravel(a) / np.linalg.norm(a), np.ravel(b) / np.linalg.norm(b)
    return float(np.degrees(np.arccos(min(1.0, abs(float(a @ b))))))


@pytest.mark.parametrize("c1", [(0.4, -1.45, 0.3), (1.0, 1.1, 2.4), (-1.2, -0.9, -0.5)])
def test_images_to_tensor(taught, c1, capsys):
    _, cam, target = taught
    renderer = Renderer(TexturedWorld.from_scene(SceneConfig()), cam)
    rng = np.random.default_rng(8)
    c2 = tuple(0.5 * np.asarray(c1))
    front = Frontend(cam, target)
    r1 = front.process(renderer.render(c1, rng).image, 0.0)
    r2 = front.process(renderer.render(c2, rng).image, 0.1)
    assert r1.ok and r2.ok
    tri = form_triplets(r1.frame, r2.frame, front.target_frame)
    assert len(tri) >= 30
    # ground truth of each triplet: the target keypoint's world point
    obj, p = renderer.world_points((0.0, 0.0, 0.0), target.uv[tri.ids])
    e1 = np.degrees(wrap_array(tri.theta1 - bearings_of_points(c1, p[:, :2])))
    e2 = np.degrees(wrap_array(tri.theta2 - bearings_of_points(c2, p[:, :2])))
    good = (obj >= 0) & (np.abs(e1) <= 1.0) & (np.abs(e2) <= 1.0)
    assert good.mean() >= 0.7
    # the true (metric) tensor explains the correct image triplets at the noise level
    t_true = metric_tensor(c1, c2)
    res = np.degrees(transfer_residuals(t_true, tri.theta1, tri.theta2, tri.theta3))
    assert np.sqrt(np.mean(res[good] ** 2)) <= 0.6
    est = estimate_tensor(tri.theta1, tri.theta2, tri.theta3, rng=np.random.default_rng(0))
    assert est.n_inliers >= 0.6 * len(tri)
    angle = tensor_angle_deg(est.tensor, t_true)
    # reference: the same points, exact bearings + Gaussian noise of the measured RMS
    sigma = np.radians(np.sqrt(np.mean(np.concatenate([e1[good], e2[good]]) ** 2)))
    g = np.random.default_rng(1)
    ref = []
    for _ in range(10):
        th = [bearings_of_points(c, p[good, :2]) + g.normal(0, sigma, good.sum())
              for c in (c1, c2, (0.0, 0.0, 0.0))]
        ref.append(tensor_angle_deg(estimate_tensor(*th, rng=g).tensor, t_true))
    with capsys.disabled():
        print(f"\n{c1}: {len(tri)} triplets, {int((~good).sum())} wrong, "
              f"{est.n_inliers} inliers, bearing RMS "
              f"{np.degrees(sigma):.3f} deg, tensor angle {angle:.2f} deg (same points, "
              f"synthetic noise: median {np.median(ref):.2f}, max {max(ref):.2f} deg)")
    assert angle <= max(2.0 * max(ref), 3.0)


def test_teach_cli_json_and_bad_config(tmp_path, capsys):
    out = tmp_path / "t.npz"
    assert main(["teach", "--camera", "rendered", "--frames", "2", "--out", str(out),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["features"] == len(TargetView.load(out)) and summary["frames"] == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera:\n  u0: 9999\n  bogus: 1\n")
    assert main(["teach", "--config", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "camera" in err and "bogus" in err
    dup = tmp_path / "dup.yaml"
    dup.write_text("camera:\n  width: 640\n  width: 320\n")
    assert main(["teach", "--config", str(dup), "--out", str(out)]) == 2
    assert "duplicate" in capsys.readouterr().err
    assert main(["teach", "--out", str(out), "--source", str(tmp_path / "nope")]) == 1
    assert "not a device" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["teach", "--out", str(out), "--frames", "0"])


def test_teach_with_another_calibration_is_refused(tmp_path):
    cfg = tmp_path / "cam.yaml"
    cfg.write_text("camera:\n  forward_angle: 0.0\n")
    out = tmp_path / "t.npz"
    assert main(["teach", "--config", str(cfg), "--camera", "rendered", "--frames", "2",
                 "--out", str(out)]) == 0
    with pytest.raises(TargetViewError, match="forward_angle"):
        TargetView.load(out, CameraModel(CameraConfig()))
    TargetView.load(out, CameraModel(CameraConfig(forward_angle=0.0)))


def test_teach_from_an_image_directory(tmp_path, capsys):
    """`tt1d teach --source DIR`: the capture path (drivers.camera) end to end."""
    import cv2

    renderer = Renderer(TexturedWorld.from_scene(SceneConfig()), CameraModel(CameraConfig()))
    rng = np.random.default_rng(0)
    shots = tmp_path / "shots"
    shots.mkdir()
    for k in range(4):
        cv2.imwrite(str(shots / f"{k:02d}.png"), renderer.render((0.0, 0.0, 0.0), rng).image)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(f"capture:\n  source: {shots}\n  fps: 100\n")
    out = tmp_path / "t.npz"
    assert main(["teach", "--config", str(cfg), "--frames", "4", "--out", str(out),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 4 and summary["features"] >= 500
    # too few frames in the directory: a clear error, exit code 1
    assert main(["teach", "--config", str(cfg), "--frames", "9", "--out", str(out)]) == 1
    assert "ended" in capsys.readouterr().err
