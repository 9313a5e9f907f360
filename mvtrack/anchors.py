"""Absolute image terms of the tracker (issue 10): the increments anchored to the images.

The frame-to-frame flow equations (:mod:`mvtrack.equations`) compare frame
``t+1`` with frame ``t`` at the model points of the estimate of frame ``t``:
an error of that estimate is never seen again, so errors integrate. The terms
here compare the model with the images *absolutely*; they go into the same
stacked least-squares system of every Gauss-Newton iteration (the per-part
6x6 blocks of :class:`mvtrack.equations.NormalEquations`), so there is still
one solve per iteration:

(a) **silhouette**: each view's foreground silhouette (background subtraction
    against a per-view background model, :mod:`mvtrack.silhouette`) gives a
    signed distance field ``D`` (px, negative inside). The model's outline
    pixels (rendered at the frame's reference pose, back-projected with their
    depth to points fixed on their parts, like the flow points) should lie on
    the silhouette's boundary: residual ``r = D(u, v)`` at the point's current
    projection, row ``grad D . d(u,v)/d(pose)`` -- the flow row with the image
    gradient replaced by the distance field's gradient, so the same fused
    kernel accumulates it (:func:`mvtrack.equations.accumulate` with the
    stack ``(D, Dx, Dy)`` and reference 0). Weighted so that one outline point
    carries ``silhouette_weight`` times the information of an average flow
    point of the same iteration (contrast-free: a pixel of outline error
    counts like a pixel of flow misalignment), Huber-robust.
(b) **template**: each part's appearance registered at a key frame (the model
    points of every view with their grey level then) is compared with the
    current image at the points' current projections (analysis by synthesis
    with the key frame as the texture). Points are used in a view only where
    the render at the reference pose shows them (their part, at their depth).
    Re-registered at trusted key frames (:mod:`mvtrack.keyframes`).
(c) **edges** (off by default): the model's outline points (the same ones as
    (a)) against the edges of each view's image (Canny on the grey view): the
    residual is the unsigned distance (level px) from the point's projection to
    the nearest image edge, truncated at :data:`EDGE_CUT_PX` (no pull from
    farther), Huber with a small threshold (on a busy background the nearest
    edge is often not the body's: a far one must not pull). Needs no background
    model. Weighted so that an outline point on a unit slope of the field
    carries ``edge_weight`` times the information of an average flow point
    (most outline points lie where the truncated field is flat or at its
    floor; their mean information would inflate the weight).

Pure computation on arrays (numba kernels); the tracker owns the loop.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from numba import njit

from . import equations as eq
from .imageops import gradient_stack, half
from .silhouette import Background, SilhouetteOptions, euclidean_distance

log = logging.getLogger(__name__)

#: Huber threshold of the silhouette residual (level pixels): beyond it an outline point pulls
#: with constant force (a limb far outside the silhouette still pulls it back, boundedly).
SIL_HUBER_PX = 1.5
#: Gaussian blur (level-0 px) of the distance field: its gradient is continuous across pixel steps.
SIL_SMOOTH_SIGMA = 1.0
#: Taps of that blur.
SIL_SMOOTH_TAPS = 5
#: Outline points are the model's foreground pixels with a background neighbour, sampled every
#: ``2**level * SIL_STRIDE``-th pixel at each level.
SIL_STRIDE = 1
#: Band (level-0 px) around the subject's box in which the distance field is exact; beyond it it is
#: clamped (a model point that far from every silhouette pixel is left to the key-frame re-fit).
SIL_BAND_PX = 32
#: Signed distance (level-0 px) of an outline pixel's centre from the outline: the pixel is the
#: model's outermost one, whose centre lies on average half a pixel inside.
OUTLINE_INSET_PX = 0.5
#: Weight of a coverage pair (an uncovered foreground pixel pulling its nearest model pixel)
#: relative to an outline point.
COVERAGE_WEIGHT = 1.0
#: At most this many coverage pairs per view and level.
COVERAGE_CAP = 1500
#: Flow points on the background of the reference frame's silhouette (grown by FLOW_GATE_PX) are
#: left out of the flow equations (their reference is the static background, which pins a limb).
FLOW_GATE = True
FLOW_GATE_PX = 1
#: Outline points deeper than this (level px) inside the foreground do not pull (see
#: :func:`_outline_acc_kernel`); coverage pairs farther apart than COVERAGE_CUT_PX (level px) neither:
#: the silhouette term corrects a few pixels of each level (coarse to fine), the key-frame re-fit the rest.
SIL_INSIDE_CUT_PX = 6.0
COVERAGE_CUT_PX = 8.0
#: Frames sampled for a temporal-median background (:func:`backgrounds_from_video`).
BACKGROUND_SAMPLES = 15
#: Captures decoding the samples at once (each a run of consecutive samples, in its own thread): the
#: start-up of ``mvtrack track`` waits for the background while the other core is mostly idle.
BACKGROUND_DECODERS = min(2, os.cpu_count() or 1)
#: Renders kept by :class:`CachedRenderer`.
RENDER_CACHE = 2
#: The outline is re-extracted from a render at the current estimate at the start of the finest
#: this many levels (the coarser ones use the frame's render).
SIL_RERENDER_LEVELS = 1
#: Fallback information ratio (grey^2/px^2: a flow point's squared gradient) when a pass has no
#: flow points to compare with.
FALLBACK_INFO_RATIO = 100.0
#: A template point is seen in a view when the render at the reference pose shows its part at
#: its depth within this (m) (depth of a limb's surface: a few centimetres).
TEMPLATE_DEPTH_TOL = 0.03
#: Template points are sampled every ``2**level * TEMPLATE_STRIDE``-th render pixel.
TEMPLATE_STRIDE = 2
#: Static weight of template points on region boundaries (their grey level mixes surfaces).
TEMPLATE_BOUNDARY_WEIGHT = 0.3
#: MAD -> sigma; smallest robust scale of the template residual (grey levels).
MAD_TO_SIGMA = 1.4826
TEMPLATE_MIN_SIGMA = 3.0
#: Huber constant of the template residual in units of its robust scale.
TEMPLATE_ROBUST_K = 1.345
#: Canny hysteresis thresholds of the edge term (grey levels of the undistorted uint8 grey view;
#: cv2.Canny's 3x3 Sobel, L1 gradient magnitude).
EDGE_CANNY_LOW = 40.0
EDGE_CANNY_HIGH = 100.0
#: The edge-distance field is truncated here (level-0 px): a model outline point farther than this
#: from every image edge does not pull (the field is flat there).
EDGE_CUT_PX = 10.0
#: Huber threshold of the edge residual (level px): small, so a wrong nearest edge pulls boundedly.
EDGE_HUBER_PX = 1.0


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
        if self.sigma is not None:
            self.thr = np.maximum(options.threshold * self.sigma, options.min_difference).astype(np.float32)
        else:
            self.thr = None
        self.shape = B.shape[:2]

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
    from .silhouette import _kernel, keep_blobs

    H, W = raw.shape
    pad = 8
    box = _roi(raw, options, max(margin, pad))
    out = np.zeros((H, W), bool)
    if box is None:
        return out, None
    y0, y1, x0, x1 = box
    m = np.ascontiguousarray(raw[y0:y1, x0:x1], np.uint8)
    ko = _kernel(options.open_px, H)
    if ko is not None:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, ko)
    kc = _kernel(options.close_px, H)
    if kc is not None:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kc)
    m = keep_blobs(m, options, H, W)
    inv = (1 - m).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    if n > 1:
        bx, by, bw, bh, area = (stats[:, i] for i in range(5))
        inner = (bx > 0) & (by > 0) & (bx + bw < m.shape[1]) & (by + bh < m.shape[0])
        small = inner & (area < options.hole_frac * H * W)
        small[0] = False
        m = m | small[lab].astype(np.uint8)
    out[y0:y1, x0:x1] = m > 0
    return out, box


def signed_distance_fast(mask: np.ndarray) -> np.ndarray:
    """:func:`mvtrack.silhouette.signed_distance` with the 5x5 distance mask (max error ~2%)."""
    m8 = np.asarray(mask, np.uint8)
    H, W = m8.shape
    if not m8.any():
        return np.full((H, W), float(np.hypot(H, W)), np.float32)
    if m8.all():
        return np.full((H, W), -float(np.hypot(H, W)), np.float32)
    d_out = cv2.distanceTransform(1 - m8, cv2.DIST_L2, 5)
    d_in = cv2.distanceTransform(m8, cv2.DIST_L2, 5)
    return np.where(m8 > 0, 0.5 - d_in, d_out - 0.5).astype(np.float32)


@dataclass
class SilhouetteFrame:
    """One view of one frame: its foreground mask and the distance-field stacks per level.

    Attributes:
        mask: (H, W) bool foreground silhouette (level 0); None without a background model.
        stacks: per pyramid level (h, w, 3) float32 ``(D, Dx, Dy)``, ``D`` the signed
            distance (level px, negative inside) to the silhouette's boundary.
        edges: per pyramid level (h, w, 3) float32 ``(E, Ex, Ey)``, ``E`` the unsigned distance
            (level px) to the nearest image edge (:func:`edge_stacks`); None when the edge term is off.
    """

    mask: np.ndarray | None
    stacks: list
    edges: list | None = None
    #: (n, 3) float32 colours at the pixels of the view's first background hole
    #: (:meth:`mvtrack.holefill.HoleFiller.colours`), or None
    hole_colours: np.ndarray | None = None

    @property
    def dilated(self) -> np.ndarray:
        """The mask grown by :data:`FLOW_GATE_PX` (cached)."""
        d = getattr(self, "_dilated", None)
        if d is None:
            k = 2 * FLOW_GATE_PX + 1
            d = cv2.dilate(self.mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
            self._dilated = d
        return d


@njit(cache=True, nogil=True)
def _gate_kernel(uv_ref, weight, keep, s):
    """Zero the weight of each point whose level-0 pixel (level coordinates ``uv_ref`` (N, 2) scaled
    by ``s``, rounded, clamped to the image) is not in ``keep`` (H, W); returns how many."""
    H, W = keep.shape
    n = 0
    for i in range(uv_ref.shape[0]):
        u = min(max(np.int64(np.rint((uv_ref[i, 0] + 0.5) * s - 0.5)), 0), W - 1)
        v = min(max(np.int64(np.rint((uv_ref[i, 1] + 0.5) * s - 0.5)), 0), H - 1)
        if not keep[v, u]:
            weight[i] = 0.0
            n += 1
    return n


def silhouette_frame(mask: np.ndarray, levels: int, box=None) -> SilhouetteFrame:
    """The distance-field pyramid of a foreground mask (see :class:`SilhouetteFrame`).

    ``box``: (y0, y1, x0, x1) of the subject grown by :data:`SIL_BAND_PX` (from
    :func:`clean_roi`): the distance is exact inside it and clamped to the band outside
    (points farther than the band from the silhouette do not pull).
    """
    if levels == 0:
        return SilhouetteFrame(np.asarray(mask, bool), [])
    H, W = mask.shape
    if box is None:
        D = signed_distance_fast(mask)
    else:
        y0, y1, x0, x1 = box
        D = np.full((H, W), np.float32(SIL_BAND_PX))
        D[y0:y1, x0:x1] = np.minimum(signed_distance_fast(mask[y0:y1, x0:x1]), np.float32(SIL_BAND_PX))
    if SIL_SMOOTH_SIGMA > 0:
        D = cv2.GaussianBlur(D, (SIL_SMOOTH_TAPS, SIL_SMOOTH_TAPS), SIL_SMOOTH_SIGMA,
                             borderType=cv2.BORDER_REPLICATE)
    stacks = []
    for lev in range(levels):
        if lev > 0:
            D = half(D) * np.float32(0.5)   # level pixels are twice as wide
        stacks.append(gradient_stack(D))
    return SilhouetteFrame(np.asarray(mask, bool), stacks)


def edge_distance(grey: np.ndarray) -> np.ndarray:
    """Unsigned distance (level-0 px) of every pixel to the nearest Canny edge of a grey view,
    truncated at :data:`EDGE_CUT_PX` (not smoothed: :func:`edge_stacks` smooths it)."""
    g = np.asarray(grey)
    if g.dtype != np.uint8:
        g = np.clip(np.rint(g), 0, 255).astype(np.uint8)
    E = cv2.Canny(np.ascontiguousarray(g), EDGE_CANNY_LOW, EDGE_CANNY_HIGH)
    if not E.any():
        return np.full(g.shape, np.float32(EDGE_CUT_PX))
    D = euclidean_distance((E == 0).astype(np.uint8))
    return np.minimum(D, np.float32(EDGE_CUT_PX)).astype(np.float32)


def edge_stacks(grey: np.ndarray, levels: int) -> list:
    """The edge-distance pyramid of a grey view: per level (h, w, 3) float32 ``(E, Ex, Ey)``,
    ``E`` in level px (blurred and halved like :func:`silhouette_frame`'s field, 0 on the edges)."""
    D = edge_distance(grey)
    if SIL_SMOOTH_SIGMA > 0:
        # the minimum with the unsmoothed distance keeps the field 0 on the edges: a blurred V's
        # floor (~0.7 px) would ask Gauss-Newton for an unreachable 0 where its gradient vanishes
        D = np.minimum(cv2.GaussianBlur(D, (SIL_SMOOTH_TAPS, SIL_SMOOTH_TAPS), SIL_SMOOTH_SIGMA,
                                        borderType=cv2.BORDER_REPLICATE), D)
    out = []
    for lev in range(levels):
        if lev > 0:
            D = half(D) * np.float32(0.5)
        out.append(gradient_stack(D))
    return out


# ---------------------------------------------------------------------------
# model points: the outline, the visible template points


@njit(cache=True, fastmath=True, nogil=True)
def _outline_kernel(labels, depth, stride, fx, fy, cx, cy, T_part_cam, active, out_p, out_uv, part_start):
    """Model outline pixels (foreground with a background grid neighbour) -> points on their parts."""
    H, W = labels.shape
    P = T_part_cam.shape[0]
    off = stride // 2
    counts = np.zeros(P + 1, np.int64)
    for sweep in range(2):
        if sweep == 1:
            for j in range(P):
                counts[j + 1] += counts[j]
            for j in range(P + 1):
                part_start[j] = counts[j]
            fill = counts[:P].copy()
        for v in range(off, H, stride):
            for u in range(off, W, stride):
                lab = labels[v, u]
                if lab == 0 or lab > P:
                    continue
                j = lab - 1
                z = depth[v, u]
                if not active[j] or z <= 0.0:
                    continue
                edge = (u - stride < 0 or u + stride >= W or v - stride < 0 or v + stride >= H)
                if not edge:
                    edge = (labels[v, u - stride] == 0 or labels[v, u + stride] == 0
                            or labels[v - stride, u] == 0 or labels[v + stride, u] == 0)
                if not edge:
                    continue
                if sweep == 0:
                    counts[lab] += 1
                    continue
                k = fill[j]
                fill[j] += 1
                x = (u - cx) / fx * z
                y = (v - cy) / fy * z
                for a in range(3):
                    out_p[k, a] = (T_part_cam[j, a, 0] * x + T_part_cam[j, a, 1] * y + T_part_cam[j, a, 2] * z
                                   + T_part_cam[j, a, 3])
                out_uv[k, 0] = u
                out_uv[k, 1] = v
    return counts[P]


def outline_points(labels: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                   T_world_part: np.ndarray, active: np.ndarray, stride: int = 1) -> eq.PointSet:
    """The model's outline in one view as points fixed on their parts.

    Args:
        labels, depth: the view's render at ``T_world_part`` (level 0).
        K: (3, 3) pinhole intrinsics of the render.
        T_world_cam: (4, 4).
        T_world_part: (P, 4, 4) the render's pose.
        active: (P,) bool parts with columns.
        stride: sample every ``stride``-th pixel (the outline of the subsampled image).

    Returns:
        :class:`~mvtrack.equations.PointSet` (``ref`` 0, ``weight`` 1, ``uv_ref`` level-0 pixels).
    """
    P = T_world_part.shape[0]
    H, W = labels.shape
    cap = ((W + stride - 1) // stride) * ((H + stride - 1) // stride)
    T_part_cam = np.linalg.inv(T_world_part) @ T_world_cam
    p = np.empty((cap, 3))
    uv = np.empty((cap, 2))
    starts = np.zeros(P + 1, np.int64)
    n = _outline_kernel(np.ascontiguousarray(labels), depth, int(stride), float(K[0, 0]), float(K[1, 1]),
                        float(K[0, 2]), float(K[1, 2]), np.ascontiguousarray(T_part_cam[:, :3, :]),
                        np.ascontiguousarray(active), p, uv, starts)
    # an outline pixel's centre lies half a (level-0) pixel inside the true outline on average: its
    # target distance is -0.5 px (the signed distance of the mask's own border pixels)
    return eq.PointSet(p[:n], np.full(n, -OUTLINE_INSET_PX), np.ones(n), starts, uv[:n])


@njit(cache=True, fastmath=True, nogil=True)
def _visible_kernel(p_part, ref, wst, part_start, T_cam_part, fx, fy, cx, cy, labels, depth, tol,
                    out_p, out_ref, out_w, out_start):
    H, W = labels.shape
    P = part_start.shape[0] - 1
    n = 0
    for j in range(P):
        out_start[j] = n
        for k in range(part_start[j], part_start[j + 1]):
            x = T_cam_part[j, 0, 0] * p_part[k, 0] + T_cam_part[j, 0, 1] * p_part[k, 1] + T_cam_part[j, 0, 2] * p_part[k, 2] + T_cam_part[j, 0, 3]
            y = T_cam_part[j, 1, 0] * p_part[k, 0] + T_cam_part[j, 1, 1] * p_part[k, 1] + T_cam_part[j, 1, 2] * p_part[k, 2] + T_cam_part[j, 1, 3]
            z = T_cam_part[j, 2, 0] * p_part[k, 0] + T_cam_part[j, 2, 1] * p_part[k, 1] + T_cam_part[j, 2, 2] * p_part[k, 2] + T_cam_part[j, 2, 3]
            if z <= 1e-3:
                continue
            u = int(fx * x / z + cx + 0.5)
            v = int(fy * y / z + cy + 0.5)
            if u < 0 or u >= W or v < 0 or v >= H:
                continue
            if labels[v, u] != j + 1 or abs(depth[v, u] - z) > tol:
                continue
            out_p[n, 0] = p_part[k, 0]
            out_p[n, 1] = p_part[k, 1]
            out_p[n, 2] = p_part[k, 2]
            out_ref[n] = ref[k]
            out_w[n] = wst[k]
            n += 1
    out_start[P] = n
    return n


def visible_points(pts: eq.PointSet, labels: np.ndarray, depth: np.ndarray, K: np.ndarray,
                   T_cam_world: np.ndarray, T_world_part: np.ndarray, tol: float = TEMPLATE_DEPTH_TOL) -> eq.PointSet:
    """The points of ``pts`` that the render (labels, depth at ``T_world_part``) shows: their part at their depth."""
    n0 = pts.n
    T_cam_part = T_cam_world[None] @ T_world_part
    out_p = np.empty((n0, 3))
    out_ref = np.empty(n0)
    out_w = np.empty(n0)
    starts = np.zeros(len(pts.part_start), np.int64)
    n = _visible_kernel(pts.p_part, pts.ref, pts.weight, pts.part_start,
                        np.ascontiguousarray(T_cam_part[:, :3, :]), float(K[0, 0]), float(K[1, 1]),
                        float(K[0, 2]), float(K[1, 2]), labels, depth, float(tol), out_p, out_ref, out_w, starts)
    return eq.PointSet(out_p[:n], out_ref[:n], out_w[:n], starts, np.zeros((n, 2)))


@dataclass
class CoverageSet:
    """Foreground pixels the model does not cover, each pulled by its nearest model pixel.

    Attributes:
        p_part: (N, 3) the nearest model pixel's point on its part (m).
        q: (N, 2) the uncovered pixel (level pixels).
        n: (N, 2) unit direction from the model pixel to ``q`` (level pixels).
        part_start: (P + 1,) int64 grouping by part.
    """

    p_part: np.ndarray
    q: np.ndarray
    n: np.ndarray
    part_start: np.ndarray

    @property
    def size(self) -> int:
        return int(self.part_start[-1])


def coverage_points(labels: np.ndarray, depth: np.ndarray, mask: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                    T_world_part: np.ndarray, active: np.ndarray, stride: int = 1,
                    cap: int | None = None) -> CoverageSet:
    """Coverage pairs of one view: every ``stride``-th foreground pixel outside the model's region,
    with the nearest model pixel (its point on its part) that should move onto it.

    Args:
        labels, depth: the view's render at ``T_world_part`` (level 0).
        mask: (H, W) bool foreground silhouette (level 0).
        K: (3, 3) pinhole intrinsics (level 0).
        stride: sample the uncovered pixels on the grid of level ``log2(stride)``; ``q`` and
            ``n`` are in that level's pixels.
        cap: at most this many pairs (evenly sub-sampled; default :data:`COVERAGE_CAP`).
    """
    P = T_world_part.shape[0]
    cap = COVERAGE_CAP if cap is None else cap
    empty = CoverageSet(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(P + 1, np.int64))
    model = labels > 0
    if not model.any():
        return empty
    off = stride // 2
    grid = mask[off::stride, off::stride] & ~model[off::stride, off::stride]
    gv, gu = np.nonzero(grid)
    if len(gu) == 0:
        return empty
    if len(gu) > cap:
        idx = np.linspace(0, len(gu) - 1, cap).round().astype(np.int64)
        gv, gu = gv[idx], gu[idx]
    qv, qu = off + stride * gv, off + stride * gu
    # nearest model pixel, in the box around the model and the uncovered pixels
    mvs, mus = np.nonzero(model.any(axis=1))[0], np.nonzero(model.any(axis=0))[0]
    H, W = model.shape
    y0 = max(0, min(int(mvs[0]), int(qv.min())) - 2)
    y1 = min(H, max(int(mvs[-1]), int(qv.max())) + 3)
    x0 = max(0, min(int(mus[0]), int(qu.min())) - 2)
    x1 = min(W, max(int(mus[-1]), int(qu.max())) + 3)
    sub = model[y0:y1, x0:x1]
    _, lab = cv2.distanceTransformWithLabels((~sub).astype(np.uint8), cv2.DIST_L2, 5,
                                             labelType=cv2.DIST_LABEL_PIXEL)
    mv, mu = np.nonzero(sub)          # raster order = label order
    k = lab[qv - y0, qu - x0].astype(np.int64) - 1
    mv, mu = mv[k] + y0, mu[k] + x0
    part = labels[mv, mu].astype(np.int64) - 1
    ok = active[part] & (depth[mv, mu] > 0)
    if not ok.all():
        qv, qu, mv, mu, part = qv[ok], qu[ok], mv[ok], mu[ok], part[ok]
    order = np.argsort(part, kind="stable")
    qv, qu, mv, mu, part = qv[order], qu[order], mv[order], mu[order], part[order]
    z = depth[mv, mu].astype(float)
    p_cam = np.stack([(mu - K[0, 2]) / K[0, 0] * z, (mv - K[1, 2]) / K[1, 1] * z, z], axis=1)
    T_part_cam = np.linalg.inv(T_world_part[part]) @ T_world_cam
    p_part = np.einsum("nij,nj->ni", T_part_cam[:, :3, :3], p_cam) + T_part_cam[:, :3, 3]
    s = 1.0 / stride
    q = np.stack([(qu + 0.5) * s - 0.5, (qv + 0.5) * s - 0.5], axis=1)
    m = np.stack([(mu + 0.5) * s - 0.5, (mv + 0.5) * s - 0.5], axis=1)
    d = q - m
    n = d / np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]
    starts = np.searchsorted(part, np.arange(P + 1)).astype(np.int64)
    return CoverageSet(np.ascontiguousarray(p_part), np.ascontiguousarray(q), np.ascontiguousarray(n), starts)


@njit(cache=True, fastmath=True, nogil=True)
def _coverage_kernel(p_part, q, nrm, part_start, T_world_part, R_cw, t_cw, fx, fy, cx, cy, c, cutoff, weight,
                     do_matrix, M, vec, stats):
    """Rows ``r = n . (q - proj(p))`` (level px), Huber ``c``, none beyond ``cutoff``, into the
    per-part blocks M (P,6,6), vec (P,6)."""
    P = part_start.shape[0] - 1
    n_valid = 0
    ssr = 0.0
    wssr = 0.0
    wsum = 0.0
    w6 = np.empty(6)
    for j in range(P):
        s0 = part_start[j]
        s1 = part_start[j + 1]
        if s1 <= s0:
            continue
        Rw = T_world_part[j]
        Rc = np.empty((3, 3))
        for a in range(3):
            for b in range(3):
                Rc[a, b] = R_cw[a, 0] * Rw[0, b] + R_cw[a, 1] * Rw[1, b] + R_cw[a, 2] * Rw[2, b]
        tc = np.empty(3)
        for a in range(3):
            tc[a] = R_cw[a, 0] * Rw[0, 3] + R_cw[a, 1] * Rw[1, 3] + R_cw[a, 2] * Rw[2, 3] + t_cw[a]
        for k in range(s0, s1):
            px = p_part[k, 0]
            py = p_part[k, 1]
            pz = p_part[k, 2]
            Z = Rc[2, 0] * px + Rc[2, 1] * py + Rc[2, 2] * pz + tc[2]
            if Z <= 1e-3:
                continue
            iz = 1.0 / Z
            X = Rc[0, 0] * px + Rc[0, 1] * py + Rc[0, 2] * pz + tc[0]
            Y = Rc[1, 0] * px + Rc[1, 1] * py + Rc[1, 2] * pz + tc[1]
            u = fx * X * iz + cx
            v = fy * Y * iz + cy
            r = nrm[k, 0] * (q[k, 0] - u) + nrm[k, 1] * (q[k, 1] - v)
            n_valid += 1
            ssr += r * r
            ar = abs(r)
            if ar > cutoff:     # too far to be this model pixel's: left to the key-frame re-fit
                continue
            om = weight if ar <= c else weight * c / ar
            wssr += om * r * r
            wsum += om
            if not do_matrix:
                continue
            gx = -nrm[k, 0]
            gy = -nrm[k, 1]
            ecx = gx * fx * iz
            ecy = gy * fy * iz
            ecz = -(gx * (u - cx) + gy * (v - cy)) * iz
            e0 = R_cw[0, 0] * ecx + R_cw[1, 0] * ecy + R_cw[2, 0] * ecz
            e1 = R_cw[0, 1] * ecx + R_cw[1, 1] * ecy + R_cw[2, 1] * ecz
            e2 = R_cw[0, 2] * ecx + R_cw[1, 2] * ecy + R_cw[2, 2] * ecz
            dx = Rw[0, 0] * px + Rw[0, 1] * py + Rw[0, 2] * pz
            dy = Rw[1, 0] * px + Rw[1, 1] * py + Rw[1, 2] * pz
            dz = Rw[2, 0] * px + Rw[2, 1] * py + Rw[2, 2] * pz
            w6[0] = e0
            w6[1] = e1
            w6[2] = e2
            w6[3] = dy * e2 - dz * e1
            w6[4] = dz * e0 - dx * e2
            w6[5] = dx * e1 - dy * e0
            for a in range(6):
                oa = om * w6[a]
                vec[j, a] -= oa * r
                for b in range(a, 6):
                    M[j, a, b] += oa * w6[b]
    stats[0] += part_start[P] - part_start[0]
    stats[1] += n_valid
    stats[2] += ssr
    stats[3] += wssr
    stats[4] += wsum


def accumulate_coverage(ne: eq.NormalEquations, cov: CoverageSet, T_world_part: np.ndarray, T_cam_world: np.ndarray,
                        K: np.ndarray, huber_c: float, weight: float = 1.0, do_matrix: bool = True,
                        cutoff: float = np.inf) -> None:
    """Add one view's coverage rows (see :func:`coverage_points`) to ``ne`` (``K`` of the pairs' level);
    pairs farther than ``cutoff`` (level px) are left out."""
    if cov.size == 0:
        return
    _coverage_kernel(cov.p_part, cov.q, cov.n, cov.part_start, np.ascontiguousarray(T_world_part),
                     np.ascontiguousarray(T_cam_world[:3, :3]), np.ascontiguousarray(T_cam_world[:3, 3]),
                     float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), float(huber_c), float(cutoff),
                     float(weight), bool(do_matrix), ne.M, ne.v, ne.stats)


@njit(cache=True, fastmath=True, nogil=True)
def _outline_acc_kernel(p_part, ref, part_start, T_world_part, R_cw, t_cw, fx, fy, cx, cy, stack, c, inside_cut,
                        do_matrix, M, vec, stats, resid):
    """Outline rows ``r = D(proj(p)) - ref``: Huber ``c`` outside the silhouette (r > 0: the model covers
    background, always wrong); inside, none beyond ``inside_cut`` (a model outline deep inside the
    foreground is next to something the model does not explain, not a pull to trust)."""
    h = stack.shape[0]
    w = stack.shape[1]
    umax = w - 1.0
    vmax = h - 1.0
    P = part_start.shape[0] - 1
    n_valid = 0
    ssr = 0.0
    wssr = 0.0
    wsum = 0.0
    w6 = np.empty(6)
    for j in range(P):
        s0 = part_start[j]
        s1 = part_start[j + 1]
        if s1 <= s0:
            continue
        Rw = T_world_part[j]
        Rc = np.empty((3, 3))
        for a in range(3):
            for b in range(3):
                Rc[a, b] = R_cw[a, 0] * Rw[0, b] + R_cw[a, 1] * Rw[1, b] + R_cw[a, 2] * Rw[2, b]
        tc = np.empty(3)
        for a in range(3):
            tc[a] = R_cw[a, 0] * Rw[0, 3] + R_cw[a, 1] * Rw[1, 3] + R_cw[a, 2] * Rw[2, 3] + t_cw[a]
        for k in range(s0, s1):
            px = p_part[k, 0]
            py = p_part[k, 1]
            pz = p_part[k, 2]
            Z = Rc[2, 0] * px + Rc[2, 1] * py + Rc[2, 2] * pz + tc[2]
            if Z <= 1e-3:
                resid[k] = np.nan
                continue
            iz = 1.0 / Z
            X = Rc[0, 0] * px + Rc[0, 1] * py + Rc[0, 2] * pz + tc[0]
            Y = Rc[1, 0] * px + Rc[1, 1] * py + Rc[1, 2] * pz + tc[1]
            u = fx * X * iz + cx
            v = fy * Y * iz + cy
            if not (u >= 0.0 and u < umax and v >= 0.0 and v < vmax):
                resid[k] = np.nan
                continue
            u0 = int(u)
            v0 = int(v)
            a_ = u - u0
            b_ = v - v0
            w00 = (1.0 - a_) * (1.0 - b_)
            w01 = a_ * (1.0 - b_)
            w10 = (1.0 - a_) * b_
            w11 = a_ * b_
            D = (w00 * stack[v0, u0, 0] + w01 * stack[v0, u0 + 1, 0]
                 + w10 * stack[v0 + 1, u0, 0] + w11 * stack[v0 + 1, u0 + 1, 0])
            r = D - ref[k]
            resid[k] = r
            n_valid += 1
            ssr += r * r
            if r < -inside_cut:
                continue
            ar = abs(r)
            om = 1.0 if ar <= c else c / ar
            wssr += om * r * r
            wsum += om
            if not do_matrix:
                continue
            gx = (w00 * stack[v0, u0, 1] + w01 * stack[v0, u0 + 1, 1]
                  + w10 * stack[v0 + 1, u0, 1] + w11 * stack[v0 + 1, u0 + 1, 1])
            gy = (w00 * stack[v0, u0, 2] + w01 * stack[v0, u0 + 1, 2]
                  + w10 * stack[v0 + 1, u0, 2] + w11 * stack[v0 + 1, u0 + 1, 2])
            ecx = gx * fx * iz
            ecy = gy * fy * iz
            ecz = -(gx * (u - cx) + gy * (v - cy)) * iz
            e0 = R_cw[0, 0] * ecx + R_cw[1, 0] * ecy + R_cw[2, 0] * ecz
            e1 = R_cw[0, 1] * ecx + R_cw[1, 1] * ecy + R_cw[2, 1] * ecz
            e2 = R_cw[0, 2] * ecx + R_cw[1, 2] * ecy + R_cw[2, 2] * ecz
            dx = Rw[0, 0] * px + Rw[0, 1] * py + Rw[0, 2] * pz
            dy = Rw[1, 0] * px + Rw[1, 1] * py + Rw[1, 2] * pz
            dz = Rw[2, 0] * px + Rw[2, 1] * py + Rw[2, 2] * pz
            w6[0] = e0
            w6[1] = e1
            w6[2] = e2
            w6[3] = dy * e2 - dz * e1
            w6[4] = dz * e0 - dx * e2
            w6[5] = dx * e1 - dy * e0
            for a in range(6):
                oa = om * w6[a]
                vec[j, a] -= oa * r
                for b in range(a, 6):
                    M[j, a, b] += oa * w6[b]
    stats[0] += part_start[P] - part_start[0]
    stats[1] += n_valid
    stats[2] += ssr
    stats[3] += wssr
    stats[4] += wsum


def accumulate_outline(ne: eq.NormalEquations, pts: eq.PointSet, T_world_part: np.ndarray, T_cam_world: np.ndarray,
                       K: np.ndarray, stack: np.ndarray, huber_c: float, inside_cut: float, resid: np.ndarray,
                       do_matrix: bool = True) -> None:
    """Add one view's outline rows (see :func:`_outline_acc_kernel`) to ``ne``; ``stack`` = (D, Dx, Dy)."""
    if pts.n == 0:
        return
    _outline_acc_kernel(pts.p_part, pts.ref, pts.part_start, np.ascontiguousarray(T_world_part),
                        np.ascontiguousarray(T_cam_world[:3, :3]), np.ascontiguousarray(T_cam_world[:3, 3]),
                        float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), stack, float(huber_c),
                        float(inside_cut), bool(do_matrix), ne.M, ne.v, ne.stats, resid)


# ---------------------------------------------------------------------------
# the terms in the tracker's system


class CachedRenderer:
    """A renderer whose last :data:`RENDER_CACHE` ``render_all`` results are kept: the renders at
    the current estimate (the tracker's visibility mask, the silhouette outline, the key-frame
    check, the next frame's reference render) are often at the very same pose."""

    def __init__(self, inner):
        self.inner = inner
        self.backend = getattr(inner, "backend", "")
        self._cache: list = []

    def render(self, T_world_part, i):
        return self.inner.render(T_world_part, i)

    def render_all(self, T_world_part):
        T = np.asarray(T_world_part)
        for k, (Tc, out) in enumerate(self._cache):
            if np.array_equal(T, Tc):
                return out
        out = self.inner.render_all(T)
        self._cache = ([(T.copy(), out)] + self._cache)[:RENDER_CACHE]
        return out


def _unit_info(pts: eq.PointSet, T_world_part, T_cam_world, K) -> np.ndarray:
    """Per point the translational information (trace, as :func:`_trans_info`) its row would carry
    with a unit image gradient of random direction: ``(f/Z)^2 + |(u, v) - c|^2 / (2 Z^2)``."""
    part = pts.part
    p_w = np.einsum("nij,nj->ni", T_world_part[part, :3, :3], pts.p_part) + T_world_part[part, :3, 3]
    p_c = p_w @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    Z = p_c[:, 2]
    ok = Z > 1e-3
    Z, X, Y = Z[ok], p_c[ok, 0], p_c[ok, 1]
    fx, fy = float(K[0, 0]), float(K[1, 1])
    du, dv = fx * X / Z, fy * Y / Z
    return (0.5 * (fx * fx + fy * fy) + 0.5 * (du * du + dv * dv)) / (Z * Z)


def _trans_info(ne: eq.NormalEquations) -> float:
    """Weighted mean translational information per equation: sum_j tr(M_j[:3,:3]) / sum of weights."""
    wsum = ne.stats[eq.STAT_WSUM]
    if wsum <= 0:
        return 0.0
    M = ne.M
    return float((M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2]).sum() / wsum)


@dataclass
class TermStats:
    """Per-frame report of one term at the final pose (level 0)."""

    n: int = 0
    rms: float = float("nan")

    def extra(self) -> dict:
        return {"n": self.n, "rms": round(self.rms, 4) if np.isfinite(self.rms) else None}


class Anchors:
    """The absolute terms of one :class:`~mvtrack.tracker.Tracker` (see the module docstring).

    Args:
        cameras: the tracker's pinhole (undistorted) cameras.
        levels: the tracker's pyramid levels.
        n_parts: parts of the body.
        active: (P,) bool parts with columns.
        silhouette_weight: > 0 enables the silhouette term (information of an outline point
            relative to an average flow point).
        template_weight: > 0 enables the template term (weight of a template point relative
            to a flow point).
        foreground: per view :class:`ForegroundModel` (needed by the silhouette term;
            views undistorted like the tracker's).
        template_photometric: > 0: per-part, per-view brightness gain/offset of the template
            comparison, damped by this fraction (see :func:`mvtrack.equations.accumulate`).
        masks: compute the foreground masks even without the silhouette term (key frames).
        renderer: for the outline at the current estimate (:data:`SIL_RERENDER_LEVELS`).
        edge_weight: > 0 enables the edge term (information of an outline point against the
            image edges relative to an average flow point; needs no background model).
    """

    def __init__(self, cameras, levels: int, n_parts: int, active: np.ndarray, silhouette_weight: float = 0.0,
                 template_weight: float = 0.0, foreground: Sequence[ForegroundModel] | None = None,
                 template_photometric: float = 0.0, masks: bool = False, renderer=None,
                 edge_weight: float = 0.0):
        self.cameras = list(cameras)
        self.levels = levels
        self.P = n_parts
        self.active = np.ascontiguousarray(active)
        self.sil_w = float(silhouette_weight) if foreground is not None else 0.0
        self.tmpl_w = float(template_weight)
        self.edge_w = float(edge_weight)
        self.tmpl_photo = float(template_photometric)
        self.foreground = list(foreground) if foreground is not None else None
        self.masks_on = foreground is not None and (self.sil_w > 0 or masks)
        self.renderer = renderer
        self._sil_level = None
        self.bad_views: set = set()
        #: per view (H, W) bool pixels whose background model tells nothing (see
        #: :meth:`mvtrack.keyframes.KeyFrames.find_holes`), or None
        self.holes: list | None = None
        #: a :class:`mvtrack.holefill.HoleFiller` that learns the background in the holes, or None
        self.filler = None
        self._register = True
        self.times = {"silhouette": 0.0, "template": 0.0, "edges": 0.0}
        if silhouette_weight > 0 and foreground is None:
            log.info("track: no background model, the silhouette term is off")
        self.T_cam_world = [c.T_cam_world for c in self.cameras]
        self.T_world_cam = [c.T_world_cam for c in self.cameras]
        from .imageops import level_camera

        self.level_K = [[level_camera(c, lev).K for lev in range(levels)] for c in self.cameras]
        self.ne_sil = eq.NormalEquations(n_parts, 1)
        self.ne_tmpl = eq.NormalEquations(n_parts, 1)
        self.ne_edge = eq.NormalEquations(n_parts, 1)
        self.frames: list = [None, None]   # [reference, next] per-frame data (SilhouetteFrame lists)
        self.sil_pts: list = []            # per view, per level outline PointSets (this frame)
        self.cov_pts: list = []            # per view, per level CoverageSets (this frame)
        self.templates: list | None = None  # per view, per level registered template PointSets
        self.tmpl_pts: list = []           # per view, per level visible template PointSets (this frame)
        self.template_frame: int | None = None
        self._resid: dict = {}
        self.tmpl_c = [TEMPLATE_ROBUST_K * 10.0] * levels
        self.skip: dict = {}
        self.last = {"silhouette": TermStats(), "template": TermStats(), "edges": TermStats()}
        self._info_flow = 0.0

    @property
    def silhouette_on(self) -> bool:
        return self.sil_w > 0

    @property
    def template_on(self) -> bool:
        return self.tmpl_w > 0

    @property
    def edges_on(self) -> bool:
        return self.edge_w > 0

    @property
    def needs_colour(self) -> bool:
        return self.masks_on or self.edges_on

    def request_templates(self) -> None:
        """Register the templates again at the next :meth:`begin` (from its reference frame)."""
        self._register = True

    def take_times(self) -> dict:
        """ms spent in each term since the last call (then reset)."""
        out = {k: 1e3 * v for k, v in self.times.items() if (k == "silhouette" and self.silhouette_on)
               or (k == "template" and self.template_on) or (k == "edges" and self.edges_on)}
        for k in self.times:
            self.times[k] = 0.0
        return out

    # ---- per frame data ------------------------------------------------------------
    def prepare(self, colour_views, index: int | None = None) -> list | None:
        """Undistorted BGR views -> per view :class:`SilhouetteFrame` (thread-safe); its ``mask`` is
        None without a background model, its ``edges`` None without the edge term. ``index``: the
        run frame (0: the first), for the background models that :attr:`filler` learns."""
        if not (self.masks_on or self.edges_on):
            return None
        filler = self.filler if index is not None else None
        models = filler.models(index) if filler is not None else self.foreground
        out = []
        for vi, view in enumerate(colour_views):
            if self.masks_on:
                fg = models[vi]
                cview = np.repeat(view[:, :, None], 3, axis=2) if view.ndim == 2 else view  # grey: no colour model
                mask, box = clean_roi(fg.raw(cview), fg.options, SIL_BAND_PX)
                frame = silhouette_frame(mask, self.levels if self.silhouette_on else 0, box)
                if filler is not None:
                    frame.hole_colours = filler.colours(vi, cview)
            else:
                frame = SilhouetteFrame(None, [])
            if self.edges_on:
                grey = view if view.ndim == 2 else (view[:, :, 0] if view.shape[2] == 1
                                                    else cv2.cvtColor(view, cv2.COLOR_BGR2GRAY))
                frame.edges = edge_stacks(grey, self.levels)
            out.append(frame)
        return out

    def load(self, data) -> None:
        self.frames[1] = data

    def advance(self) -> None:
        self.frames[0], self.frames[1] = self.frames[1], None

    @property
    def next_frame(self):
        return self.frames[1]

    @property
    def ref_frame(self):
        return self.frames[0]

    # ---- templates ------------------------------------------------------------------
    def register_templates(self, T_world_part: np.ndarray, renders, ref_images, frame: int | None = None) -> None:
        """Register each part's appearance: model points of every view and level with their grey levels.

        Args:
            T_world_part: (P, 4, 4) the pose of ``renders``.
            renders: per view (labels, depth) at that pose.
            ref_images: per view :class:`~mvtrack.tracker.ViewImages` of the same frame.
        """
        if not self.template_on:
            return
        out = []
        for vi, (labels, depth) in enumerate(renders):
            cam = self.cameras[vi]
            per = []
            for lev in range(self.levels):
                s = 2**lev
                pts = eq.extract_points(labels, depth, cam.K, self.T_world_cam[vi], T_world_part, self.active,
                                        ref_images[vi].stacks[lev][:, :, 0], s * TEMPLATE_STRIDE,
                                        TEMPLATE_BOUNDARY_WEIGHT)
                # extract_points samples at pixel centres of stride s*TEMPLATE_STRIDE; its ref is read at
                # the level of that stride's pixel size: re-read at this level's pixel positions
                ref = _sample_level(ref_images[vi].stacks[lev][:, :, 0], pts, cam.K, self.level_K[vi][lev],
                                    T_world_part, self.T_cam_world[vi])
                per.append(eq.PointSet(pts.p_part.copy(), ref, pts.weight.copy(), pts.part_start.copy(),
                                       pts.uv_ref.copy()))
            out.append(per)
        self.templates = out
        self.template_frame = frame
        self._register = False   # (a request before this registration is served by it)

    # ---- the frame solve ------------------------------------------------------------
    def begin(self, T_ref: np.ndarray, renders, skip=None, ref_images=None) -> None:
        """Model points of this frame pair from the renders at the reference pose.

        ``ref_images``: the reference frame's :class:`~mvtrack.tracker.ViewImages`, from which
        the templates are registered when due (the first frame, then on request).
        """
        t0 = time.perf_counter()
        self.skip = dict(skip or {})
        if self.template_on and self._register and ref_images is not None:
            self.register_templates(T_ref, renders, ref_images)
            self._register = False
        self.reset_scales()
        self._sil_level = None
        self.sil_pts = []
        self.cov_pts = []
        if (self.silhouette_on or self.edges_on) and self.next_frame is not None:
            for vi, (labels, depth) in enumerate(renders):
                cam = self.cameras[vi]
                self.sil_pts.append([outline_points(labels, depth, cam.K, self.T_world_cam[vi], T_ref, self.active,
                                                    2**lev * SIL_STRIDE) for lev in range(self.levels)])
                if not self.silhouette_on:
                    self.cov_pts.append([None] * self.levels)
                    continue
                mask = self.next_frame[vi].mask
                self.cov_pts.append([coverage_points(labels, depth, mask, cam.K, self.T_world_cam[vi], T_ref,
                                                     self.active, 2**lev) if COVERAGE_WEIGHT > 0 else None
                                     for lev in range(self.levels)])
        self.tmpl_pts = []
        if self.template_on and self.templates is not None:
            for vi, (labels, depth) in enumerate(renders):
                cam = self.cameras[vi]
                self.tmpl_pts.append([visible_points(self.templates[vi][lev], labels, depth, cam.K,
                                                     self.T_cam_world[vi], T_ref) for lev in range(self.levels)])
        for name in self.last:
            self.last[name] = TermStats()
        dt = time.perf_counter() - t0
        self.times["template" if self.template_on else "silhouette" if self.silhouette_on or not self.edges_on
                   else "edges"] += dt

    def gate_flow(self, pts) -> int:
        """Flow points whose reference pixel is background in the reference frame's silhouette get
        weight 0: their reference grey level is the (static) background's, which would hold a
        wrongly placed limb where it is. ``pts``: per view, per level flow PointSets (changed in
        place). Returns the number of points gated."""
        ref = self.ref_frame
        if not self.masks_on or ref is None or not FLOW_GATE:
            return 0
        n = 0
        for vi, per in enumerate(pts):
            if vi >= len(ref) or ref[vi] is None or vi in self.bad_views:
                continue
            keep = ref[vi].dilated
            if self.holes is not None and self.holes[vi] is not None:
                keep = keep | self.holes[vi]   # no information there: the flow decides
            for lev, p in enumerate(per):
                if p.n:
                    n += _gate_kernel(p.uv_ref, p.weight, keep, float(2**lev))
        return n

    def _buf(self, key, n):
        b = self._resid.get(key)
        if b is None or len(b) < n:
            b = np.empty(max(n, 16))
            self._resid[key] = b
        return b

    def add(self, ne: eq.NormalEquations, lev: int, T: np.ndarray, next_images, do_matrix: bool = True) -> None:
        """Add this level's absolute rows at the estimate ``T`` into ``ne`` (after the flow pass)."""
        self._info_flow = _trans_info(ne)   # the flow's alone (the terms add to M, not to the stats)
        if self.sil_pts:
            t0 = time.perf_counter()
            if lev != self._sil_level:
                self._sil_level = lev
                if lev < SIL_RERENDER_LEVELS and self.renderer is not None:
                    self._outline_at(T, lev)
            if self.silhouette_on:
                self._add_silhouette(ne, lev, T, do_matrix)
                self.times["silhouette"] += time.perf_counter() - t0
                t0 = time.perf_counter()
            if self.edges_on:
                self._add_edges(ne, lev, T, do_matrix)
                self.times["edges"] += time.perf_counter() - t0
        if self.tmpl_pts:
            t0 = time.perf_counter()
            self._add_template(ne, lev, T, next_images, do_matrix)
            self.times["template"] += time.perf_counter() - t0

    def _outline_at(self, T: np.ndarray, lev: int) -> None:
        """Re-extract this level's outline points from a render at the estimate ``T``."""
        renders = self.renderer.render_all(T)
        for vi, (labels, depth) in enumerate(renders):
            K = self.cameras[vi].K
            self.sil_pts[vi][lev] = outline_points(labels, depth, K, self.T_world_cam[vi], T,
                                                   self.active, 2**lev * SIL_STRIDE)
            if COVERAGE_WEIGHT > 0 and self.silhouette_on:
                self.cov_pts[vi][lev] = coverage_points(labels, depth, self.next_frame[vi].mask, K,
                                                        self.T_world_cam[vi], T, self.active, 2**lev)

    def _add_silhouette(self, ne, lev, T, do_matrix):
        ns = self.ne_sil
        ns.reset()
        stacks = self.next_frame
        for vi, per in enumerate(self.sil_pts):
            if vi in self.skip or vi in self.bad_views:  # (a bad background: see mvtrack.keyframes)
                continue
            pts = per[lev]
            if pts.n == 0:
                continue
            pts.ref[:] = -OUTLINE_INSET_PX / 2**lev   # level pixels
            accumulate_outline(ns, pts, T, self.T_cam_world[vi], self.level_K[vi][lev], stacks[vi].stacks[lev],
                               SIL_HUBER_PX, SIL_INSIDE_CUT_PX, self._buf(("s", vi), pts.n), do_matrix)
            cov = self.cov_pts[vi][lev]
            if cov is not None:
                accumulate_coverage(ns, cov, T, self.T_cam_world[vi], self.level_K[vi][lev], SIL_HUBER_PX,
                                    COVERAGE_WEIGHT, do_matrix, COVERAGE_CUT_PX)
        n = int(ns.stats[eq.STAT_VALID])
        self.last["silhouette"] = TermStats(n, ns.rms)
        if not do_matrix or n == 0:
            return
        info_sil = _trans_info(ns)
        info_flow = _trans_info(ne)
        ratio = info_flow / info_sil if info_flow > 0 and info_sil > 0 else FALLBACK_INFO_RATIO
        w = self.sil_w * ratio
        ne.M += w * ns.M
        ne.v += w * ns.v
        ne.cost_extra += w * float(ns.stats[eq.STAT_WSSR])

    def _add_edges(self, ne, lev, T, do_matrix):
        """The edge term (module docstring (c)): the outline points against the edge-distance field."""
        nd = self.ne_edge
        nd.reset()
        frames = self.next_frame
        unit = []
        for vi, per in enumerate(self.sil_pts):
            if vi in self.skip or frames[vi].edges is None:
                continue
            pts = per[lev]
            if pts.n == 0:
                continue
            pts.ref[:] = 0.0    # on an image edge (the silhouette term sets its own target)
            accumulate_outline(nd, pts, T, self.T_cam_world[vi], self.level_K[vi][lev], frames[vi].edges[lev],
                               EDGE_HUBER_PX, np.inf, self._buf(("e", vi), pts.n), do_matrix)
            if do_matrix:
                unit.append(_unit_info(pts, T, self.T_cam_world[vi], self.level_K[vi][lev]))
        n = int(nd.stats[eq.STAT_VALID])
        self.last["edges"] = TermStats(n, nd.rms)
        if not do_matrix or n == 0:
            return
        # the information of an outline point *on a unit slope* of the field (most points lie where the
        # truncated field is flat or at its floor: their mean information would inflate the weight)
        unit = np.concatenate(unit) if unit else np.zeros(0)
        info_edge = float(np.mean(unit)) if unit.size else 0.0
        info_flow = self._info_flow
        ratio = info_flow / info_edge if info_flow > 0 and info_edge > 0 else FALLBACK_INFO_RATIO
        w = self.edge_w * ratio
        ne.M += w * nd.M
        ne.v += w * nd.v
        ne.cost_extra += w * float(nd.stats[eq.STAT_WSSR])

    def _add_template(self, ne, lev, T, next_images, do_matrix):
        nt = self.ne_tmpl
        nt.reset()
        for vi, per in enumerate(self.tmpl_pts):
            if vi in self.skip:
                continue
            pts = per[lev]
            if pts.n == 0:
                continue
            eq.accumulate(nt, pts, T, self.T_cam_world[vi], self.level_K[vi][lev], next_images[vi].stacks[lev],
                          eq.ROBUST_HUBER, self.tmpl_c[lev], self._buf(("t", vi), pts.n), do_matrix,
                          self.tmpl_photo)
        n = int(nt.stats[eq.STAT_VALID])
        self.last["template"] = TermStats(n, nt.rms)
        # robust scale for the next pass at this level (and the finer ones)
        r = [self._resid[("t", vi)][:per[lev].n] for vi, per in enumerate(self.tmpl_pts)
             if vi not in self.skip and per[lev].n]
        if r:
            r = np.abs(np.concatenate(r))
            r = r[np.isfinite(r)]
            if r.size:
                c = TEMPLATE_ROBUST_K * max(MAD_TO_SIGMA * float(np.median(r)), TEMPLATE_MIN_SIGMA)
                for k in range(lev + 1):
                    self.tmpl_c[k] = c
        if not do_matrix or n == 0:
            return
        w = self.tmpl_w
        ne.M += w * nt.M
        ne.v += w * nt.v
        ne.cost_extra += w * float(nt.stats[eq.STAT_WSSR])

    def reset_scales(self) -> None:
        """Start a frame: the template's robust scale comes from a residual pass."""
        self.tmpl_c = [TEMPLATE_ROBUST_K * 1e3] * self.levels

    def final_stats(self, T: np.ndarray, next_images) -> dict:
        """Residuals of the terms at the final pose (level 0) for the frame's report."""
        dummy = eq.NormalEquations(self.P, 1)
        if self.sil_pts and self.silhouette_on:
            self._add_silhouette(dummy, 0, T, False)
        if self.sil_pts and self.edges_on:
            self._add_edges(dummy, 0, T, False)
        if self.tmpl_pts:
            self._add_template(dummy, 0, T, next_images, False)
        return {k: v.extra() for k, v in self.last.items()
                if (k == "silhouette" and self.sil_pts and self.silhouette_on)
                or (k == "edges" and self.sil_pts and self.edges_on) or (k == "template" and self.tmpl_pts)}


def _sample_level(img: np.ndarray, pts: eq.PointSet, K0, K_lev, T_world_part, T_cam_world) -> np.ndarray:
    """Grey level of ``img`` (a pyramid level) at the projections of ``pts`` (bilinear)."""
    from .imageops import bilinear

    if pts.n == 0:
        return np.zeros(0)
    part = pts.part
    p_w = np.einsum("nij,nj->ni", T_world_part[part, :3, :3], pts.p_part) + T_world_part[part, :3, 3]
    p_c = p_w @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    u = K_lev[0, 0] * p_c[:, 0] / p_c[:, 2] + K_lev[0, 2]
    v = K_lev[1, 1] * p_c[:, 1] / p_c[:, 2] + K_lev[1, 2]
    return bilinear(img, u, v)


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
