"""Foreground silhouettes by background subtraction, and their distance fields.

The background of each view is either given (a clip or a frame of the empty
scene) or the per-pixel temporal median of frames sampled across the video.
A pixel is foreground when its colour differs from the background by more
than a robust multiple of the noise, in a colour model that tolerates
shadows (Horprasert et al.'s brightness / chromaticity split): a pixel that
is only *darker* by up to :data:`SHADOW_MIN_BRIGHTNESS` with the background's
chromaticity is a shadow, not foreground. Morphology then removes speckles,
closes pinholes and drops blobs too small to be a person.

Pure array functions (no video I/O): the CLI reads the frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from numba import njit

from .errors import InputError
from .robuststats import MAD_TO_SIGMA

#: Frames sampled across a video for the temporal-median background.
MEDIAN_SAMPLES = 25
#: Noise floor (grey levels, 0..255) so that clean synthetic frames keep a threshold.
MIN_NOISE = 1.0
#: For Gaussian noise of std s per channel, the median chromaticity distortion
#: (2 degrees of freedom, Rayleigh) is s * sqrt(2 ln 2).
RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))


@dataclass(frozen=True)
class SilhouetteOptions:
    """Tuning of :func:`foreground_mask` (defaults suit 8-bit video).

    Attributes:
        threshold: foreground when a distortion exceeds this many noise sigmas.
        min_difference: ... and at least this many grey levels (compression noise).
        shadow_min_brightness: darkening down to this brightness ratio with
            unchanged chromaticity counts as shadow (1.0 disables shadows).
        median_px: median filter (3 or 5; smaller = off) of the per-pixel score.
        edge_fraction: near the boundary a pixel's score must reach this fraction
            of the strongest score within 2 px (0 = off), see :func:`raw_foreground`.
        halo_luma: ... unless its brightness (luma) differs from the background's
            by ``min_difference`` or more (the halo is a copy of a neighbour's
            colour, its brightness the background's), see :func:`suppress_halo`.
        open_px: opening kernel (px at 240 lines; scaled with the image).
        close_px: closing kernel (px at 240 lines).
        min_blob_frac: blobs smaller than this fraction of the image are dropped.
        min_blob_rel: ... and blobs smaller than this fraction of the largest.
        hole_frac: holes smaller than this fraction of the image are filled.
        gain_tolerance: a frame whose overall colour gains differ from the
            background's by more than this fraction (a camera's automatic
            exposure, gain or white balance, a light turned up) is compared with
            the background times those gains, see :func:`global_gain` (``inf`` =
            off).
        shift_px: misregistration tolerance: a pixel is foreground only when it
            differs from the background at itself and at the 4 pixels this far
            to its left, right, top and bottom (the smallest of the 5 scores):
            on a background's sharp edges a compressed frame's ringing, a clip
            encoded apart from the video, or a camera's vibration put a
            background colour a pixel away from where the model has it
            (0 = off; the tracker uses :data:`INTER_FRAME_SHIFT_PX` on video
            with inter-frame coding).
    """

    threshold: float = 3.0
    min_difference: float = 12.0
    shadow_min_brightness: float = 0.55
    median_px: int = 3
    edge_fraction: float = 0.25
    halo_luma: bool = True
    open_px: int = 0
    close_px: int = 3
    min_blob_frac: float = 0.0008
    min_blob_rel: float = 0.02
    hole_frac: float = 0.0006
    gain_tolerance: float = 0.03
    shift_px: int = 0


#: :attr:`SilhouetteOptions.shift_px` of the tracker's masks of colour video with inter-frame coding
#: (:attr:`mvtrack.tracker.TrackOptions.inter_frame_video`). Measured (masks of harness recordings
#: with their clip backgrounds, 17 frames x 4 views each, against the true silhouettes; IoU with
#: 0 -> 1 px): H.264 spin at 120 fps 0.868 -> 0.901 (extra pixels 10.5 -> 5.4 % of the subject's:
#: the floor tiles' edges, whose ringing differs between the clip and the video), H.264 punch
#: 0.894 -> 0.901; FFV1 spin and punch 0.962 -> 0.961 and 0.966 -> 0.966 and MJPG punch 0.923 ->
#: 0.922, where tracking measured worse with it (docs/robustness.md, Session 12).
INTER_FRAME_SHIFT_PX = 1


#: The masks of ``mvtrack fit-init``: without :attr:`SilhouetteOptions.halo_luma`. Measured on the first
#: frames of 11 lossy recordings (the shipped sample, 7 harness and 3 seed-7 recordings, clip backgrounds,
#: from their guesses; the error of the joint points summed, mm): 220.7 without, 209.8 with it, better on
#: 7 of 11, but the shipped sample 9.9 -> 20.9 (a hand put elsewhere): which restart wins decides more
#: than the masks do (docs/robustness.md, Sessions 12 and 14).
FIT_INIT_OPTIONS = SilhouetteOptions(halo_luma=False)


#: Image height the kernel sizes in :class:`SilhouetteOptions` refer to.
REFERENCE_HEIGHT = 240


@dataclass(frozen=True)
class Background:
    """Background model of one view.

    Attributes:
        mean: (H, W, 3) float32 BGR background colour.
        sigma: (H, W) float32 per-pixel noise (grey levels), or None when the
            model came from a single frame (the noise is then estimated per image).
    """

    mean: np.ndarray
    sigma: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.mean.shape[:2]


def sample_indices(n_frames: int, n_samples: int = MEDIAN_SAMPLES) -> list[int]:
    """Up to ``n_samples`` frame indices spread evenly over ``[0, n_frames)``."""
    if n_frames <= 0:
        return []
    k = min(n_samples, n_frames)
    return sorted({int(round(x)) for x in np.linspace(0, n_frames - 1, k)})


@njit(cache=True, nogil=True)
def _median_mad_kernel(stack, med, mad):
    """Per pixel and channel the median of ``stack`` (n, H, W, C) float32 over its frames into ``med``
    (H, W, C), and per pixel the largest channel's median absolute deviation into ``mad`` (H, W):
    ``np.median(stack, axis=0)`` and ``np.median(|stack - med|, axis=0).max(axis=2)`` bit for bit
    (the middle element, or the float32 mean of the two middle ones), in less time (numpy's
    partition along the first axis strides through memory). The samples are sorted by insertion
    (n is small); the sorted deviations are the merge of the two sides of the median."""
    n, H, W, C = stack.shape
    buf = np.empty(n, np.float32)
    dev = np.empty(n, np.float32)
    two = np.float32(2.0)
    half = n // 2
    for v in range(H):
        for u in range(W):
            worst = np.float32(-np.inf)
            for c in range(C):
                for k in range(n):
                    x = stack[k, v, u, c]
                    j = k
                    while j > 0 and buf[j - 1] > x:
                        buf[j] = buf[j - 1]
                        j -= 1
                    buf[j] = x
                m = buf[half] if n % 2 == 1 else (buf[half - 1] + buf[half]) / two
                med[v, u, c] = m
                # deviations in ascending order: m - buf[lo], lo going down; buf[hi] - m, hi going up
                hi = 0
                while hi < n and buf[hi] < m:
                    hi += 1
                lo = hi - 1
                for k in range(half + 1):
                    if lo < 0 or (hi < n and buf[hi] - m <= m - buf[lo]):
                        dev[k] = buf[hi] - m
                        hi += 1
                    else:
                        dev[k] = m - buf[lo]
                        lo -= 1
                d = dev[half] if n % 2 == 1 else (dev[half - 1] + dev[half]) / two
                if d > worst:
                    worst = d
            mad[v, u] = worst


def background_from_frames(frames: Sequence[np.ndarray]) -> Background:
    """Per-pixel temporal median of ``frames`` (each (H, W, 3) uint8) of one view.

    With several frames the per-pixel noise is their median absolute
    deviation (a moving subject does not inflate it where it passes rarely).
    """
    if len(frames) == 0:
        raise InputError("background: no frames")
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise InputError(f"background: frames of different sizes {sorted(shapes)}")
    stack = np.stack([np.asarray(f, np.float32) for f in frames])
    if stack.ndim != 4 or stack.shape[-1] != 3:
        raise InputError(f"background: expected (H, W, 3) colour frames, got {stack.shape[1:]}")
    if len(frames) < 3:
        return Background(np.median(stack, axis=0).astype(np.float32), None)
    med = np.empty(stack.shape[1:], np.float32)
    mad = np.empty(stack.shape[1:3], np.float32)
    _median_mad_kernel(stack, med, mad)
    return Background(med, (MAD_TO_SIGMA * mad).astype(np.float32))


def colour_distortion(frame: np.ndarray, bg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Brightness ratio and chromaticity distortion of ``frame`` against ``bg``.

    Args:
        frame, bg: (H, W, 3) colour images (any numeric type).

    Returns:
        alpha: (H, W) ratio ``<I, B> / <B, B>`` (1 = same brightness).
        cd: (H, W) ``|I - alpha B|`` in grey levels (0 = same chromaticity).
    """
    I = np.asarray(frame, np.float32)
    B = np.asarray(bg, np.float32)
    bb = np.einsum("hwc,hwc->hw", B, B) + 1.0
    alpha = np.einsum("hwc,hwc->hw", I, B) / bb
    cd = np.linalg.norm(I - alpha[..., None] * B, axis=2)
    return alpha, cd


#: :func:`global_gain` samples every GAIN_STEP-th pixel in each direction (1200 of a 320x240 view:
#: about 0.1 ms), background pixels whose every channel is at least GAIN_MIN_LEVEL (grey levels: a
#: dark pixel's ratio is noise).
GAIN_STEP = 8
GAIN_MIN_LEVEL = 15.0


def global_gain(frame: np.ndarray, bg: np.ndarray, tolerance: float = SilhouetteOptions.gain_tolerance
                ) -> np.ndarray | None:
    """The frame's overall colour gains relative to the background: per channel the median ratio
    ``I_c / B_c`` over a pixel grid (the subject covers far less than half a view; equal gains are
    an exposure change, unequal ones a white balance's), or None when every gain is within
    ``tolerance`` of 1 (sensor noise and compression move them by well under 0.01).

    Args:
        frame, bg: (H, W, 3) colour images.

    Returns:
        (3,) float32 gains, or None.
    """
    if not np.isfinite(tolerance):
        return None
    I = np.asarray(frame[::GAIN_STEP, ::GAIN_STEP], np.float32).reshape(-1, 3)
    B = np.asarray(bg[::GAIN_STEP, ::GAIN_STEP], np.float32).reshape(-1, 3)
    ok = np.all(B >= GAIN_MIN_LEVEL, axis=1)
    if not ok.any():
        return None
    g = np.median(I[ok] / B[ok], axis=0).astype(np.float32)
    return g if np.all(g > 0) and float(np.abs(g - 1.0).max()) > tolerance else None


def _colour_score(alpha: np.ndarray, cd: np.ndarray, mean: np.ndarray, shadow_min: float) -> np.ndarray:
    """(H, W) float32 distortion in grey levels (before the threshold): the largest of the
    chromaticity distortion ``cd``, the brightening, and below ``shadow_min`` the darkening."""
    bnorm = np.linalg.norm(np.asarray(mean, np.float32), axis=2)
    dbright = (alpha - 1.0) * bnorm  # grey levels along the background colour
    score = np.maximum(cd, dbright)
    dark = np.where(alpha < shadow_min, -dbright, 0.0)
    return np.maximum(score, dark).astype(np.float32)


def gained_mean(frame: np.ndarray, background: Background,
                options: SilhouetteOptions = SilhouetteOptions()) -> np.ndarray:
    """(H, W, 3) the background's colour as the frame sees it: times the frame's :func:`global_gain`
    when there is one."""
    gains = global_gain(frame, background.mean, options.gain_tolerance)
    return background.mean if gains is None else np.asarray(background.mean, np.float32) * gains


def distortion_score(frame: np.ndarray, background: Background,
                     options: SilhouetteOptions = SilhouetteOptions()) -> np.ndarray:
    """Per-pixel foreground score: (H, W) float32, > 1 means foreground.

    The largest of the chromaticity distortion, the brightening, and (below
    the shadow brightness) the darkening, each divided by its threshold (the
    smallest of that against the background at the pixel and at its 4
    neighbours ``shift_px`` away, see :class:`SilhouetteOptions`); then a 3x3
    median, which removes isolated noise without moving boundaries.
    The background is taken times the frame's :func:`global_gain` (when there is one).
    """
    return _score_and_mean(frame, background, options)[0]


def _score_and_mean(frame: np.ndarray, background: Background, options: SilhouetteOptions
                    ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`distortion_score` and the background colour it compared with (:func:`gained_mean`)."""
    if frame.shape[:2] != background.shape:
        raise InputError(f"background is {background.shape[1]}x{background.shape[0]}, "
                         f"the frame {frame.shape[1]}x{frame.shape[0]}")
    mean = gained_mean(frame, background, options)
    alpha, cd = colour_distortion(frame, mean)
    if background.sigma is None:
        sigma = max(MIN_NOISE, float(np.median(cd)) / RAYLEIGH_MEDIAN)
    else:
        # the frame's noise and the (median) background's
        sigma = np.maximum(background.sigma, MIN_NOISE)
    thr = np.maximum(options.threshold * sigma, options.min_difference).astype(np.float32)
    score = _colour_score(alpha, cd, mean, options.shadow_min_brightness)
    d = int(options.shift_px)
    if d > 0:
        H, W = score.shape
        pad = np.pad(np.asarray(mean, np.float32), ((d, d), (d, d), (0, 0)), mode="edge")
        for dy, dx in ((0, -d), (0, d), (-d, 0), (d, 0)):
            shifted = pad[d + dy:d + dy + H, d + dx:d + dx + W]
            a_s, cd_s = colour_distortion(frame, shifted)
            score = np.minimum(score, _colour_score(a_s, cd_s, shifted, options.shadow_min_brightness))
    score = (score / thr).astype(np.float32)
    if options.median_px >= 3:
        score = cv2.medianBlur(score, 3 if options.median_px < 5 else 5)
    return score, mean


def raw_foreground(frame: np.ndarray, background: Background,
                   options: SilhouetteOptions = SilhouetteOptions()) -> np.ndarray:
    """Per-pixel foreground decision before morphology: (H, W) bool.

    Pixels within two of the boundary must also reach ``edge_fraction`` of the
    strongest score around them (5x5), or differ from the background in
    brightness (``halo_luma``): the halo that lossy video (ringing,
    subsampled chroma) and blur leave next to a contrasty subject is a weak
    copy of its neighbour's difference, not foreground of its own.
    """
    score, mean = _score_and_mean(frame, background, options)
    return suppress_halo(score, options, frame, mean)


#: Luma weights of B, G, R (ITU-R BT.601, as OpenCV's grey): the brightness :func:`suppress_halo`
#: compares.
LUMA_BGR = np.array([0.114, 0.587, 0.299], np.float32)


def suppress_halo(score: np.ndarray, options: SilhouetteOptions = SilhouetteOptions(),
                  frame: np.ndarray | None = None, mean: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 score (> 1 foreground) -> (H, W) bool decision, the pixels within two of its
    boundary below ``options.edge_fraction`` of the strongest score around them (5x5) dropped --
    given the (H, W, 3) colour ``frame`` and the background colour ``mean`` it was scored against
    (``options.halo_luma``), only those whose luma is within ``options.min_difference`` of the
    background's.

    Lossy video codes colour at half the resolution of brightness (4:2:0 chroma) and rings around
    sharp colour steps, so the halo beside a subject carries its colour but the background's
    brightness. A weak pixel of a limb whose colour is close to the background's (green trousers
    on a green floor) next to a contrasty part is no such halo: it differs in brightness.
    Measured on the dropped pixels of the harness's lossy recordings (clip backgrounds, true
    silhouettes): the halo's luma difference has a median of 6-8 grey levels, 75-91 % of it
    under 12; the subject's pixels dropped with it 33-44, 7-13 % under 12. Masks against the true
    silhouettes (IoU, 17 frames x 4 views, ``scripts/mask_iou.py``): H.264 punch 0.896 -> 0.923,
    spin 0.891 -> 0.914, MJPG punch 0.920 -> 0.948, and on a subject whose legs nearly match the
    floor (seed 7) H.264 0.786 -> 0.863, MJPG 0.849 -> 0.923 (docs/robustness.md, Session 14)."""
    fg = score > 1.0
    if options.edge_fraction > 0 and fg.any():
        k = np.ones((5, 5), np.uint8)
        band = fg & (cv2.erode(fg.astype(np.uint8), k, borderType=cv2.BORDER_REPLICATE) == 0)
        local_max = cv2.dilate(score, k)
        weak = band & (score < options.edge_fraction * local_max)
        if options.halo_luma and frame is not None and mean is not None and frame.ndim == 3:
            idx = np.flatnonzero(weak)   # (np.nonzero of a 2-D mask takes ten times as long)
            v, u = np.divmod(idx, weak.shape[1])
            dy = np.abs(frame[v, u].astype(np.float32) @ LUMA_BGR - np.asarray(mean, np.float32)[v, u] @ LUMA_BGR)
            bright = dy >= options.min_difference
            weak[v[bright], u[bright]] = False
        fg &= ~weak
    return fg


def disc(radius: float) -> np.ndarray:
    """(2r+1, 2r+1) uint8 elliptic structuring element of radius ``r = max(1, round(radius))`` px."""
    r = max(1, int(round(radius)))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _kernel(px: int, height: int) -> np.ndarray | None:
    k = int(round(px * height / REFERENCE_HEIGHT))
    if k < 2:
        return None
    k |= 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


#: A blob that the size rules (min_blob_frac) drop is kept when it lies within this distance (px at 240
#: lines) of a blob they keep, and is at least BLOB_NEAR_MIN_REL of the largest: a foot or hand that the
#: decision cut off from its limb by a row is part of the subject (measured: a small subject in MJPG
#: 320x240 views, 1037 model pixels, lost a 47-pixel foot, 6 % of its largest blob, one row below its
#: shin to the 61-pixel minimum; tracked from the true pose: 21.5 mm, 22 of 60 frames degraded, against
#: 11.5 mm, all ok, with such blobs kept). The 28 harness runs (default body): 302.5 -> 306.5 mm, 20
#: runs unchanged, the cartwheel with the clip 6.4 -> 5.8, seven others 0.1-1.7 mm worse. With
#: min_blob_rel (2 %) instead of 4 %, compression blobs beside the default body's silhouettes came back
#: too: 302.5 -> 351.0 mm.
BLOB_NEAR_PX = 3
BLOB_NEAR_MIN_REL = 0.04


def keep_blobs(m: np.ndarray, options: SilhouetteOptions, H: int, W: int) -> np.ndarray:
    """(h, w) uint8 0/1 mask -> the same with the blobs the size rules drop removed (see
    :data:`BLOB_NEAR_PX`); ``H``, ``W``: the whole image's size, which the rules refer to (``m`` may
    be a crop of it)."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return m
    areas = stats[1:, cv2.CC_STAT_AREA]
    rel = options.min_blob_rel * areas.max()
    big = areas >= max(options.min_blob_frac * H * W, rel)
    keep = np.concatenate([[False], big])
    small = ~big & (areas >= max(rel, BLOB_NEAR_MIN_REL * areas.max()))
    if small.any() and big.any():
        r = max(1, int(round(BLOB_NEAR_PX * H / REFERENCE_HEIGHT)))
        near = cv2.dilate(keep[lab].astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))
        touched = np.zeros(n, bool)
        touched[np.unique(lab[near > 0])] = True
        keep |= np.concatenate([[False], small]) & touched
    return keep[lab].astype(np.uint8)


def clean_mask(mask: np.ndarray, options: SilhouetteOptions = SilhouetteOptions()) -> np.ndarray:
    """Morphology on a raw mask: open, close, drop small blobs, fill small holes."""
    m = np.asarray(mask, np.uint8)
    H, W = m.shape
    return clean_region(m, options, H, W).astype(bool)


def clean_region(m: np.ndarray, options: SilhouetteOptions, H: int, W: int) -> np.ndarray:
    """:func:`clean_mask`'s steps on ``m`` (h, w) uint8, a region of an (H, W) view (all of it, or the
    subject's box): kernel sizes and blob and hole areas are those of the view; a hole is a background
    component that does not touch the region's border. Returns (h, w) uint8."""
    ko = _kernel(options.open_px, H)
    if ko is not None:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, ko)
    kc = _kernel(options.close_px, H)
    if kc is not None:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kc)
    m = keep_blobs(m, options, H, W)
    # holes: background components that do not touch the border
    inv = (1 - m).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    if n > 1:
        x, y, w, h, area = (stats[:, i] for i in range(5))
        inner = (x > 0) & (y > 0) & (x + w < m.shape[1]) & (y + h < m.shape[0])
        small = inner & (area < options.hole_frac * H * W)
        small[0] = False
        m = m | small[lab].astype(np.uint8)
    return m


def foreground_mask(frame: np.ndarray, background: Background,
                    options: SilhouetteOptions = SilhouetteOptions()) -> np.ndarray:
    """Foreground silhouette of one view: (H, W) bool."""
    return clean_mask(raw_foreground(frame, background, options), options)


def foreground_masks(views: Sequence[np.ndarray], backgrounds: Sequence[Background],
                     options: SilhouetteOptions = SilhouetteOptions()) -> list[np.ndarray]:
    """:func:`foreground_mask` of every view (backgrounds in the same order)."""
    if len(views) != len(backgrounds):
        raise InputError(f"{len(views)} views but {len(backgrounds)} backgrounds")
    return [foreground_mask(v, b, options) for v, b in zip(views, backgrounds)]


# ---------------------------------------------------------------------------
# distance fields


def euclidean_distance(src: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance (px) of every pixel to the nearest zero pixel: (H, W) uint8 ->
    (H, W) float32 (``cv2.distanceTransform``, ``DIST_L2``, ``DIST_MASK_PRECISE``).

    OpenCV's Intel IPP path of this transform (``ippiTrueDistanceTransform``) reads scratch memory
    it has not initialised and returns results that differ in the last bits from one call to the
    next on the same image (opencv/opencv#24082); through the re-fits that made two tracking runs
    of the same inputs part ways after some hundred frames. IPP is turned off for this call only
    (OpenCV keeps the setting per thread) and restored after.
    """
    prev = cv2.ipp.useIPP()
    cv2.ipp.setUseIPP(False)
    try:
        return cv2.distanceTransform(np.ascontiguousarray(src, np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    finally:
        cv2.ipp.setUseIPP(prev)


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """Signed distance (px) to the boundary of ``mask``: (H, W) bool -> (H, W) float32.

    Negative inside, positive outside; the boundary lies half-way between a
    mask pixel and its outside neighbour, so the pixels next to it read -0.5
    (inside) and +0.5 (outside). An empty mask reads +inf-like large values
    (the image diagonal); a full one the negative of it.
    """
    m = np.asarray(mask, bool)
    H, W = m.shape
    big = float(np.hypot(H, W))
    if not m.any():
        return np.full((H, W), big, np.float32)
    if m.all():
        return np.full((H, W), -big, np.float32)
    m8 = m.astype(np.uint8)
    d_out = euclidean_distance(1 - m8)
    d_in = euclidean_distance(m8)
    return np.where(m, 0.5 - d_in, d_out - 0.5).astype(np.float32)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks (1.0 when both are empty)."""
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    union = np.count_nonzero(a | b)
    if union == 0:
        return 1.0
    return float(np.count_nonzero(a & b) / union)
