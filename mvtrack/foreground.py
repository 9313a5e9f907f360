"""The tracker's foreground masks: the per-view background models and their decision, fast.

:class:`ForegroundModel` precomputes a view's background model (its mean, the
threshold from its noise) so that :meth:`ForegroundModel.mask` takes the decision
of :func:`mvtrack.silhouette.foreground_mask` with the colour model's score in
numba (:func:`_score_kernel`; :func:`chroma_distortion` the noise level of a
single-frame background) and the clean-up done in the box around the subject
(:func:`clean_roi`). :func:`foreground_models` makes them for the tracker's
undistorted views; :func:`backgrounds_from_video` makes the background models
themselves, a temporal median of frames sampled across a video. The masks feed
the silhouette term (:mod:`mvtrack.silterms`, :mod:`mvtrack.anchors`) and the
key frames (:mod:`mvtrack.keyframes`). Pure computation on arrays.
"""

from __future__ import annotations

import os
from dataclasses import replace
from typing import Sequence

import cv2
import numpy as np
from numba import njit

from .silhouette import Background, SilhouetteOptions, disc

# ---- tuning constants ---------------------------------------------------------
#: Frames sampled for a temporal-median background (:func:`backgrounds_from_video`).
BACKGROUND_SAMPLES = 15
#: Captures decoding the samples at once (each a run of consecutive samples, in its own thread): the
#: start-up of ``mvtrack track`` waits for the background while the other core is mostly idle.
BACKGROUND_DECODERS = min(2, os.cpu_count() or 1)

#: The shadow bound measured per view (:func:`measured_shadow_bound`; ``mvtrack track`` at the run's
#: first frame and its given pose, :meth:`mvtrack.keyframes.KeyFrames.find_holes`; ``mvtrack fit-init``
#: at its fitted pose): a lamp's hard shadow is darker than
#: :attr:`mvtrack.silhouette.SilhouetteOptions.shadow_min_brightness` (0.55) of the floor, so it reads as
#: foreground with any background, the clip's too. Away from the subject (the model grown by
#: :data:`SHADOW_BOUND_MODEL_PX`, px at 240 rows), the foreground pixels that a bound of
#: :data:`SHADOW_BOUND_FLOOR` would call shadow are the subject's cast shadow; when they are at least
#: :data:`SHADOW_BOUND_MIN_FRAC` of the subject's pixels, the view's bound becomes their
#: :data:`SHADOW_BOUND_QUANTILE` quantile of brightness ratio less :data:`SHADOW_BOUND_MARGIN` (never above
#: the default, never below the floor). Without such a shadow nothing changes (a lower bound for every
#: view costs dark parts of the subject: 0.35 measured 13.60 -> 19.16 mm on the 78 harness runs without
#: shadows, docs/robustness.md, Session 20).
SHADOW_BOUND_ADAPT = True
SHADOW_BOUND_MODEL_PX = 6
SHADOW_BOUND_FLOOR = 0.25
SHADOW_BOUND_MIN_FRAC = 0.02
SHADOW_BOUND_QUANTILE = 0.02
SHADOW_BOUND_MARGIN = 0.05

# ---------------------------------------------------------------------------
# foreground silhouettes, fast


@njit(cache=True, fastmath=True, nogil=True, inline="always")
def _pixel_score(i0, i1, i2, mean, bb, bnorm, v, u, shadow_min):
    """Distortion (grey levels) of the colour (i0, i1, i2) against the background at (v, u)."""
    b0 = mean[v, u, 0]
    b1 = mean[v, u, 1]
    b2 = mean[v, u, 2]
    alpha = (i0 * b0 + i1 * b1 + i2 * b2) / bb[v, u]
    d0 = i0 - alpha * b0
    d1 = i1 - alpha * b1
    d2 = i2 - alpha * b2
    cd = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    db = (alpha - 1.0) * bnorm[v, u]
    s = cd if cd > db else db
    if alpha < shadow_min and -db > s:
        s = -db
    return s


@njit(cache=True, fastmath=True, nogil=True)
def _score_kernel(view, mean, bb, bnorm, thr, shadow_min, shift, out):
    """Foreground score per pixel, > 1 is foreground (the colour model of
    :func:`mvtrack.silhouette.distortion_score` before its median; with ``shift`` > 0 the smallest
    score against the background at the pixel and its 4 neighbours ``shift`` away, clamped at the
    border, computed only where the pixel's own score is foreground)."""
    H, W = out.shape
    for v in range(H):
        for u in range(W):
            i0 = np.float32(view[v, u, 0])
            i1 = np.float32(view[v, u, 1])
            i2 = np.float32(view[v, u, 2])
            s = _pixel_score(i0, i1, i2, mean, bb, bnorm, v, u, shadow_min)
            t = thr[v, u]
            if shift > 0 and s > t:
                for k in range(4):
                    vv = v + (shift if k == 0 else (-shift if k == 1 else 0))
                    uu = u + (shift if k == 2 else (-shift if k == 3 else 0))
                    vv = min(max(vv, 0), H - 1)
                    uu = min(max(uu, 0), W - 1)
                    s2 = _pixel_score(i0, i1, i2, mean, bb, bnorm, vv, uu, shadow_min)
                    if s2 < s:
                        s = s2
                    if s <= t:
                        break
            out[v, u] = s / t


@njit(cache=True, nogil=True)
def _chroma_kernel(view, mean, out):
    """Chromaticity distortion per pixel, ``cd`` of :func:`mvtrack.silhouette.colour_distortion`
    bit for bit (float32, its operations in its order; no ``fastmath``): the noise level of a
    single-frame background is the median of it, and a threshold that moves by one bit moves pixels.
    (The pixel loop of :func:`_score_kernel`, kept apart: that one is compiled with ``fastmath``, and
    sharing a helper would change the bits of one or the other.)"""
    H, W = out.shape
    one = np.float32(1.0)
    for v in range(H):
        for u in range(W):
            i0 = np.float32(view[v, u, 0])
            i1 = np.float32(view[v, u, 1])
            i2 = np.float32(view[v, u, 2])
            b0 = mean[v, u, 0]
            b1 = mean[v, u, 1]
            b2 = mean[v, u, 2]
            alpha = (i0 * b0 + i1 * b1 + i2 * b2) / (b0 * b0 + b1 * b1 + b2 * b2 + one)
            d0 = i0 - alpha * b0
            d1 = i1 - alpha * b1
            d2 = i2 - alpha * b2
            out[v, u] = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


def chroma_distortion(view: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """(H, W) float32 chromaticity distortion of ``view`` (H, W, 3) against ``mean`` (H, W, 3)
    float32: ``colour_distortion(view, mean)[1]``, in numba (a tenth of the time)."""
    out = np.empty(view.shape[:2], np.float32)
    _chroma_kernel(np.ascontiguousarray(view), np.ascontiguousarray(mean, np.float32), out)
    return out


class ForegroundModel:
    """Per-view background model, precomputed for :meth:`mask` (thread-safe, read-only).

    The decision equals :func:`mvtrack.silhouette.foreground_mask` (same colour
    model, threshold, median, halo suppression and morphology; the score in numba).
    """

    def __init__(self, background: Background, options: SilhouetteOptions = SilhouetteOptions()):
        self.options = options
        B = np.ascontiguousarray(background.mean, np.float32)
        self.mean = B
        self.bb = (np.einsum("hwc,hwc->hw", B, B) + 1.0).astype(np.float32)
        self.bnorm = np.linalg.norm(B, axis=2).astype(np.float32)
        self.sigma = None if background.sigma is None else np.maximum(background.sigma, 1.0).astype(np.float32)
        self.thr = self._thresholds(options)
        self.shape = B.shape[:2]

    def _thresholds(self, options: SilhouetteOptions) -> np.ndarray | None:
        """(H, W) float32 per-pixel difference thresholds of ``options`` (None without a noise model)."""
        if self.sigma is None:
            return None
        return np.maximum(options.threshold * self.sigma, options.min_difference).astype(np.float32)

    def with_options(self, options: SilhouetteOptions) -> "ForegroundModel":
        """The same background model deciding with other ``options`` (its arrays shared, the threshold
        recomputed)."""
        out = object.__new__(ForegroundModel)
        out.__dict__.update(self.__dict__)
        out.options = options
        out.thr = self._thresholds(options)
        return out

    def raw(self, view: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 BGR -> (H, W) uint8 0/1 decision before morphology (that of
        :func:`mvtrack.silhouette.raw_foreground`: the score's 3x3 median, the halo next to the
        boundary dropped)."""
        from .silhouette import RAYLEIGH_MEDIAN, global_gain, suppress_halo

        opt = self.options
        mean, bb, bnorm = self.mean, self.bb, self.bnorm
        gains = global_gain(view, self.mean, opt.gain_tolerance)
        if gains is not None:   # the background times the frame's colour gains (exposure, white balance)
            mean = np.ascontiguousarray(self.mean * gains)
            bb = (np.einsum("hwc,hwc->hw", mean, mean) + 1.0).astype(np.float32)
            bnorm = np.linalg.norm(mean, axis=2).astype(np.float32)
        thr = self.thr
        if thr is None:  # a single-frame background: the noise from this image
            s = max(1.0, float(np.median(chroma_distortion(view, mean))) / RAYLEIGH_MEDIAN)
            thr = np.full(self.shape, max(opt.threshold * s, opt.min_difference), np.float32)
        score = np.empty(self.shape, np.float32)
        _score_kernel(np.ascontiguousarray(view), mean, bb, bnorm, thr,
                      np.float32(opt.shadow_min_brightness), int(opt.shift_px), score)
        if opt.median_px >= 3:
            score = cv2.medianBlur(score, 3 if opt.median_px < 5 else 5)
        return suppress_halo(score, opt, view, mean).view(np.uint8)

    def mask(self, view: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 BGR -> (H, W) bool foreground silhouette (cleaned in the subject's box)."""
        return clean_roi(self.raw(view), self.options)[0]


_POOL = np.ones((2, 2), np.uint8)


def _roi(raw: np.ndarray, options: SilhouetteOptions, margin: int):
    """Box (y0, y1, x0, x1) around the blobs of a raw decision that survive the blob filter
    (found on a 2x max-pooled copy), grown by ``margin``; None when there is none."""
    H, W = raw.shape
    small = np.ascontiguousarray(cv2.dilate(raw, _POOL)[1::2, 1::2])  # 2x2 max-pool
    n, _, stats, _ = cv2.connectedComponentsWithStats(small, connectivity=8)
    if n <= 1:
        return None
    areas = stats[1:, cv2.CC_STAT_AREA] * 4.0
    keep = areas >= max(options.min_blob_frac * H * W, options.min_blob_rel * areas.max())
    st = stats[1:][keep]
    if len(st) == 0:   # only blobs too small to be a person
        return None
    x0 = 2 * int(st[:, cv2.CC_STAT_LEFT].min()) - margin
    y0 = 2 * int(st[:, cv2.CC_STAT_TOP].min()) - margin
    x1 = 2 * int((st[:, cv2.CC_STAT_LEFT] + st[:, cv2.CC_STAT_WIDTH]).max()) + margin
    y1 = 2 * int((st[:, cv2.CC_STAT_TOP] + st[:, cv2.CC_STAT_HEIGHT]).max()) + margin
    return max(y0, 0), min(y1, H), max(x0, 0), min(x1, W)


def clean_roi(raw: np.ndarray, options: SilhouetteOptions = SilhouetteOptions(), margin: int = 0):
    """:func:`mvtrack.silhouette.clean_mask` of a raw decision, done in the box around the subject.

    Kernel sizes and blob areas are those of the whole image. Returns (mask (H, W) bool,
    box (y0, y1, x0, x1) grown by ``margin`` or None when nothing is foreground).
    """
    from .silhouette import clean_region

    H, W = raw.shape
    pad = 8
    box = _roi(raw, options, max(margin, pad))
    out = np.zeros((H, W), bool)
    if box is None:
        return out, None
    y0, y1, x0, x1 = box
    m = clean_region(np.ascontiguousarray(raw[y0:y1, x0:x1], np.uint8), options, H, W)
    out[y0:y1, x0:x1] = m > 0
    return out, box


# ---------------------------------------------------------------------------
# background models for the tracker


def foreground_models(backgrounds: Sequence[Background], undistorters=None,
                      options: SilhouetteOptions | Sequence[SilhouetteOptions] = SilhouetteOptions()
                      ) -> list[ForegroundModel]:
    """Per view :class:`ForegroundModel` of backgrounds as recorded (undistorted like the tracker's views);
    ``options``: one for all views, or one per view."""
    per_view = list(options) if not isinstance(options, SilhouetteOptions) else [options] * len(backgrounds)
    if len(per_view) != len(backgrounds):
        raise ValueError(f"options: expected one per view ({len(backgrounds)}), got {len(per_view)}")
    out = []
    for i, bg in enumerate(backgrounds):
        if undistorters is not None and not undistorters[i].identity:
            und = undistorters[i]
            mean = und(np.ascontiguousarray(bg.mean, np.float32))
            sigma = None if bg.sigma is None else und(np.ascontiguousarray(bg.sigma, np.float32))
            bg = Background(mean, sigma)
        out.append(ForegroundModel(bg, per_view[i]))
    return out


def _read_split(rig, paths, indices, stop=None, parts: int | None = None) -> list:
    """:func:`mvtrack.video.read_frames_at` of ``indices`` split into ``parts`` runs of consecutive samples,
    each decoded on its own capture in its own thread (OpenCV decodes without the GIL): the same
    frames in the same order (each run starts with the seek that defines its first frame)."""
    from concurrent.futures import ThreadPoolExecutor

    from .video import read_frames_at

    indices = [int(i) for i in indices]
    parts = min(BACKGROUND_DECODERS if parts is None else parts, len(indices))
    if parts <= 1:
        return read_frames_at(rig, paths, indices, stop=stop)
    bounds = np.linspace(0, len(indices), parts + 1).round().astype(int)
    runs = [indices[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    with ThreadPoolExecutor(max_workers=len(runs), thread_name_prefix="mvtrack-bg") as pool:
        results = list(pool.map(lambda run: read_frames_at(rig, paths, run, stop=stop), runs))
    return [item for res in results for item in res]


def backgrounds_from_video(rig, paths, n_samples: int | None = None, max_scan: int = 300,
                           stop=None) -> list[Background]:
    """Per camera temporal-median background of frames sampled evenly across the video(s).

    Each sample is the frame a seek to it reads (:func:`mvtrack.video.read_frames_at`: samples
    close together are reached by decoding forward on one capture, which costs less than
    OpenCV's seeks; the video is not decoded twice; :data:`BACKGROUND_DECODERS` captures
    decode runs of the samples at once); a sample that cannot be read (a video that ends
    early) is skipped. The median needs the subject to move away from every pixel in most
    samples: for a subject that stays in one place, record and give a clip of the empty
    scene instead.

    Args:
        rig: the rig (camera order of the views).
        paths: the video file(s) (a background clip or the recording itself).
        n_samples: frames sampled (default :data:`BACKGROUND_SAMPLES`).
        max_scan: frames read when the length is unknown.
        stop: a :class:`threading.Event`; once set, the sampling ends and ``[]`` is returned
            (a background nobody waits for).

    Raises:
        VideoError: no frame could be read.
    """
    from .errors import VideoError
    from .silhouette import background_from_frames, sample_indices
    from .video import open_video, read_frames_at

    k = BACKGROUND_SAMPLES if n_samples is None else n_samples
    src = open_video(rig, paths)
    n = src.n_frames
    frames = []
    if n is None or n <= 2 * k:
        try:
            for i, views in enumerate(src):
                frames.append(views)
                if i + 1 >= (max_scan if n is None else n) or (stop is not None and stop.is_set()):
                    break
        except VideoError:
            pass
        src.close()
        frames = [frames[i] for i in sample_indices(len(frames), k)]
    else:
        src.close()
        frames = [views for _, views in _read_split(rig, paths, sample_indices(n, k), stop)]
    if stop is not None and stop.is_set():
        return []
    if not frames:
        raise VideoError(f"{paths[0]}: no frame to build the background from")
    return [background_from_frames([f[c] for f in frames]) for c in range(len(rig.cameras))]


def measured_shadow_bound(first: np.ndarray, fg, model: np.ndarray) -> tuple[float, int]:
    """The view's shadow bound from its cast shadow at the first frame (:data:`SHADOW_BOUND_ADAPT`).

    Args:
        first: (H, W, 3) float32 or uint8 the run's first frame (undistorted).
        fg: the view's :class:`~mvtrack.foreground.ForegroundModel`.
        model: (H, W) bool the model's pixels at the first frame's given pose.

    Returns:
        ``(bound, n)``: the brightness ratio down to which a darkening with the background's
        chromaticity is shadow (``fg.options.shadow_min_brightness`` when the view shows no cast shadow
        darker than it), and ``n`` the shadow pixels it was measured on (0 when none).
    """
    from .silhouette import colour_distortion

    bound = float(fg.options.shadow_min_brightness)
    n_model = int(np.count_nonzero(model))
    if n_model == 0 or bound <= SHADOW_BOUND_FLOOR:
        return bound, 0
    view = np.ascontiguousarray(np.clip(np.rint(first), 0, 255).astype(np.uint8)) \
        if first.dtype != np.uint8 else np.ascontiguousarray(first)
    low = fg.with_options(replace(fg.options, shadow_min_brightness=SHADOW_BOUND_FLOOR))
    away = ~cv2.dilate(model.astype(np.uint8), disc(SHADOW_BOUND_MODEL_PX * model.shape[0] / 240)).astype(bool)
    shadow = (fg.raw(view) > 0) & (low.raw(view) == 0) & away
    n = int(np.count_nonzero(shadow))
    if n < SHADOW_BOUND_MIN_FRAC * n_model:
        return bound, 0
    alpha, _ = colour_distortion(first, fg.mean)
    q = float(np.quantile(alpha[shadow], SHADOW_BOUND_QUANTILE))
    return max(SHADOW_BOUND_FLOOR, min(bound, q - SHADOW_BOUND_MARGIN)), n


def shadow_bounds(views: Sequence[np.ndarray], backgrounds: Sequence[Background], labels: Sequence[np.ndarray],
                  options: SilhouetteOptions = SilhouetteOptions()) -> list[tuple[float, int]]:
    """:func:`measured_shadow_bound` of every view: (H, W, 3) uint8 ``views``, their ``backgrounds`` and
    (H, W) region images ``labels`` of the model (0 off the body), masks decided with ``options``."""
    return [measured_shadow_bound(v, ForegroundModel(b, options), lab > 0)
            for v, b, lab in zip(views, backgrounds, labels)]

