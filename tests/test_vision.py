"""Camera model, target-view file format and front end (images -> bearing frames)."""

from __future__ import annotations

import json
import math
import zipfile

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from firmware_py.core.angles import wrap_array
from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import CapturedFrame, DriverError, FrameGrabber
from firmware_py.core.tensor import bearings_of_points
from firmware_py.core.views import form_triplets
from firmware_py.vision.camera_model import CameraConfig, CameraModel
from firmware_py.vision.config import FrontendConfig
from firmware_py.vision.frontend import Frontend, VisionBearingSource, VisionError
from firmware_py.vision.target_view import TargetView, TargetViewError
from hil_sim.config import SceneConfig
from hil_sim.render import Renderer, TexturedWorld

# ----------------------------------------------------------------------------- camera model


def test_omni_forward_is_up_and_right_is_positive():
    cam = CameraModel(CameraConfig(width=640, height=480))
    u0, v0 = cam.config.centre
    uv = np.array([[u0, v0 - 100], [u0 + 100, v0], [u0 - 100, v0], [u0, v0 + 100]])
    np.testing.assert_allclose(cam.bearings(uv), [0.0, math.pi / 2, -math.pi / 2, math.pi],
                               atol=1e-12)


def test_omni_counter_clockwise_and_offset():
    cam = CameraModel(CameraConfig(clockwise=False, forward_angle=0.0))
    u0, v0 = cam.config.centre
    # forward along +u; clockwise=False: a point below (+v, clockwise as displayed) is -90 deg
    np.testing.assert_allclose(cam.bearings([[u0 + 50, v0], [u0, v0 + 50]]),
                               [0.0, -math.pi / 2], atol=1e-12)


@pytest.mark.parametrize("cfg", [CameraConfig(), CameraConfig(clockwise=False, u0=300.5,
                                                              v0=250.0, forward_angle=0.7)])
def test_omni_pixel_round_trip(cfg):
    cam = CameraModel(cfg)
    theta = np.linspace(-math.pi + 1e-3, math.pi, 37)
    uv = cam.pixel(theta, 120.0)
    np.testing.assert_allclose(wrap_array(cam.bearings(uv) - theta), 0.0, atol=1e-12)
    assert np.all(cam.usable(uv))


def test_panorama_columns_to_bearings():
    cam = CameraModel(CameraConfig(mode="panorama", width=720, height=180))
    theta = cam.bearings([[360, 90], [420, 90], [300, 90], [0, 90]])
    np.testing.assert_allclose(theta, np.radians([0.0, 30.0, -30.0, 180.0]), atol=1e-12)
    np.testing.assert_allclose(cam.column(np.radians([30.0, -30.0])), [420.0, 300.0])
    left = CameraModel(CameraConfig(mode="panorama", width=720, height=180, clockwise=False))
    assert left.bearings([[420, 90]])[0] == pytest.approx(-math.radians(30.0))


def test_usable_ring_and_mask():
    cam = CameraModel(CameraConfig(r_min=60, r_max=200))
    u0, v0 = cam.config.centre
    assert cam.usable([[u0 + 100, v0], [u0 + 30, v0], [u0 + 210, v0]]).tolist() == [
        True, False, False]
    m = cam.mask()
    assert m.shape == (480, 640) and m.dtype == np.uint8
    assert m[int(v0), int(u0) + 100] == 255 and m[int(v0), int(u0)] == 0


@pytest.mark.parametrize("bad", [dict(u0=700.0), dict(r_min=300.0), dict(width=4),
                                 dict(mode="fisheye"), dict(unknown=1),
                                 dict(mode="panorama", row_min=200.0, row_max=100.0)])
def test_camera_config_rejects_garbage(bad):
    with pytest.raises(ValidationError):
        CameraConfig(**bad)


def test_fingerprint_and_calibration_diff():
    a, b = CameraModel(CameraConfig()), CameraModel(CameraConfig())
    c = CameraModel(CameraConfig(u0=321.0))
    assert a.fingerprint() == b.fingerprint() != c.fingerprint()
    assert a.same_calibration(b.calibration()) == []
    assert a.same_calibration(c.calibration()) == ["u0"]


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scene():
    cam = CameraModel(CameraConfig())
    renderer = Renderer(TexturedWorld.from_scene(SceneConfig(seed=1)), cam)
    front = Frontend(cam, None, FrontendConfig())
    rng = np.random.default_rng(11)
    target = front.teach([renderer.render((0.0, 0.0, 0.0), rng).image for _ in range(3)])
    front.set_target(target)
    obj_t, p_t = renderer.world_points((0.0, 0.0, 0.0), target.uv)
    return dict(cam=cam, renderer=renderer, target=target, obj_t=obj_t, p_t=p_t)


def _frontend(scene, **kw) -> Frontend:
    return Frontend(scene["cam"], scene["target"], FrontendConfig(**kw))


def match_errors(scene, pose, frame: BearingFrame):
    """Bearing errors (deg) of a frame against the true bearings of the matched target
    keypoints' world points, and a mask of the wrong matches (the target keypoint is not on
    a surface, or the error exceeds 1 deg: a different scene point)."""
    ids = frame.ids
    truth = bearings_of_points(pose, scene["p_t"][ids, :2])
    err = np.degrees(wrap_array(frame.bearings - truth))
    wrong = (scene["obj_t"][ids] < 0) | ~(np.abs(err) <= 1.0)
    return err, wrong


# ----------------------------------------------------------------------------- target view


def test_target_view_round_trip(scene, tmp_path):
    t = scene["target"]
    path = t.save(tmp_path / "target")           # no suffix added
    assert path == tmp_path / "target" and path.exists()
    back = TargetView.load(path, scene["cam"])
    for name in ("uv", "descriptors", "bearings", "image", "octave"):
        np.testing.assert_array_equal(getattr(back, name), getattr(t, name))
    assert back.calibration == t.calibration and back.detector == "orb"
    np.testing.assert_array_equal(back.frame().ids, np.arange(len(t)))


def test_target_view_other_calibration_is_a_clear_error(scene, tmp_path):
    path = scene["target"].save(tmp_path / "t.npz")
    other = CameraModel(CameraConfig(forward_angle=0.0))
    with pytest.raises(TargetViewError, match="another camera calibration.*forward_angle"):
        TargetView.load(path, other)
    with pytest.raises(TargetViewError, match="another camera calibration"):
        Frontend(other, scene["target"])


def test_target_view_detector_mismatch(scene):
    with pytest.raises(TargetViewError, match="orb"):
        Frontend(scene["cam"], scene["target"], FrontendConfig(detector="sift"))


def _rewrite(src, dst, **changes):
    with np.load(src) as z:
        data = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    np.savez(dst, **data)


def test_corrupt_target_files(scene, tmp_path):
    good = scene["target"].save(tmp_path / "good.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"\x00not a zip" * 100)
    truncated = tmp_path / "trunc.npz"
    truncated.write_bytes(good.read_bytes()[:2000])
    header = json.loads(bytes(np.load(good)["header"]).decode())
    newer = dict(header, version=99)
    _rewrite(good, tmp_path / "newer.npz",
             header=np.frombuffer(json.dumps(newer).encode(), np.uint8))
    _rewrite(good, tmp_path / "missing.npz", descriptors=None)
    tampered = np.load(good)["bearings"].copy()
    tampered[0] += 0.1
    _rewrite(good, tmp_path / "tampered.npz", bearings=tampered)
    _rewrite(good, tmp_path / "badjson.npz", header=np.frombuffer(b"{not json", np.uint8))
    cases = {"garbage.npz": "corrupt", "trunc.npz": "corrupt|missing",
             "newer.npz": "version 99", "missing.npz": "missing descriptors",
             "tampered.npz": "do not follow", "badjson.npz": "corrupt target view header",
             "absent.npz": "no such"}
    for name, msg in cases.items():
        with pytest.raises(TargetViewError, match=msg):
            TargetView.load(tmp_path / name)
    assert zipfile.is_zipfile(good)


# ----------------------------------------------------------------------------- front end


def test_bearings_match_ground_truth(scene, capsys):
    """Acceptance: RMS bearing error <= 0.3 deg at the default resolution (640x480) over
    the correct matches of several views; wrong matches are counted."""
    front = _frontend(scene)
    rng = np.random.default_rng(5)
    errs, n_wrong, n_all = [], 0, 0
    for pose in [(0.3, -1.4, 0.4), (-1.0, -1.0, -0.6), (1.2, 0.8, 2.0), (-0.5, 1.4, -2.5)]:
        front.reset()
        res = front.process(scene["renderer"].render(pose, rng).image, stamp=1.0)
        assert res.ok, res.reason
        err, wrong = match_errors(scene, pose, res.frame)
        errs.append(err[~wrong])
        n_wrong += int(wrong.sum())
        n_all += err.size
    e = np.concatenate(errs)
    rms = float(np.sqrt(np.mean(e ** 2)))
    with capsys.disabled():
        print(f"\nbearing RMS {rms:.3f} deg over {e.size} correct matches; "
              f"{n_wrong}/{n_all} wrong matches")
    assert e.size >= 200
    assert rms <= 0.3
    assert n_wrong / n_all < 0.35


@pytest.mark.parametrize("pose", [(0.006, -0.004, 0.0), (-0.01, 0.02, math.pi / 2),
                                  (0.02, 0.01, math.pi), (0.0, -0.03, -2.4)])
def test_target_refinement_removes_pixel_quantisation(scene, pose):
    """Near the target (where homing ends) ORB keypoints sit on the pixel grid: unrefined,
    the bearings are quantised (~0.2 deg RMS once the heading differs; at the same heading
    they stick to the target's pixels). LK against the exposure-matched, rotated target
    image gets them well below that."""
    img = scene["renderer"].render(pose, np.random.default_rng(4)).image
    rms = {}
    for refine in (True, False):
        front = _frontend(scene, target_refine=refine)
        res = front.process(img, stamp=1.0)
        assert res.ok, res.reason
        err, wrong = match_errors(scene, pose, res.frame)
        rms[refine] = float(np.sqrt(np.mean(err[~wrong] ** 2)))
        if refine:
            assert res.counts["refined"] >= 0.8 * res.counts["accepted"]
            assert wrong.mean() < 0.1
    assert rms[True] <= 0.1
    assert rms[True] <= 0.6 * rms[False]


def test_far_views_are_not_refined(scene):
    """The frame gate: a view 1.7 m away no longer looks like the target (LK residual),
    so its features keep their detected positions (consistent across the far views of
    bootstrap); without the gate they would be refined."""
    pose = (1.2, 0.8, 2.0)
    img = scene["renderer"].render(pose, np.random.default_rng(6)).image
    gated = _frontend(scene).process(img, 1.0)
    plain = _frontend(scene, target_refine=False).process(img, 1.0)
    ungated = _frontend(scene, target_refine_max_error=0.0).process(img, 1.0)
    assert gated.counts["refined"] == 0 and ungated.counts["refined"] > 0
    np.testing.assert_array_equal(gated.frame.bearings, plain.frame.bearings)
    assert not np.array_equal(ungated.frame.bearings, plain.frame.bearings)


def test_frame_ids_are_target_indices_and_join(scene):
    front = _frontend(scene)
    rng = np.random.default_rng(2)
    r = scene["renderer"]
    c1, c2 = (0.4, -1.4, 0.3), (0.2, -0.8, 0.1)
    first = front.process(r.render(c1, rng).image, 0.0, seq=1)
    second = front.process(r.render(c2, rng).image, 0.1, seq=2)
    assert first.initial and not second.initial and front.initial_frame is first.frame
    assert second.frame.stamp == 0.1 and second.frame.seq == 2
    assert set(second.frame.ids) <= set(first.frame.ids) <= set(range(len(scene["target"])))
    tri = form_triplets(first.frame, second.frame, front.target_frame)
    assert len(tri) >= 20
    np.testing.assert_array_equal(tri.theta3, scene["target"].bearings[tri.ids])


def test_initial_check_drops_contradicted_matches(scene):
    rng = np.random.default_rng(3)
    r = scene["renderer"]
    imgs = [r.render(p, rng).image for p in [(0.4, -1.4, 0.3), (0.2, -0.8, 0.1)]]
    counts = {}
    for policy in ("agree", "no_contradiction"):
        front = _frontend(scene, initial_policy=policy)
        front.process(imgs[0], 0.0)
        counts[policy] = front.process(imgs[1], 0.1).counts
    assert counts["agree"]["accepted"] == counts["agree"]["initial_agree"]
    assert counts["agree"]["accepted"] <= counts["no_contradiction"]["accepted"]
    assert counts["no_contradiction"]["accepted"] <= counts["no_contradiction"][
        "target_matches"]


def test_lucas_kanade_tracking(scene):
    front = _frontend(scene, lk=True, lk_redetect_every=3, lk_min_tracked=20)
    rng = np.random.default_rng(4)
    results = []
    poses = [(0.3, -1.4 + 0.02 * k, 0.4 - 0.005 * k) for k in range(6)]
    for k, pose in enumerate(poses):
        res = front.process(scene["renderer"].render(pose, rng).image, 0.1 * k, seq=k)
        assert res.ok, res.reason
        results.append(res)
        err, wrong = match_errors(scene, pose, res.frame)
        assert np.sqrt(np.mean(err[~wrong] ** 2)) <= 0.3
    assert [r.tracked for r in results] == [False, True, True, True, False, True]


BAD_IMAGES = {
    "no_image": None,
    "bad_image": np.zeros((0, 0), np.uint8),
    "black_image": np.zeros((480, 640), np.uint8),
    "flat_image": np.full((480, 640), 128, np.uint8),
}


@pytest.mark.parametrize("status", sorted(BAD_IMAGES))
def test_bad_images_give_flagged_empty_frames(scene, status):
    front = _frontend(scene)
    res = front.process(BAD_IMAGES[status], stamp=2.0, seq=7)
    assert res.status == status and not res.ok and res.reason
    assert len(res.frame) == 0 and res.frame.stamp == 2.0 and res.frame.seq == 7
    assert front.initial_frame is None


@pytest.mark.parametrize("image, why", [
    (np.zeros((240, 320), np.uint8) + 100, "320x240"),
    (np.zeros((480, 640), np.float32), "uint8"),
    (np.zeros((480, 640, 2), np.uint8), "shape"),
    ("not an image", "shape"),
])
def test_malformed_images(scene, image, why):
    res = _frontend(scene).process(image, stamp=0.0)
    assert res.status == "bad_image" and why in res.reason and len(res.frame) == 0


def test_too_few_features_and_matches(scene):
    front = _frontend(scene)
    img = np.full((480, 640), 90, np.uint8)
    cv2.circle(img, (320, 240), 200, 160, 40)   # a smooth ring: contrast, no corners
    res = front.process(cv2.GaussianBlur(img, (0, 0), 6), 0.0)
    assert res.status == "too_few_features" and len(res.frame) == 0
    good = scene["renderer"].render((0.3, -1.0, 0.2)).image
    same = front.process(good, 0.0)
    assert same.ok
    strict = _frontend(scene, min_matches=len(same.frame) + 1).process(good, 0.0)
    assert strict.status == "too_few_matches" and len(strict.frame) == 0
    assert strict.counts["accepted"] == len(same.frame)
    other = Renderer(TexturedWorld.from_scene(SceneConfig(seed=99)), scene["cam"])   # another world
    res = _frontend(scene).process(other.render((0, 0, 0)).image, 0.0)
    # only chance matches against a world with other textures
    assert res.counts["accepted"] < len(same.frame) / 3


def test_colour_images_are_accepted(scene):
    grey = scene["renderer"].render((0.3, -1.0, 0.2)).image
    res = _frontend(scene).process(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), 0.0)
    assert res.ok and len(res.frame) > 50


def test_unavailable_detector_is_a_clear_error(scene):
    if hasattr(cv2, "AKAZE_create"):
        pytest.skip("this OpenCV build has AKAZE")
    with pytest.raises(VisionError, match="akaze"):
        Frontend(scene["cam"], None, FrontendConfig(detector="akaze"))


def test_sift_is_selectable(scene):
    if not hasattr(cv2, "SIFT_create"):
        pytest.skip("no SIFT in this OpenCV build")
    cam, r = scene["cam"], scene["renderer"]
    front = Frontend(cam, None, FrontendConfig(detector="sift", max_features=600))
    target = front.teach([r.render((0, 0, 0)).image])
    assert target.descriptors.dtype == np.float32 and target.detector == "sift"
    front.set_target(target)
    res = front.process(r.render((0.2, -0.5, 0.1)).image, 0.0)
    assert res.ok and len(res.frame) > 30


def test_teach_rejects_unstable_or_bad_frames(scene):
    front = Frontend(scene["cam"])
    with pytest.raises(VisionError, match="stable"):
        # frames from different places: few features are stable across them
        r = scene["renderer"]
        front.teach([r.render(p).image for p in [(0, 0, 0), (1.5, 1.5, 1.5), (-1.5, 1, 3)]],
                     min_fraction=1.0, max_jitter_px=0.5)
    with pytest.raises(VisionError, match="at least one"):
        front.teach([])
    with pytest.raises(ValueError):
        front.teach([scene["target"].image], min_fraction=2.0)


# ----------------------------------------------------------------------------- source


class _Grabber(FrameGrabber):
    def __init__(self, items):
        self.items = list(items)
        self.closed = False

    def grab(self):
        item = self.items.pop(0) if self.items else None
        if isinstance(item, Exception):
            raise item
        return item

    def close(self):
        self.closed = True


def test_vision_bearing_source_reports_why(scene):
    good = scene["renderer"].render((0.3, -1.0, 0.2)).image
    grabber = _Grabber([None, CapturedFrame(np.zeros((480, 640), np.uint8), 1.0, 1),
                        CapturedFrame(good, 2.0, 2), DriverError("camera unplugged"),
                        CapturedFrame(good, math.nan, 3)])
    src = VisionBearingSource(grabber, _frontend(scene))
    assert src.poll() is None and src.status == "waiting"
    black = src.poll()
    assert len(black) == 0 and src.status == "black_image" and "black" in src.reason
    frame = src.poll()
    assert src.status == "ok" and len(frame) > 50 and frame.stamp == 2.0
    assert src.initial_frame is frame
    assert src.poll() is None and src.status == "camera_error" and "unplugged" in src.reason
    assert src.poll() is None and src.status == "bad_image"
    src.reset()
    assert src.initial_frame is None
    src.close()
    assert grabber.closed


def test_process_without_target_is_an_error(scene):
    with pytest.raises(VisionError, match="target"):
        Frontend(scene["cam"]).process(scene["target"].image, 0.0)
