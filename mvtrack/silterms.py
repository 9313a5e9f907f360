"""The silhouette, outline, coverage and edge terms of the tracker: their data and numba kernels.

Per view and frame a :class:`SilhouetteFrame` holds the foreground mask (from
:mod:`mvtrack.foreground`) and the pyramid of its signed distance field
(:func:`silhouette_frame`, :func:`signed_distance_fast`), and, for the edge term,
the pyramid of the distance to the image's edges (:func:`edge_stacks`,
:func:`edge_distance`). The model's side: :func:`outline_points` (the outline of
the render at the reference pose, back-projected onto the parts) and
:func:`coverage_points` (a :class:`CoverageSet`: the foreground pixels the model
does not cover, each with its nearest model pixel). :func:`accumulate_outline`
and :func:`accumulate_coverage` add their rows into the per-part blocks of
:class:`mvtrack.equations.NormalEquations`; :func:`_gate_kernel` leaves the flow
points on the reference frame's background out. How the terms are weighted and
combined in the tracker's system is :mod:`mvtrack.anchors` (see its module
docstring (a) and (c)). Pure computation on arrays (numba kernels).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from . import equations as eq
from .imageops import gradient_stack, half
from .silhouette import euclidean_distance

# ---- tuning constants ---------------------------------------------------------
#: Gaussian blur (level-0 px) of the distance field: its gradient is continuous across pixel steps.
SIL_SMOOTH_SIGMA = 1.0
#: Taps of that blur.
SIL_SMOOTH_TAPS = 5
#: Band (level-0 px) around the subject's box in which the distance field is exact; beyond it it is
#: clamped (a model point that far from every silhouette pixel is left to the key-frame re-fit).
SIL_BAND_PX = 32
#: Signed distance (level-0 px) of an outline pixel's centre from the outline: the pixel is the
#: model's outermost one, whose centre lies on average half a pixel inside.
OUTLINE_INSET_PX = 0.5
#: At most this many coverage pairs per view and level.
COVERAGE_CAP = 1500
#: The reference frame's silhouette is grown by this (level-0 px) for the flow gate
#: (:data:`mvtrack.anchors.FLOW_GATE`, :attr:`SilhouetteFrame.dilated`).
FLOW_GATE_PX = 1
#: Canny hysteresis thresholds of the edge term (grey levels of the undistorted uint8 grey view;
#: cv2.Canny's 3x3 Sobel, L1 gradient magnitude).
EDGE_CANNY_LOW = 40.0
EDGE_CANNY_HIGH = 100.0
#: The edge-distance field is truncated here (level-0 px): a model outline point farther than this
#: from every image edge does not pull (the field is flat there).
EDGE_CUT_PX = 10.0


# ---------------------------------------------------------------------------
# the distance fields: the silhouette's, the image edges'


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
# model points: the outline, the coverage pairs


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


@njit(cache=True, fastmath=True, nogil=True, inline="always")
def _part_in_camera(R_cw, t_cw, Rw, Rc, tc):
    """``T_cam_part`` of one part into ``Rc`` (3, 3) and ``tc`` (3,): ``R_cw`` (3, 3), ``t_cw`` (3,) the
    camera's ``T_cam_world``, ``Rw`` (4, 4) the part's ``T_world_part``."""
    for a in range(3):
        for b in range(3):
            Rc[a, b] = R_cw[a, 0] * Rw[0, b] + R_cw[a, 1] * Rw[1, b] + R_cw[a, 2] * Rw[2, b]
    for a in range(3):
        tc[a] = R_cw[a, 0] * Rw[0, 3] + R_cw[a, 1] * Rw[1, 3] + R_cw[a, 2] * Rw[2, 3] + t_cw[a]


@njit(cache=True, fastmath=True, nogil=True, inline="always")
def _add_image_row(gx, gy, u, v, iz, fx, fy, cx, cy, R_cw, Rw, px, py, pz, om, r, w6, M, vec, j):
    """One row of a residual ``r`` that moves with the image gradient: its 6 columns of part ``j``
    (:func:`mvtrack.equations.image_row`) into ``w6``, weighted by ``om`` into the blocks ``M`` (P, 6, 6)
    (upper triangle) and ``vec`` (P, 6)."""
    w6[0], w6[1], w6[2], w6[3], w6[4], w6[5] = eq.image_row(gx, gy, u, v, iz, fx, fy, cx, cy, R_cw, Rw, px, py, pz)
    for a in range(6):
        oa = om * w6[a]
        vec[j, a] -= oa * r
        for b in range(a, 6):
            M[j, a, b] += oa * w6[b]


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
    Rc = np.empty((3, 3))
    tc = np.empty(3)
    for j in range(P):
        s0 = part_start[j]
        s1 = part_start[j + 1]
        if s1 <= s0:
            continue
        Rw = T_world_part[j]
        _part_in_camera(R_cw, t_cw, Rw, Rc, tc)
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
            _add_image_row(gx, gy, u, v, iz, fx, fy, cx, cy, R_cw, Rw, px, py, pz, om, r, w6, M, vec, j)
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
    Rc = np.empty((3, 3))
    tc = np.empty(3)
    for j in range(P):
        s0 = part_start[j]
        s1 = part_start[j + 1]
        if s1 <= s0:
            continue
        Rw = T_world_part[j]
        _part_in_camera(R_cw, t_cw, Rw, Rc, tc)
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
            _add_image_row(gx, gy, u, v, iz, fx, fy, cx, cy, R_cw, Rw, px, py, pz, om, r, w6, M, vec, j)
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
