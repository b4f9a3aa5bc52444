"""Vision front end: grey images -> bearing frames whose ids are target keypoint indices.

Per frame (`Frontend.process`):

1. check the image (None, empty, wrong size, black, flat -> a flagged, empty frame);
2. detect features in the camera's usable ring (ORB by default; AKAZE or SIFT when the
   OpenCV build has them), optionally refine them to sub-pixel (`cv2.cornerSubPix`);
3. match descriptors against the target view (Lowe's ratio test + mutual best match);
4. the first usable frame after `reset()` becomes the initial view (view 1). Later
   frames are also matched against the initial view, and a feature is kept only if the
   current<->initial match agrees with both target matches (a triplet "matched in all
   three");
5. the accepted features' positions are refined to sub-pixel against the taught target
   image (exposure-matched, rotated by the heading change; Lucas-Kanade), which removes
   the pixel quantisation of the keypoints (`target_refine`);
6. optionally, between full detections, Lucas-Kanade tracking carries the accepted
   features from the previous frame (forward-backward checked), re-detecting every
   `lk_redetect_every` frames or when too few survive.

The output is a `firmware_py.core.frames.BearingFrame` with ids = target keypoint indices, so
`firmware_py.core.views.form_triplets(initial, current, target)` joins the views; the
tensor RANSAC does the final outlier rejection. A frame that cannot be used is an
EMPTY frame with `FrontendResult.status` saying why: the loop then has no triplets and
holds with zero command. `VisionBearingSource` wraps a frame grabber and a front end
as a `firmware_py.core.ports.BearingSource`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from firmware_py.core.frames import BearingFrame
from firmware_py.core.ports import BearingSource, DriverError, FrameGrabber
from firmware_py.vision.camera_model import CameraModel
from firmware_py.vision.config import FrontendConfig
from firmware_py.vision.target_view import TargetView, TargetViewError

log = logging.getLogger("tt1d.vision")


class BadImageError(ValueError):
    """An image cannot be used; `status` is the machine-readable cause."""

    def __init__(self, status: str, message: str):
        super().__init__(message)
        self.status = status


class VisionError(ValueError):
    """Bad front-end setup (detector unavailable, target/detector mismatch)."""


@dataclass(frozen=True)
class FeatureSet:
    """Features of one image: uv (n, 2) px, descriptors (n, d), octave, size, angle,
    response (n,)."""

    uv: np.ndarray
    descriptors: np.ndarray
    octave: np.ndarray
    size: np.ndarray
    angle: np.ndarray
    response: np.ndarray

    def __len__(self) -> int:
        return int(self.uv.shape[0])

    def subset(self, idx) -> "FeatureSet":
        return FeatureSet(self.uv[idx], self.descriptors[idx], self.octave[idx],
                          self.size[idx], self.angle[idx], self.response[idx])


@dataclass(frozen=True)
class FrontendResult:
    """What `Frontend.process` made of one image.

    frame:    the current view's bearing frame (EMPTY when status != "ok").
    status:   "ok", "no_image", "bad_image", "black_image", "flat_image",
              "too_few_features", "too_few_matches".
    reason:   human-readable explanation ("" when ok).
    initial:  True when this frame became the initial view.
    tracked:  True when produced by Lucas-Kanade tracking (no detection).
    counts:   keypoints, target matches, initial matches, accepted features.
    timings_ms: extract, match, triplets (wall time, informative only).
    """

    frame: BearingFrame
    status: str
    reason: str = ""
    initial: bool = False
    tracked: bool = False
    counts: dict = field(default_factory=dict)
    timings_ms: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def make_detector(config: FrontendConfig):
    """The OpenCV feature detector of `config` (VisionError if the build lacks it)."""
    if config.detector == "orb":
        return cv2.ORB_create(nfeatures=config.max_features,
                              scaleFactor=config.orb_scale_factor,
                              nlevels=config.orb_levels, edgeThreshold=15, patchSize=15,
                              fastThreshold=config.fast_threshold)
    name = {"akaze": "AKAZE_create", "sift": "SIFT_create"}[config.detector]
    factory = getattr(cv2, name, None)
    if factory is None:
        raise VisionError(f"detector {config.detector!r} is not available in this OpenCV "
                          f"build ({cv2.__version__}); use 'orb'")
    if config.detector == "sift":
        return factory(nfeatures=config.max_features)
    return factory()


def binary_descriptors(detector_name: str) -> bool:
    return detector_name in ("orb", "akaze")


class Frontend:
    """Images -> bearing frames against one taught `TargetView` (see module doc)."""

    def __init__(self, camera: CameraModel, target: TargetView | None = None,
                 config: FrontendConfig | None = None, *, timer=time.perf_counter):
        self.camera = camera
        self.config = config or FrontendConfig()
        self._detector = make_detector(self.config)
        norm = cv2.NORM_HAMMING if binary_descriptors(self.config.detector) else cv2.NORM_L2
        self._matcher = cv2.BFMatcher(norm)
        self._timer = timer
        self.target: TargetView | None = None
        self._target_frame: BearingFrame | None = None
        self._target_stats: tuple[float, float] | None = None
        self._ring_stats = None      # (image, mean, std) of the last checked image
        if target is not None:
            self.set_target(target)
        self.reset()

    # ------------------------------------------------------------------ setup
    def set_target(self, target: TargetView) -> None:
        """Use `target` as view 3 (checks calibration and detector)."""
        target.check_camera(self.camera)
        if target.detector != self.config.detector:
            raise TargetViewError(f"target view was taught with the {target.detector!r} "
                                  f"detector, the front end uses {self.config.detector!r}")
        self.target = target
        self._target_frame = target.frame()
        self._target_stats = None
        self.reset()

    @property
    def target_frame(self) -> BearingFrame:
        if self._target_frame is None:
            raise VisionError("no target view loaded")
        return self._target_frame

    def reset(self) -> None:
        """Forget the initial view and the tracks: the next usable frame is view 1."""
        self._initial: FeatureSet | None = None
        self._initial_ids: np.ndarray | None = None
        self.initial_frame: BearingFrame | None = None
        self._prev_image: np.ndarray | None = None
        self._prev_uv: np.ndarray | None = None
        self._prev_ids: np.ndarray | None = None
        self._since_detect = 0

    # ------------------------------------------------------------------ images
    def check_image(self, image) -> np.ndarray:
        """Return the image as a 2-D uint8 grey array, or raise `BadImageError`."""
        if image is None:
            raise BadImageError("no_image", "no image")
        img = np.asarray(image)
        if img.size == 0:
            raise BadImageError("bad_image", "empty image")
        if img.ndim == 3 and img.shape[2] in (3, 4):
            if img.dtype != np.uint8:
                raise BadImageError("bad_image", f"colour image must be uint8, got {img.dtype}")
            code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            img = cv2.cvtColor(img, code)
        elif img.ndim == 3 and img.shape[2] == 1:
            img = img[:, :, 0]
        if img.ndim != 2:
            raise BadImageError("bad_image", f"image has shape {img.shape}, not an image")
        if img.dtype != np.uint8:
            raise BadImageError("bad_image", f"image must be uint8, got {img.dtype}")
        w, h = self.camera.size
        if img.shape != (h, w):
            raise BadImageError("bad_image", f"image is {img.shape[1]}x{img.shape[0]} px, the "
                                             f"camera calibration is {w}x{h}")
        img = np.ascontiguousarray(img)
        mean, std = ring_stats(img, self.camera.mask())
        self._ring_stats = (img, mean, std)
        if mean < self.config.black_level:
            raise BadImageError("black_image", f"image is black (mean grey {mean:.1f} < "
                                               f"{self.config.black_level})")
        if std < self.config.min_contrast:
            raise BadImageError("flat_image", f"image has no contrast (grey std {std:.1f} < "
                                              f"{self.config.min_contrast})")
        return img

    def extract(self, image, *, refine: bool | None = None) -> FeatureSet:
        """Detect and describe features of a checked grey image inside the usable ring."""
        return self._extract_checked(self.check_image(image), refine)

    def _extract_checked(self, img: np.ndarray, refine: bool | None = None) -> FeatureSet:
        c = self.config
        kps, desc = self._detector.detectAndCompute(img, self.camera.mask())
        if desc is None or len(kps) == 0:
            return _empty_features(self.config.detector)
        uv = np.array([k.pt for k in kps], dtype=np.float64)
        octave = np.array([k.octave & 0xFF if c.detector != "orb" else k.octave
                           for k in kps], dtype=np.int32)
        if c.detector == "sift":   # SIFT packs the octave as a signed byte
            octave = np.array([((k.octave & 0xFF) ^ 0x80) - 0x80 + 1 for k in kps],
                              dtype=np.int32)
        feats = FeatureSet(uv, desc, octave,
                           np.array([k.size for k in kps], np.float32),
                           np.array([k.angle for k in kps], np.float32),
                           np.array([k.response for k in kps], np.float32))
        keep = (feats.octave <= c.max_octave) & self.camera.usable(uv)
        feats = feats.subset(np.flatnonzero(keep))
        if (c.subpixel if refine is None else refine) and len(feats):
            feats = FeatureSet(self.refine(img, feats.uv), *(
                getattr(feats, n) for n in ("descriptors", "octave", "size", "angle",
                                            "response")))
        return feats

    def refine(self, img: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Sub-pixel corner refinement; points that move too far keep their position."""
        c = self.config
        pts = uv.astype(np.float32).reshape(-1, 1, 2).copy()
        cv2.cornerSubPix(img, pts, (c.subpixel_window, c.subpixel_window), (-1, -1),
                         (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.01))
        new = pts.reshape(-1, 2).astype(np.float64)
        moved = np.hypot(*(new - uv).T)
        bad = ~np.isfinite(moved) | (moved > c.subpixel_max_shift) | ~self.camera.usable(new)
        new[bad] = uv[bad]
        return new

    def refine_to_target(self, img: np.ndarray, ids: np.ndarray,
                         uv: np.ndarray) -> tuple[np.ndarray, int]:
        """Sub-pixel positions of target features `ids` in the checked grey image `img`,
        starting from their detected positions `uv` (n, 2): Lucas-Kanade from the taught
        target image, rotated by the heading change of the matches (see `FrontendConfig`
        `target_refine`). Returns (uv', number refined); unrefined points keep `uv`."""
        c, tgt = self.config, self.target
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if tgt is None or uv.shape[0] == 0 or tgt.image.shape != img.shape:
            return uv, 0
        pt = tgt.uv[ids]
        cam = self.camera.config
        if cam.mode == "omni":
            u0, v0 = cam.centre
            da = (np.arctan2(uv[:, 1] - v0, uv[:, 0] - u0)
                  - np.arctan2(pt[:, 1] - v0, pt[:, 0] - u0))
            a = _circular_median(da)
            ca, sa = math.cos(a), math.sin(a)
            M = np.array([[ca, -sa, u0 - ca * u0 + sa * v0],
                          [sa, ca, v0 - sa * u0 - ca * v0]])
            border = cv2.BORDER_CONSTANT
        else:
            w = img.shape[1]
            du = uv[:, 0] - pt[:, 0]
            shift = w / (2 * math.pi) * _circular_median(du * (2 * math.pi / w))
            M = np.array([[1.0, 0.0, shift], [0.0, 1.0, 0.0]])
            border = cv2.BORDER_WRAP
        # photometric normalisation: exposure (gain, offset) of the target -> this image
        if self._target_stats is None:
            self._target_stats = ring_stats(tgt.image, self.camera.mask())
        mt, st_ = self._target_stats
        cached = self._ring_stats
        if cached is not None and cached[0] is img:
            mc, sc = cached[1], cached[2]
        else:
            mc, sc = ring_stats(img, self.camera.mask())
        gain = sc / st_ if st_ > 0 else 1.0
        lut = np.clip(np.rint((np.arange(256) - mt) * gain + mc), 0, 255).astype(np.uint8)
        warped = cv2.warpAffine(cv2.LUT(tgt.image, lut), M, (img.shape[1], img.shape[0]),
                                flags=cv2.INTER_LINEAR, borderMode=border)
        p0 = (pt @ M[:, :2].T + M[:, 2]).astype(np.float32).reshape(-1, 1, 2)
        guess = uv.astype(np.float32).reshape(-1, 1, 2).copy()
        lk = dict(winSize=(c.target_refine_window, c.target_refine_window),
                  maxLevel=c.target_refine_levels,
                  criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.01))
        p1, st, lk_err = cv2.calcOpticalFlowPyrLK(warped, img, p0, guess,
                                                  flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        if p1 is None:
            return uv, 0
        st = st.ravel() == 1
        if c.target_refine_max_error > 0:
            # the whole frame or nothing: refine only a view that still looks like the
            # target (far away the patches change scale; a per-feature mix of refined and
            # detected positions is inconsistent between views)
            tracked = lk_err.ravel()[st]
            if tracked.size == 0 or float(np.median(tracked)) > c.target_refine_max_error:
                return uv, 0
        pb, stb, _ = cv2.calcOpticalFlowPyrLK(img, warped, p1, p0.copy(),
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        new = p1.reshape(-1, 2).astype(np.float64)
        fb = np.hypot(*(pb.reshape(-1, 2) - p0.reshape(-1, 2)).T)
        moved = np.hypot(*(new - uv).T)
        ok = st & (stb.ravel() == 1) & (fb <= c.target_refine_max_fb)
        ok &= np.isfinite(moved) & (moved <= c.target_refine_max_shift)
        ok &= self.camera.usable(new)
        out = uv.copy()
        out[ok] = new[ok]
        return out, int(np.count_nonzero(ok))

    def match(self, query: np.ndarray, train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ratio-test (+ mutual) matches between descriptor sets: (query_idx, train_idx)."""
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        if query is None or train is None or len(query) < 1 or len(train) < 2:
            return empty
        c = self.config
        knn = self._matcher.knnMatch(query, train, k=2)
        pairs = [(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance)
                 for m in knn if len(m) == 2]
        if not pairs:
            return empty
        arr = np.array(pairs, dtype=np.float64)
        ok = arr[:, 2] < c.ratio * arr[:, 3]
        if c.max_distance > 0:
            ok &= arr[:, 2] <= c.max_distance
        qi, ti = arr[ok, 0].astype(np.int64), arr[ok, 1].astype(np.int64)
        if c.mutual and qi.size:
            # reverse best match, only for the train features that were picked
            cand = np.unique(ti)
            back = self._matcher.match(train[cand], query)
            best = np.full(len(train), -1, np.int64)
            for m in back:
                best[cand[m.queryIdx]] = m.trainIdx
            keep = best[ti] == qi
            qi, ti = qi[keep], ti[keep]
        # a train feature may still be claimed twice without the mutual check: keep first
        _, first = np.unique(ti, return_index=True)
        first.sort()
        return qi[first], ti[first]

    # ------------------------------------------------------------------ per frame
    def process(self, image, stamp: float, seq: int = 0) -> FrontendResult:
        """Turn one image (captured at `stamp`, s) into the current view's bearing frame."""
        if self.target is None:
            raise VisionError("no target view loaded")
        t0 = self._timer()
        try:
            img = self.check_image(image)
        except BadImageError as exc:
            self._prev_image = None
            return self._flag(exc.status, str(exc), stamp, seq)
        c = self.config
        if (c.lk and self._prev_image is not None and self._initial is not None
                and self._since_detect < c.lk_redetect_every):
            res = self._track(img, stamp, seq, t0)
            if res is not None:
                return res
        return self._detect(img, stamp, seq, t0)

    def _flag(self, status, reason, stamp, seq, counts=None, timings=None) -> FrontendResult:
        frame = BearingFrame.create(np.zeros(0, np.int64), np.zeros(0), stamp=stamp, seq=seq)
        return FrontendResult(frame, status, reason, counts=counts or {},
                              timings_ms=timings or {})

    def _detect(self, img, stamp, seq, t0) -> FrontendResult:
        c = self.config
        feats = self._extract_checked(img, refine=False)
        t1 = self._timer()
        counts = {"keypoints": len(feats)}
        if len(feats) < c.min_features:
            self._prev_image = None
            return self._flag("too_few_features", f"only {len(feats)} features detected "
                              f"(< {c.min_features})", stamp, seq, counts,
                              {"extract": (t1 - t0) * 1e3})
        it, ic = self.match(self.target.descriptors, feats.descriptors)
        counts["target_matches"] = int(it.size)
        became_initial = False
        if self._initial is None:
            ids, cur = it, ic
            became_initial = True
        else:
            ii, ic2 = self.match(self._initial.descriptors, feats.descriptors)
            counts["initial_matches"] = int(ii.size)
            if c.check_initial:
                init_of = np.full(len(feats), -1, np.int64)
                init_of[ic2] = self._initial_ids[ii]
                agree = init_of[ic] == it
                counts["initial_agree"] = int(np.count_nonzero(agree))
                # "no_contradiction" drops only the matches the initial view contradicts
                keep = agree if c.initial_policy == "agree" else (init_of[ic] < 0) | agree
                keep &= np.isin(it, self._initial_ids)
                ids, cur = it[keep], ic[keep]
            else:
                have = np.isin(it, self._initial_ids)
                ids, cur = it[have], ic[have]
        t2 = self._timer()
        counts["accepted"] = int(ids.size)
        if ids.size < c.min_matches:
            self._prev_image = None
            return self._flag("too_few_matches", f"only {ids.size} features matched the "
                              f"target{'' if became_initial else ' and the initial view'} "
                              f"(< {c.min_matches})", stamp, seq, counts,
                              {"extract": (t1 - t0) * 1e3, "match": (t2 - t1) * 1e3})
        uv = self.refine(img, feats.uv[cur]) if c.subpixel else feats.uv[cur]
        if c.target_refine:
            uv, n_refined = self.refine_to_target(img, ids, uv)
            counts["refined"] = n_refined
        frame = BearingFrame.create(ids, self.camera.bearings(uv), stamp=stamp, seq=seq)
        if became_initial:
            self._initial = feats.subset(cur)
            self._initial_ids = ids.copy()
            self.initial_frame = frame
        self._prev_image, self._prev_uv, self._prev_ids = img, uv, ids
        self._since_detect = 0
        t3 = self._timer()
        return FrontendResult(frame, "ok", initial=became_initial, counts=counts,
                              timings_ms={"extract": (t1 - t0) * 1e3,
                                          "match": (t2 - t1) * 1e3,
                                          "triplets": (t3 - t2) * 1e3})

    def _track(self, img, stamp, seq, t0) -> FrontendResult | None:
        c = self.config
        p0 = self._prev_uv.astype(np.float32).reshape(-1, 1, 2)
        lk = dict(winSize=(c.lk_window, c.lk_window), maxLevel=c.lk_levels,
                  criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self._prev_image, img, p0, None, **lk)
        if p1 is None:
            return None
        pb, stb, _ = cv2.calcOpticalFlowPyrLK(img, self._prev_image, p1, None, **lk)
        p1 = p1.reshape(-1, 2).astype(np.float64)
        fb = np.hypot(*(pb.reshape(-1, 2) - p0.reshape(-1, 2)).T)
        ok = (st.ravel() == 1) & (stb.ravel() == 1) & (fb < c.lk_max_fb_error)
        ok &= self.camera.usable(p1)
        if np.count_nonzero(ok) < max(c.lk_min_tracked, c.min_matches):
            return None
        uv, ids = p1[ok], self._prev_ids[ok]
        t1 = self._timer()
        frame = BearingFrame.create(ids, self.camera.bearings(uv), stamp=stamp, seq=seq)
        self._prev_image, self._prev_uv, self._prev_ids = img, uv, ids
        self._since_detect += 1
        return FrontendResult(frame, "ok", tracked=True,
                              counts={"tracked": int(ids.size), "accepted": int(ids.size)},
                              timings_ms={"track": (t1 - t0) * 1e3})

    # ------------------------------------------------------------------ teaching
    def teach(self, images, *, min_fraction: float = 0.6, max_jitter_px: float = 1.0,
              created: str = "") -> TargetView:
        """Build a target view from several frames taken at the target pose.

        Features of the frame with the most detections are kept if they are matched
        (ratio + mutual) in at least `min_fraction` of the other frames with a position
        standard deviation <= `max_jitter_px`; their position is the per-axis median over
        the frames. Raises `BadImageError` (first bad frame) or `VisionError` (too few
        stable features)."""
        if not 0.0 <= min_fraction <= 1.0 or not max_jitter_px > 0:
            raise ValueError("min_fraction must be in [0, 1] and max_jitter_px > 0")
        imgs = [self.check_image(im) for im in images]
        if not imgs:
            raise VisionError("teaching needs at least one frame")
        sets = [self.extract(im) for im in imgs]
        ref = int(np.argmax([len(s) for s in sets]))
        base = sets[ref]
        if len(base) < self.config.min_features:
            raise VisionError(f"only {len(base)} features in the best teaching frame "
                              f"(< {self.config.min_features})")
        n, others = len(base), [s for i, s in enumerate(sets) if i != ref]
        pos = np.full((len(others) + 1, n, 2), np.nan)
        pos[0] = base.uv
        for k, s in enumerate(others, start=1):
            qi, ti = self.match(base.descriptors, s.descriptors)
            pos[k, qi] = s.uv[ti]
        seen = np.isfinite(pos[:, :, 0])
        frac = (seen[1:].sum(axis=0) / len(others)) if others else np.ones(n)
        with np.errstate(invalid="ignore"):
            med = np.nanmedian(pos, axis=0)
            jitter = np.sqrt(np.nanmean(np.sum((pos - med) ** 2, axis=2), axis=0))
        keep = (frac >= min_fraction) & (jitter <= max_jitter_px)
        idx = np.flatnonzero(keep)
        if idx.size < self.config.min_features:
            raise VisionError(f"only {idx.size} features are stable over {len(imgs)} frames "
                              f"(< {self.config.min_features}); check the camera and the "
                              f"scene")
        kept = base.subset(idx)
        uv = med[idx]
        return TargetView(
            uv=uv, size=kept.size, angle=kept.angle, response=kept.response,
            octave=kept.octave, descriptors=kept.descriptors,
            bearings=self.camera.bearings(uv), image=imgs[ref],
            calibration=self.camera.calibration(), detector=self.config.detector,
            frames=len(imgs), created=created,
            stability={"detected": n, "kept": int(idx.size),
                       "median_jitter_px": float(np.median(jitter[idx])),
                       "min_fraction": float(min_fraction),
                       "max_jitter_px": float(max_jitter_px)})


def ring_stats(img: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Grey mean and standard deviation of a uint8 image inside a uint8 mask."""
    m, sd = cv2.meanStdDev(img, mask=mask)
    return float(m[0][0]), float(sd[0][0])


def _circular_median(angles: np.ndarray) -> float:
    """A robust central angle (rad): the median of the angles unwrapped about their
    circular mean."""
    a = np.asarray(angles, dtype=float)
    m = math.atan2(float(np.sin(a).mean()), float(np.cos(a).mean()))
    d = np.mod(a - m + math.pi, 2 * math.pi) - math.pi
    return m + float(np.median(d))


def _empty_features(detector: str) -> FeatureSet:
    d = np.zeros((0, 32), np.uint8) if binary_descriptors(detector) else np.zeros((0, 128),
                                                                                  np.float32)
    z = np.zeros(0, np.float32)
    return FeatureSet(np.zeros((0, 2)), d, np.zeros(0, np.int32), z, z, z)


class VisionBearingSource(BearingSource):
    """A `BearingSource` made of a frame grabber (camera, video, rendered) and a front end.

    poll() returns the bearing frame of the newest image (None when there is no new
    image). Unusable images give EMPTY frames; a failed grabber (DriverError) gives None.
    `status` / `reason` always say what the last poll saw, `last_result` holds the
    front end's full result; `initial_frame` is view 1 of the current run."""

    def __init__(self, grabber: FrameGrabber, frontend: Frontend):
        self.grabber = grabber
        self.frontend = frontend
        self._status = "waiting"
        self._reason = "no image yet"
        self.last_result: FrontendResult | None = None
        self.status_counts: dict[str, int] = {}

    @property
    def status(self) -> str:
        """What the last poll saw: "waiting" (no image yet), "camera_error", a
        `FrontendResult.status` ("ok", "black_image", ...)."""
        return self._status

    @property
    def reason(self) -> str:
        """Human-readable account of `status` ("" when ok)."""
        return self._reason

    @property
    def target_frame(self) -> BearingFrame:
        return self.frontend.target_frame

    @property
    def initial_frame(self) -> BearingFrame | None:
        return self.frontend.initial_frame

    def reset(self) -> None:
        """Start a new run: the next usable image becomes the initial view."""
        self.frontend.reset()

    def _set(self, status: str, reason: str) -> None:
        """Record what this poll saw; log every change of status (warning for a bad one,
        with the reason, so that a hold caused by the camera says why)."""
        self.status_counts[status] = self.status_counts.get(status, 0) + 1
        if status != self._status:
            if status == "ok":
                log.info("camera: images usable (was %s)", self._status)
            else:
                log.warning("camera: %s: %s", status, reason)
        self._status, self._reason = status, reason

    def poll(self) -> BearingFrame | None:
        try:
            captured = self.grabber.grab()
        except DriverError as exc:
            self._set("camera_error", str(exc))
            return None
        if captured is None:
            return None
        stamp = float(captured.stamp)
        if not math.isfinite(stamp):
            self._set("bad_image", "captured frame has no finite stamp")
            return None
        res = self.frontend.process(captured.image, stamp, int(captured.seq))
        self.last_result = res
        self._set(res.status, res.reason)
        return res.frame

    def close(self) -> None:
        self.grabber.close()
