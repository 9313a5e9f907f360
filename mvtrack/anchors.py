"""Absolute image terms of the tracker (issue 10): the increments anchored to the images.

The frame-to-frame flow equations (:mod:`mvtrack.equations`) compare frame
``t+1`` with frame ``t`` at the model points of the estimate of frame ``t``:
an error of that estimate is never seen again, so errors integrate. The terms
here compare the model with the images *absolutely*; they go into the same
stacked least-squares system of every Gauss-Newton iteration (the per-part
6x6 blocks of :class:`mvtrack.equations.NormalEquations`), so there is still
one solve per iteration:

(a) **silhouette**: each view's foreground silhouette (background subtraction
    against a per-view background model, :mod:`mvtrack.silhouette`; the
    tracker's fast version in :mod:`mvtrack.foreground`) gives a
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
    the nearest image edge, truncated at :data:`mvtrack.silterms.EDGE_CUT_PX`
    (no pull from farther), Huber with a small threshold (on a busy background the nearest
    edge is often not the body's: a far one must not pull). Needs no background
    model. Weighted so that an outline point on a unit slope of the field
    carries ``edge_weight`` times the information of an average flow point
    (most outline points lie where the truncated field is flat or at its
    floor; their mean information would inflate the weight).

This module holds the terms in the tracker's system (:class:`Anchors`), the
template term's points (:func:`visible_points`) and :class:`CachedRenderer`.
The rest is in flat sibling modules: :mod:`mvtrack.foreground` (the per-view
background models and the foreground masks: :class:`~mvtrack.foreground.ForegroundModel`,
:func:`~mvtrack.foreground.backgrounds_from_video`) and :mod:`mvtrack.silterms`
(the distance fields, the outline and coverage points and the numba kernels of
the silhouette and edge terms' rows).

Pure computation on arrays (numba kernels); the tracker owns the loop.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from numba import njit

from . import equations as eq
from .foreground import ForegroundModel, clean_roi
from .robuststats import MAD_TO_SIGMA
from .silterms import (OUTLINE_INSET_PX, SIL_BAND_PX, SilhouetteFrame, _gate_kernel, accumulate_coverage,
                       accumulate_outline, coverage_points, edge_stacks, outline_points, silhouette_frame)

log = logging.getLogger(__name__)

#: Huber threshold of the silhouette residual (level pixels): beyond it an outline point pulls
#: with constant force (a limb far outside the silhouette still pulls it back, boundedly).
SIL_HUBER_PX = 1.5
#: Outline points are the model's foreground pixels with a background neighbour, sampled every
#: ``2**level * SIL_STRIDE``-th pixel at each level.
SIL_STRIDE = 1
#: Weight of a coverage pair (an uncovered foreground pixel pulling its nearest model pixel)
#: relative to an outline point.
COVERAGE_WEIGHT = 1.0
#: Flow points on the background of the reference frame's silhouette (grown by FLOW_GATE_PX) are
#: left out of the flow equations (their reference is the static background, which pins a limb).
FLOW_GATE = True
#: Outline points deeper than this (level px) inside the foreground do not pull (see
#: :func:`_outline_acc_kernel`); coverage pairs farther apart than COVERAGE_CUT_PX (level px) neither:
#: the silhouette term corrects a few pixels of each level (coarse to fine), the key-frame re-fit the rest.
SIL_INSIDE_CUT_PX = 6.0
COVERAGE_CUT_PX = 8.0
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
#: Smallest robust scale of the template residual (grey levels).
TEMPLATE_MIN_SIGMA = 3.0
#: Huber constant of the template residual in units of its robust scale.
TEMPLATE_ROBUST_K = 1.345
#: Huber threshold of the edge residual (level px): small, so a wrong nearest edge pulls boundedly.
EDGE_HUBER_PX = 1.0


# ---------------------------------------------------------------------------
# model points: the visible template points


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
            med = float(eq.abs_median(np.concatenate(r)))   # (a new array: the kernel's scratch)
            if np.isfinite(med):
                c = TEMPLATE_ROBUST_K * max(MAD_TO_SIGMA * med, TEMPLATE_MIN_SIGMA)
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
