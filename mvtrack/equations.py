"""The equation builder: brightness-constancy rows -> normal equations (paper eqs. 4, 8-12).

Pure math on numpy arrays (numba kernels); no I/O.

The method
----------
Each foreground pixel of a view, rendered at the frame's reference pose, is
back-projected with the rendered depth to a model point ``p_part`` fixed on
its part ``j`` (:func:`extract_points`); its grey level ``ref`` in the frame
``t`` image is the reference. At the current estimate of the pose at frame
``t+1`` the point sits at ``p_world = T_world_part[j] p_part``, projects to
``(u, v)`` and its *warped residual* is::

    r = I_{t+1}(u, v) - ref                               (the paper's E_t)

Linearised in the motion increment ``Phi`` (the paper's eqs. 8, 4, 9, 10)::

    r + g^T  d(u,v)/d p_cam  R_cam_world  J_j(p_world)  Phi = 0

with ``g = (Ix, Iy)`` the gradient of the next image at ``(u, v)``. Writing
``e = R_world_cam (d(u,v)/d p_cam)^T g`` (3,) (the paper's ``E_p`` turned into
world axes), the row of that pixel on column ``k`` is

* translation dof of the root, along axis ``a_k`` (world):  ``e . a_k``
* rotation dof about axis ``a_k`` through the joint ``o_k``:
  ``e . (a_k x (p - o_k)) = a_k . m + e . (a_k x (o_j - o_k))``,
  with ``m = (p - o_j) x e`` and ``o_j`` the origin of the pixel's own part.

So every row is ``C_j w`` with the 6-vector ``w = (e, m)`` of the pixel and a
(L_j, 6) matrix ``C_j`` that depends only on the part's chain (its L_j columns)
and the pose. Summed over pixels,

    A^T W A = sum_j C_j^T (sum_{pixels of j} omega w w^T) C_j
    A^T W b = sum_j C_j^T (sum_{pixels of j} omega w (-r))

The numba builder therefore accumulates, in one fused pass over the pixels
(points grouped by part, accumulators in registers), a 6 x 6 block and a
6-vector per part (21 + 6 multiply-adds per pixel whatever the chain length)
and scatters ``C_j^T M_j C_j`` over the part's chain columns once per
iteration (:func:`assemble`). It never forms the N x n matrix. The numpy
reference (:func:`reference_rows`, :func:`reference_normal_equations`) builds
the rows by broadcasting and multiplies ``A.T @ (omega A)`` through BLAS.

Extension point (issue 10)
--------------------------
:class:`NormalEquations` is the one accumulator of an iteration's least-squares
system. Any term whose rows are per-point image constraints on a model point
(a silhouette distance, a template texture, an edge) has the same ``w`` form
and adds into ``M``/``v`` with the same kernel; any other term (priors, joint
limits, key-frame anchors on the parameters) adds rows directly to the dense
``H``/``g`` (:meth:`NormalEquations.add_rows`, :meth:`add_diagonal`). The
solver sees a single stacked system.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .body import Body

#: Points closer than this (m) to a camera plane are dropped.
MIN_Z = 1e-3

#: Robust weight kinds (the ``robust_kind`` argument of the kernels).
ROBUST_NONE, ROBUST_HUBER, ROBUST_TUKEY = 0, 1, 2
ROBUST_KINDS = {"none": ROBUST_NONE, "huber": ROBUST_HUBER, "tukey": ROBUST_TUKEY}

#: Layout of :attr:`NormalEquations.stats`.
STAT_N = 0          # points considered
STAT_VALID = 1      # points that projected inside the image (equations)
STAT_SSR = 2        # sum of squared residuals (unweighted, grey levels^2)
STAT_WSSR = 3       # sum of weighted squared residuals
STAT_WSUM = 4       # sum of weights
N_STATS = 5

#: Accumulator layout per part: 21 upper-triangle entries of the 6x6 block, then 6 of the vector.
_N_TRI = 21


# ---------------------------------------------------------------------------
# points


@dataclass
class PointSet:
    """Model points of one view at one pyramid level, grouped by part.

    Attributes:
        p_part: (N, 3) float64 points in their part's frame (m).
        ref: (N,) float64 reference grey level (frame t, this level).
        weight: (N,) float64 static weight (1, or less near region boundaries).
        part_start: (P + 1,) int64; points of part ``j`` are
            ``part_start[j]:part_start[j + 1]``.
        uv_ref: (N, 2) float64 pixel position at the reference pose (this level).
    """

    p_part: np.ndarray
    ref: np.ndarray
    weight: np.ndarray
    part_start: np.ndarray
    uv_ref: np.ndarray

    @property
    def n(self) -> int:
        return int(self.part_start[-1])

    @property
    def part(self) -> np.ndarray:
        """(N,) int64 part index of each point."""
        return np.repeat(np.arange(len(self.part_start) - 1), np.diff(self.part_start))

    def take(self, n_max: int, rng: np.random.Generator) -> "PointSet":
        """A random subset of at most ``n_max`` points (order by part kept)."""
        if self.n <= n_max:
            return self
        idx = np.sort(rng.choice(self.n, n_max, replace=False))
        part = self.part[idx]
        starts = np.searchsorted(part, np.arange(len(self.part_start)))
        return PointSet(self.p_part[idx], self.ref[idx], self.weight[idx], starts.astype(np.int64),
                        self.uv_ref[idx])


@njit(cache=True, fastmath=True, nogil=True)
def _bilinear1(img, u, v):
    """Bilinear sample of (h, w) ``img`` at (u, v), clamped to the image."""
    h, w = img.shape
    if u < 0.0:
        u = 0.0
    if v < 0.0:
        v = 0.0
    if u > w - 1.000001:
        u = w - 1.000001
    if v > h - 1.000001:
        v = h - 1.000001
    u0 = int(u)
    v0 = int(v)
    a = u - u0
    b = v - v0
    return ((1.0 - b) * ((1.0 - a) * img[v0, u0] + a * img[v0, u0 + 1])
            + b * ((1.0 - a) * img[v0 + 1, u0] + a * img[v0 + 1, u0 + 1]))


@njit(cache=True, fastmath=True, nogil=True)
def _row_spans(labels, lo, hi):
    """Per row the first and last column with a non-zero label (lo > hi: none); 8 pixels a word."""
    H, W = labels.shape
    nw = W // 8
    for v in range(H):
        row = labels[v]
        words = row[: nw * 8].view(np.uint64)
        first = -1
        last = -2
        for k in range(nw):
            if words[k] != 0:
                for u in range(8 * k, 8 * k + 8):
                    if row[u] != 0:
                        if first < 0:
                            first = u
                        last = u
        for u in range(nw * 8, W):
            if row[u] != 0:
                if first < 0:
                    first = u
                last = u
        lo[v] = first if first >= 0 else W
        hi[v] = last


@njit(cache=True, fastmath=True, nogil=True)
def _extract_kernel(labels, depth, lo, hi, stride, fx, fy, cx, cy, T_part_cam, active, ref_img,
                    boundary_weight, out_p, out_ref, out_w, out_uv, part_start):
    H, W = labels.shape
    P = T_part_cam.shape[0]
    off = stride // 2
    counts = np.zeros(P + 1, np.int64)
    for v in range(off, H, stride):
        if lo[v] > hi[v]:
            continue
        u0 = off + ((max(lo[v] - off, 0) + stride - 1) // stride) * stride
        for u in range(u0, hi[v] + 1, stride):
            lab = labels[v, u]
            if lab == 0 or lab > P:
                continue
            if not active[lab - 1] or depth[v, u] <= 0.0:
                continue
            counts[lab] += 1
    for j in range(P):
        counts[j + 1] += counts[j]
    for j in range(P + 1):
        part_start[j] = counts[j]
    fill = counts[:P].copy()
    s = 1.0 / stride
    for v in range(off, H, stride):
        if lo[v] > hi[v]:
            continue
        u0 = off + ((max(lo[v] - off, 0) + stride - 1) // stride) * stride
        for u in range(u0, hi[v] + 1, stride):
            lab = labels[v, u]
            if lab == 0 or lab > P:
                continue
            j = lab - 1
            z = depth[v, u]
            if not active[j] or z <= 0.0:
                continue
            k = fill[j]
            fill[j] += 1
            x = (u - cx) / fx * z
            y = (v - cy) / fy * z
            out_p[k, 0] = T_part_cam[j, 0, 0] * x + T_part_cam[j, 0, 1] * y + T_part_cam[j, 0, 2] * z + T_part_cam[j, 0, 3]
            out_p[k, 1] = T_part_cam[j, 1, 0] * x + T_part_cam[j, 1, 1] * y + T_part_cam[j, 1, 2] * z + T_part_cam[j, 1, 3]
            out_p[k, 2] = T_part_cam[j, 2, 0] * x + T_part_cam[j, 2, 1] * y + T_part_cam[j, 2, 2] * z + T_part_cam[j, 2, 3]
            ul = (u + 0.5) * s - 0.5
            vl = (v + 0.5) * s - 0.5
            out_uv[k, 0] = ul
            out_uv[k, 1] = vl
            out_ref[k] = _bilinear1(ref_img, ul, vl)
            # a pixel whose neighbours at one level pixel differ in label is on an
            # occlusion boundary or the outline: its intensity mixes surfaces
            bnd = (u - stride < 0 or u + stride >= W or v - stride < 0 or v + stride >= H)
            if not bnd:
                bnd = (labels[v, u - stride] != lab or labels[v, u + stride] != lab
                       or labels[v - stride, u] != lab or labels[v + stride, u] != lab)
            out_w[k] = boundary_weight if bnd else 1.0
    return counts[P]


def row_spans(labels: np.ndarray, out: tuple[np.ndarray, np.ndarray] | None = None):
    """(H, W) uint8 labels -> per row (lo, hi) int64 column span of the foreground (lo > hi: empty)."""
    H = labels.shape[0]
    lo, hi = out if out is not None else (np.empty(H, np.int64), np.empty(H, np.int64))
    _row_spans(np.ascontiguousarray(labels), lo, hi)
    return lo, hi


class PointBuffer:
    """Preallocated output of :func:`extract_points` for one view and level (no per-frame allocation)."""

    def __init__(self, size: tuple[int, int], stride: int, n_parts: int):
        w, h = size
        cap = ((w + stride - 1) // stride) * ((h + stride - 1) // stride)
        self.stride = stride
        self.p = np.zeros((cap, 3))
        self.ref = np.zeros(cap)
        self.w = np.zeros(cap)
        self.uv = np.zeros((cap, 2))
        self.part_start = np.zeros(n_parts + 1, np.int64)


def extract_points(labels: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                   T_world_part: np.ndarray, active: np.ndarray, ref_img: np.ndarray, stride: int,
                   boundary_weight: float, buf: PointBuffer | None = None, spans=None) -> PointSet:
    """Model points of one view from its render at the reference pose.

    Args:
        labels: (H, W) uint8 region image (0 background, ``j + 1`` part ``j``).
        depth: (H, W) float32 z (m), 0 background.
        K: (3, 3) pinhole intrinsics of the render (zero skew).
        T_world_cam: (4, 4) camera pose.
        T_world_part: (P, 4, 4) reference pose of the render.
        active: (P,) bool, parts with at least one column in their chain.
        ref_img: (h, w) float32 frame-t grey image at the pyramid level whose
            pixels are ``stride`` render pixels wide.
        stride: sample every ``stride``-th render pixel (``2**level``).
        boundary_weight: static weight of pixels on a region boundary.
        buf: optional preallocated buffers (the result aliases them).
        spans: optional :func:`row_spans` of ``labels`` (computed if None; share it between levels).

    Returns:
        A :class:`PointSet` (views into ``buf`` when given).
    """
    P = T_world_part.shape[0]
    if buf is None:
        buf = PointBuffer((labels.shape[1], labels.shape[0]), stride, P)
    T_part_cam = np.linalg.inv(T_world_part) @ T_world_cam
    lo, hi = row_spans(labels) if spans is None else spans
    n = _extract_kernel(labels, depth, lo, hi, int(stride), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                        float(K[1, 2]), np.ascontiguousarray(T_part_cam[:, :3, :]), active, ref_img,
                        float(boundary_weight), buf.p, buf.ref, buf.w, buf.uv, buf.part_start)
    return PointSet(buf.p[:n], buf.ref[:n], buf.w[:n], buf.part_start, buf.uv[:n])


# ---------------------------------------------------------------------------
# the fused builder


@njit(cache=True, fastmath=True)
def _robust_weight(kind, c, r):
    if kind == 1:  # Huber
        ar = abs(r)
        return 1.0 if ar <= c else c / ar
    if kind == 2:  # Tukey biweight
        if abs(r) >= c:
            return 0.0
        q = r / c
        q = 1.0 - q * q
        return q * q
    return 1.0


@njit(cache=True, fastmath=True, nogil=True, inline="always")
def image_row(gx, gy, u, v, iz, fx, fy, cx, cy, R_cw, Rw, px, py, pz):
    """The 6 columns of one part's twist (world translation, rotation about the part's origin) in the row
    of a residual that moves with the image gradient ``(gx, gy)`` at the projection ``(u, v)`` (``iz`` =
    1 / depth, intrinsics ``fx, fy, cx, cy``) of the part point ``(px, py, pz)``; ``R_cw`` (3, 3) the
    camera's rotation from world, ``Rw`` (4, 4) the part's ``T_world_part``.

    Returns ``(e0, e1, e2, m0, m1, m2)``: ``e = R_cw^T (d(u,v)/d p_cam)^T g`` (the paper's E_p in world
    axes) and the moment ``m = d x e`` of the arm ``d = R_world_part p_part``.
    """
    ecx = gx * fx * iz
    ecy = gy * fy * iz
    ecz = -(gx * (u - cx) + gy * (v - cy)) * iz
    e0 = R_cw[0, 0] * ecx + R_cw[1, 0] * ecy + R_cw[2, 0] * ecz
    e1 = R_cw[0, 1] * ecx + R_cw[1, 1] * ecy + R_cw[2, 1] * ecz
    e2 = R_cw[0, 2] * ecx + R_cw[1, 2] * ecy + R_cw[2, 2] * ecz
    dx = Rw[0, 0] * px + Rw[0, 1] * py + Rw[0, 2] * pz
    dy = Rw[1, 0] * px + Rw[1, 1] * py + Rw[1, 2] * pz
    dz = Rw[2, 0] * px + Rw[2, 1] * py + Rw[2, 2] * pz
    return e0, e1, e2, dy * e2 - dz * e1, dz * e0 - dx * e2, dx * e1 - dy * e0


@njit(cache=True, fastmath=True, nogil=True)
def _accumulate_kernel(p_part, ref, wstat, part_start, T_world_part, R_cw, t_cw, fx, fy, cx, cy,
                       stack, robust_kind, robust_c, do_matrix, photo_prior, vis_labels, vis_stride,
                       M, vec, stats, resid):
    """One view: residuals into ``resid`` and, when ``do_matrix``, blocks into M (P,6,6), vec (P,6).

    ``vis_stride > 0``: ``vis_labels`` is a region image of the view at (about) the
    current estimate, ``vis_stride`` of its pixels per level pixel; a point whose
    warped position shows another part there is occluded and left out.

    ``photo_prior > 0``: a brightness gain and offset of each part in this view are
    unknowns too, eliminated in place (Schur complement), damped by ``photo_prior``
    times their own diagonal.
    """
    h = stack.shape[0]
    w = stack.shape[1]
    umax = w - 1.0
    vmax = h - 1.0
    P = part_start.shape[0] - 1
    n_valid = 0
    ssr = 0.0
    wssr = 0.0
    wsum = 0.0
    for j in range(P):
        s0 = part_start[j]
        s1 = part_start[j + 1]
        if s1 <= s0:
            continue
        cj = robust_c[j]
        # T_cam_part = T_cam_world T_world_part, and R_world_part for the moment arm
        Rw = T_world_part[j]
        r00 = R_cw[0, 0] * Rw[0, 0] + R_cw[0, 1] * Rw[1, 0] + R_cw[0, 2] * Rw[2, 0]
        r01 = R_cw[0, 0] * Rw[0, 1] + R_cw[0, 1] * Rw[1, 1] + R_cw[0, 2] * Rw[2, 1]
        r02 = R_cw[0, 0] * Rw[0, 2] + R_cw[0, 1] * Rw[1, 2] + R_cw[0, 2] * Rw[2, 2]
        r10 = R_cw[1, 0] * Rw[0, 0] + R_cw[1, 1] * Rw[1, 0] + R_cw[1, 2] * Rw[2, 0]
        r11 = R_cw[1, 0] * Rw[0, 1] + R_cw[1, 1] * Rw[1, 1] + R_cw[1, 2] * Rw[2, 1]
        r12 = R_cw[1, 0] * Rw[0, 2] + R_cw[1, 1] * Rw[1, 2] + R_cw[1, 2] * Rw[2, 2]
        r20 = R_cw[2, 0] * Rw[0, 0] + R_cw[2, 1] * Rw[1, 0] + R_cw[2, 2] * Rw[2, 0]
        r21 = R_cw[2, 0] * Rw[0, 1] + R_cw[2, 1] * Rw[1, 1] + R_cw[2, 2] * Rw[2, 1]
        r22 = R_cw[2, 0] * Rw[0, 2] + R_cw[2, 1] * Rw[1, 2] + R_cw[2, 2] * Rw[2, 2]
        ox = Rw[0, 3]
        oy = Rw[1, 3]
        oz = Rw[2, 3]
        tx = R_cw[0, 0] * ox + R_cw[0, 1] * oy + R_cw[0, 2] * oz + t_cw[0]
        ty = R_cw[1, 0] * ox + R_cw[1, 1] * oy + R_cw[1, 2] * oz + t_cw[1]
        tz = R_cw[2, 0] * ox + R_cw[2, 1] * oy + R_cw[2, 2] * oz + t_cw[2]
        a00 = 0.0; a01 = 0.0; a02 = 0.0; a03 = 0.0; a04 = 0.0; a05 = 0.0  # noqa: E702
        a11 = 0.0; a12 = 0.0; a13 = 0.0; a14 = 0.0; a15 = 0.0  # noqa: E702
        a22 = 0.0; a23 = 0.0; a24 = 0.0; a25 = 0.0  # noqa: E702
        a33 = 0.0; a34 = 0.0; a35 = 0.0  # noqa: E702
        a44 = 0.0; a45 = 0.0; a55 = 0.0  # noqa: E702
        b0 = 0.0; b1 = 0.0; b2 = 0.0; b3 = 0.0; b4 = 0.0; b5 = 0.0  # noqa: E702
        # photometric unknowns (gain on ref, offset): S = sum om w z^T, Z = sum om z z^T, t = sum om z (-r)
        # with z = (-ref, -1)
        sa0 = 0.0; sa1 = 0.0; sa2 = 0.0; sa3 = 0.0; sa4 = 0.0; sa5 = 0.0  # noqa: E702
        sb0 = 0.0; sb1 = 0.0; sb2 = 0.0; sb3 = 0.0; sb4 = 0.0; sb5 = 0.0  # noqa: E702
        zaa = 0.0; zab = 0.0; zbb = 0.0; ta = 0.0; tb = 0.0  # noqa: E702
        for k in range(s0, s1):
            px = p_part[k, 0]
            py = p_part[k, 1]
            pz = p_part[k, 2]
            Z = r20 * px + r21 * py + r22 * pz + tz
            if Z <= MIN_Z:
                resid[k] = np.nan
                continue
            iz = 1.0 / Z
            X = r00 * px + r01 * py + r02 * pz + tx
            Y = r10 * px + r11 * py + r12 * pz + ty
            u = fx * X * iz + cx
            v = fy * Y * iz + cy
            if not (u >= 0.0 and u < umax and v >= 0.0 and v < vmax):
                resid[k] = np.nan
                continue
            if vis_stride > 0:
                uf = int((u + 0.5) * vis_stride)
                vf = int((v + 0.5) * vis_stride)
                if vf < vis_labels.shape[0] and uf < vis_labels.shape[1] and vis_labels[vf, uf] != j + 1:
                    resid[k] = np.nan
                    continue
            u0 = int(u)
            v0 = int(v)
            a = u - u0
            b = v - v0
            w00 = (1.0 - a) * (1.0 - b)
            w01 = a * (1.0 - b)
            w10 = (1.0 - a) * b
            w11 = a * b
            I = (w00 * stack[v0, u0, 0] + w01 * stack[v0, u0 + 1, 0]
                 + w10 * stack[v0 + 1, u0, 0] + w11 * stack[v0 + 1, u0 + 1, 0])
            r = I - ref[k]
            resid[k] = r
            n_valid += 1
            ssr += r * r
            om = wstat[k] * _robust_weight(robust_kind, cj, r)
            wssr += om * r * r
            wsum += om
            if not do_matrix or om == 0.0:
                continue
            gx = (w00 * stack[v0, u0, 1] + w01 * stack[v0, u0 + 1, 1]
                  + w10 * stack[v0 + 1, u0, 1] + w11 * stack[v0 + 1, u0 + 1, 1])
            gy = (w00 * stack[v0, u0, 2] + w01 * stack[v0, u0 + 1, 2]
                  + w10 * stack[v0 + 1, u0, 2] + w11 * stack[v0 + 1, u0 + 1, 2])
            e0, e1, e2, m0, m1, m2 = image_row(gx, gy, u, v, iz, fx, fy, cx, cy, R_cw, Rw, px, py, pz)
            oe0 = om * e0
            oe1 = om * e1
            oe2 = om * e2
            om0 = om * m0
            om1 = om * m1
            om2 = om * m2
            a00 += oe0 * e0; a01 += oe0 * e1; a02 += oe0 * e2  # noqa: E702
            a03 += oe0 * m0; a04 += oe0 * m1; a05 += oe0 * m2  # noqa: E702
            a11 += oe1 * e1; a12 += oe1 * e2; a13 += oe1 * m0  # noqa: E702
            a14 += oe1 * m1; a15 += oe1 * m2  # noqa: E702
            a22 += oe2 * e2; a23 += oe2 * m0; a24 += oe2 * m1; a25 += oe2 * m2  # noqa: E702
            a33 += om0 * m0; a34 += om0 * m1; a35 += om0 * m2  # noqa: E702
            a44 += om1 * m1; a45 += om1 * m2; a55 += om2 * m2  # noqa: E702
            nr = -r
            b0 += oe0 * nr; b1 += oe1 * nr; b2 += oe2 * nr  # noqa: E702
            b3 += om0 * nr; b4 += om1 * nr; b5 += om2 * nr  # noqa: E702
            if photo_prior > 0.0:
                za = -ref[k]
                sa0 += oe0 * za; sa1 += oe1 * za; sa2 += oe2 * za  # noqa: E702
                sa3 += om0 * za; sa4 += om1 * za; sa5 += om2 * za  # noqa: E702
                sb0 -= oe0; sb1 -= oe1; sb2 -= oe2; sb3 -= om0; sb4 -= om1; sb5 -= om2  # noqa: E702
                zaa += om * za * za
                zab -= om * za
                zbb += om
                ta += om * za * nr
                tb -= om * nr
        if do_matrix and photo_prior > 0.0 and zbb > 0.0:
            # eliminate the photometric unknowns: M -= S Z^-1 S^T, v -= S Z^-1 t
            d_aa = zaa * (1.0 + photo_prior)
            d_bb = zbb * (1.0 + photo_prior)
            det = d_aa * d_bb - zab * zab
            if det > 0.0:
                i_aa = d_bb / det
                i_bb = d_aa / det
                i_ab = -zab / det
                # Q = S Z^-1 (6 x 2)
                q0a = sa0 * i_aa + sb0 * i_ab; q0b = sa0 * i_ab + sb0 * i_bb  # noqa: E702
                q1a = sa1 * i_aa + sb1 * i_ab; q1b = sa1 * i_ab + sb1 * i_bb  # noqa: E702
                q2a = sa2 * i_aa + sb2 * i_ab; q2b = sa2 * i_ab + sb2 * i_bb  # noqa: E702
                q3a = sa3 * i_aa + sb3 * i_ab; q3b = sa3 * i_ab + sb3 * i_bb  # noqa: E702
                q4a = sa4 * i_aa + sb4 * i_ab; q4b = sa4 * i_ab + sb4 * i_bb  # noqa: E702
                q5a = sa5 * i_aa + sb5 * i_ab; q5b = sa5 * i_ab + sb5 * i_bb  # noqa: E702
                a00 -= q0a * sa0 + q0b * sb0; a01 -= q0a * sa1 + q0b * sb1; a02 -= q0a * sa2 + q0b * sb2  # noqa: E702
                a03 -= q0a * sa3 + q0b * sb3; a04 -= q0a * sa4 + q0b * sb4; a05 -= q0a * sa5 + q0b * sb5  # noqa: E702
                a11 -= q1a * sa1 + q1b * sb1; a12 -= q1a * sa2 + q1b * sb2; a13 -= q1a * sa3 + q1b * sb3  # noqa: E702
                a14 -= q1a * sa4 + q1b * sb4; a15 -= q1a * sa5 + q1b * sb5  # noqa: E702
                a22 -= q2a * sa2 + q2b * sb2; a23 -= q2a * sa3 + q2b * sb3  # noqa: E702
                a24 -= q2a * sa4 + q2b * sb4; a25 -= q2a * sa5 + q2b * sb5  # noqa: E702
                a33 -= q3a * sa3 + q3b * sb3; a34 -= q3a * sa4 + q3b * sb4; a35 -= q3a * sa5 + q3b * sb5  # noqa: E702
                a44 -= q4a * sa4 + q4b * sb4; a45 -= q4a * sa5 + q4b * sb5  # noqa: E702
                a55 -= q5a * sa5 + q5b * sb5
                b0 -= q0a * ta + q0b * tb; b1 -= q1a * ta + q1b * tb; b2 -= q2a * ta + q2b * tb  # noqa: E702
                b3 -= q3a * ta + q3b * tb; b4 -= q4a * ta + q4b * tb; b5 -= q5a * ta + q5b * tb  # noqa: E702
        if do_matrix:
            Mj = M[j]
            Mj[0, 0] += a00; Mj[0, 1] += a01; Mj[0, 2] += a02  # noqa: E702
            Mj[0, 3] += a03; Mj[0, 4] += a04; Mj[0, 5] += a05  # noqa: E702
            Mj[1, 1] += a11; Mj[1, 2] += a12; Mj[1, 3] += a13  # noqa: E702
            Mj[1, 4] += a14; Mj[1, 5] += a15  # noqa: E702
            Mj[2, 2] += a22; Mj[2, 3] += a23; Mj[2, 4] += a24; Mj[2, 5] += a25  # noqa: E702
            Mj[3, 3] += a33; Mj[3, 4] += a34; Mj[3, 5] += a35  # noqa: E702
            Mj[4, 4] += a44; Mj[4, 5] += a45; Mj[5, 5] += a55  # noqa: E702
            vj = vec[j]
            vj[0] += b0; vj[1] += b1; vj[2] += b2  # noqa: E702
            vj[3] += b3; vj[4] += b4; vj[5] += b5  # noqa: E702
    stats[0] += part_start[P] - part_start[0]
    stats[1] += n_valid
    stats[2] += ssr
    stats[3] += wssr
    stats[4] += wsum


@njit(cache=True, fastmath=True, nogil=True)
def _assemble_kernel(M, vec, T_world_part, col_part, col_code, chain_tab, chain_len, H, g):
    """H += sum_j C_j^T M_j C_j, g += sum_j C_j^T vec_j over each part's chain columns.

    Only the upper triangle of each M_j is read (the kernel fills only that).
    """
    P = M.shape[0]
    Lmax = chain_tab.shape[1]
    C = np.zeros((Lmax, 6))
    B = np.zeros((Lmax, 6))
    S = np.zeros((6, 6))
    for j in range(P):
        L = chain_len[j]
        if L == 0:
            continue
        tr = M[j, 0, 0] + M[j, 1, 1] + M[j, 2, 2] + M[j, 3, 3] + M[j, 4, 4] + M[j, 5, 5]
        if tr == 0.0:
            continue
        for a in range(6):
            for b in range(a, 6):
                S[a, b] = M[j, a, b]
                S[b, a] = M[j, a, b]
        ojx = T_world_part[j, 0, 3]
        ojy = T_world_part[j, 1, 3]
        ojz = T_world_part[j, 2, 3]
        for i in range(L):
            k = chain_tab[j, i]
            pa = col_part[k]
            c = col_code[k]
            if c < 3:
                C[i, 0] = T_world_part[pa, 0, c]
                C[i, 1] = T_world_part[pa, 1, c]
                C[i, 2] = T_world_part[pa, 2, c]
                C[i, 3] = 0.0
                C[i, 4] = 0.0
                C[i, 5] = 0.0
            else:
                ax = T_world_part[pa, 0, c - 3]
                ay = T_world_part[pa, 1, c - 3]
                az = T_world_part[pa, 2, c - 3]
                dx = ojx - T_world_part[pa, 0, 3]
                dy = ojy - T_world_part[pa, 1, 3]
                dz = ojz - T_world_part[pa, 2, 3]
                # a x (o_j - o_k)
                C[i, 0] = ay * dz - az * dy
                C[i, 1] = az * dx - ax * dz
                C[i, 2] = ax * dy - ay * dx
                C[i, 3] = ax
                C[i, 4] = ay
                C[i, 5] = az
        for i in range(L):
            for b in range(6):
                acc = 0.0
                for a in range(6):
                    acc += C[i, a] * S[a, b]
                B[i, b] = acc
        for i in range(L):
            ki = chain_tab[j, i]
            acc = 0.0
            for a in range(6):
                acc += C[i, a] * vec[j, a]
            g[ki] += acc
            for l in range(L):
                kl = chain_tab[j, l]
                acc = 0.0
                for a in range(6):
                    acc += B[i, a] * C[l, a]
                H[ki, kl] += acc


class Columns:
    """The motion-vector layout as flat arrays for the kernels.

    Attributes:
        n: number of columns.
        part, code: (n,) int64 part index and dof code (0..5 = tx..rz) per column.
        chain_tab: (P, Lmax) int64 columns of each part's chain (padded -1).
        chain_len: (P,) int64.
        active: (P,) bool, parts whose points have any non-zero column.
        is_trans: (n,) bool translation columns.
    """

    def __init__(self, body: Body):
        lay = body.layout
        self.n = lay.n
        self.part, self.code = lay.column_arrays()
        self.chain_tab, self.chain_len = lay.chain_table()
        self.active = self.chain_len > 0
        self.is_trans = self.code < 3
        self.labels = list(lay.labels)


class NormalEquations:
    """One iteration's stacked least-squares system ``H Phi = g`` (all views, all terms).

    Attributes:
        M: (P, 6, 6) per-part point blocks (upper triangle filled by the kernel).
        v: (P, 6) per-part point vectors.
        H: (n, n) dense terms added directly (priors, limits) and, after
            :meth:`finish`, the whole normal matrix.
        g: (n,) right-hand side, likewise.
        stats: (N_STATS,) counters, see ``STAT_*``.
    """

    def __init__(self, n_parts: int, n: int):
        self.M = np.zeros((n_parts, 6, 6))
        self.v = np.zeros((n_parts, 6))
        self.H = np.zeros((n, n))
        self.g = np.zeros(n)
        self.stats = np.zeros(N_STATS)
        self.cost_extra = 0.0

    def reset(self) -> None:
        self.M[:] = 0.0
        self.v[:] = 0.0
        self.H[:] = 0.0
        self.g[:] = 0.0
        self.stats[:] = 0.0
        self.cost_extra = 0.0

    def add_rows(self, cols: np.ndarray, A: np.ndarray, b: np.ndarray, weight: float | np.ndarray = 1.0) -> None:
        """Add dense rows ``A Phi[cols] = b`` (A: (m, c), b: (m,)) with weights (scalar or (m,))."""
        w = np.broadcast_to(np.asarray(weight, float), b.shape)
        Aw = A * w[:, None]
        self.H[np.ix_(cols, cols)] += Aw.T @ A
        self.g[cols] += Aw.T @ b
        self.cost_extra += float(np.sum(w * b * b))

    def add_diagonal(self, d: np.ndarray) -> None:
        """Add ``diag(d)`` (n,) to H (a prior towards zero increment)."""
        self.H[np.diag_indices_from(self.H)] += d

    def finish(self, T_world_part: np.ndarray, cols: Columns) -> tuple[np.ndarray, np.ndarray]:
        """Scatter the part blocks into ``H``/``g`` and return them ((n, n), (n,))."""
        _assemble_kernel(self.M, self.v, np.ascontiguousarray(T_world_part), cols.part, cols.code,
                         cols.chain_tab, cols.chain_len, self.H, self.g)
        return self.H, self.g

    @property
    def n_equations(self) -> int:
        return int(self.stats[STAT_VALID])

    @property
    def rms(self) -> float:
        """RMS residual (grey levels) over the valid points accumulated so far."""
        n = self.stats[STAT_VALID]
        return float(np.sqrt(self.stats[STAT_SSR] / n)) if n > 0 else float("nan")


def accumulate(ne: NormalEquations, pts: PointSet, T_world_part: np.ndarray, T_cam_world: np.ndarray,
               K: np.ndarray, stack: np.ndarray, robust_kind: int, robust_c,
               resid: np.ndarray, do_matrix: bool = True, photo_prior: float = 0.0,
               vis_labels: np.ndarray | None = None, vis_stride: int = 0) -> None:
    """Add one view's brightness-constancy equations to ``ne`` (fused numba pass).

    Args:
        pts: the view's model points at this level.
        T_world_part: (P, 4, 4) current estimate.
        T_cam_world: (4, 4) of the view.
        K: (3, 3) pinhole intrinsics of the level.
        stack: (h, w, 3) float32: next image, its x and y gradients.
        robust_kind, robust_c: ``ROBUST_*`` and its threshold (grey levels): a
            number, or (P,) one per part.
        resid: (>= N,) float64 output, the residual of each point (NaN where
            the point left the image).
        do_matrix: False computes residuals and stats only.
        photo_prior: > 0 makes a brightness gain and offset of each part in this view
            unknowns of the same least squares (eliminated, never returned), damped by
            this fraction of their own diagonal; 0 = brightness constancy as in the paper.
        vis_labels, vis_stride: optional (H, W) uint8 region image of the view at the
            current estimate and its pixels per level pixel (``2**level``): points whose
            warped position shows another part are occluded and dropped.
    """
    _accumulate_kernel(pts.p_part, pts.ref, pts.weight, pts.part_start, T_world_part,
                       T_cam_world[:3, :3], T_cam_world[:3, 3], float(K[0, 0]), float(K[1, 1]),
                       float(K[0, 2]), float(K[1, 2]), stack, int(robust_kind), _per_part(robust_c, len(pts.part_start) - 1),
                       bool(do_matrix), float(photo_prior),
                       _NO_LABELS if vis_labels is None else vis_labels, 0 if vis_labels is None else int(vis_stride),
                       ne.M, ne.v, ne.stats, resid)


_NO_LABELS = np.zeros((1, 1), np.uint8)


def _per_part(c, P: int) -> np.ndarray:
    a = np.asarray(c, dtype=np.float64)
    if a.ndim == 0:
        return np.full(P, float(a))
    if a.shape != (P,):
        raise ValueError(f"robust_c: expected a number or ({P},), got shape {a.shape}")
    return np.ascontiguousarray(a)


def make_stack(image: np.ndarray, gx: np.ndarray, gy: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(h, w) x 3 -> (h, w, 3) float32 interleaved (image, gx, gy) for the kernel's locality."""
    h, w = image.shape
    if out is None:
        out = np.empty((h, w, 3), np.float32)
    out[:, :, 0] = image
    out[:, :, 1] = gx
    out[:, :, 2] = gy
    return out


@njit(cache=True, nogil=True)
def abs_median(r: np.ndarray) -> float:
    """Median of ``|r|`` over the finite entries of ``r`` (N,), NaN when there are none.

    The value of ``np.median(np.abs(r)[np.isfinite(r)])`` bit for bit (tested), without its
    temporaries; ``r`` is overwritten (a scratch copy).
    """
    m = 0
    for i in range(r.size):
        x = r[i]
        if np.isfinite(x):
            r[m] = abs(x)
            m += 1
    if m == 0:
        return np.nan
    return np.median(r[:m])


# ---------------------------------------------------------------------------
# the numpy reference (same computation, rows by broadcasting, A.T @ A by BLAS)


def robust_weights(kind: int, c: float, r: np.ndarray) -> np.ndarray:
    """Vectorised robust weights of residuals ``r`` (N,)."""
    ar = np.abs(r)
    if kind == ROBUST_HUBER:
        return np.where(ar <= c, 1.0, c / np.maximum(ar, 1e-300))
    if kind == ROBUST_TUKEY:
        q = 1.0 - (r / c) ** 2
        return np.where(ar < c, q * q, 0.0)
    return np.ones_like(r)


def reference_rows(cols: Columns, pts: PointSet, T_world_part: np.ndarray, T_cam_world: np.ndarray,
                   K: np.ndarray, image: np.ndarray, gx: np.ndarray, gy: np.ndarray):
    """The rows of the view's equations, explicitly (numpy).

    Returns:
        A: (N_valid, n) rows, r: (N_valid,) residuals (equation ``A Phi = -r``),
        valid: (N,) bool mask of the points that gave a row.
    """
    from .imageops import bilinear

    part = pts.part
    Rw = T_world_part[part, :3, :3]                               # (N, 3, 3)
    d = np.einsum("nij,nj->ni", Rw, pts.p_part)                   # p_world - o_part
    p_w = d + T_world_part[part, :3, 3]
    R_cw, t_cw = T_cam_world[:3, :3], T_cam_world[:3, 3]
    p_c = p_w @ R_cw.T + t_cw
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    h, w = image.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        Z = p_c[:, 2]
        u = fx * p_c[:, 0] / Z + cx
        v = fy * p_c[:, 1] / Z + cy
        valid = (Z > MIN_Z) & (u >= 0) & (u < w - 1.0) & (v >= 0) & (v < h - 1.0)
    u, v, Z, p_w, p_c, part = u[valid], v[valid], Z[valid], p_w[valid], p_c[valid], part[valid]
    I = bilinear(image, u, v)
    Gx = bilinear(gx, u, v)
    Gy = bilinear(gy, u, v)
    r = I - pts.ref[valid]
    # e_world = R_world_cam (d(u,v)/d p_cam)^T g
    e_c = np.stack([Gx * fx / Z, Gy * fy / Z, -(Gx * (u - cx) + Gy * (v - cy)) / Z], axis=1)
    e_w = e_c @ R_cw
    # columns: translation along R_a[:, c]; rotation about R_a[:, c-3] through o_a
    axes = T_world_part[cols.part, :3, np.where(cols.code < 3, cols.code, cols.code - 3)]  # (n, 3)
    origins = T_world_part[cols.part, :3, 3]                                            # (n, 3)
    m_w = np.cross(p_w, e_w)                                      # (N, 3)
    # rot: e.(a x (p - o)) = e.(o x a) + a.(p x e);  trans: e.a
    C6 = np.zeros((cols.n, 6))
    C6[:, :3] = np.where(cols.is_trans[:, None], axes, np.cross(origins, axes))
    C6[:, 3:] = np.where(cols.is_trans[:, None], 0.0, axes)
    A = np.concatenate([e_w, m_w], axis=1) @ C6.T                # (N, n)
    member = np.zeros((len(cols.chain_len), cols.n), bool)
    for j in range(len(cols.chain_len)):
        member[j, cols.chain_tab[j, : cols.chain_len[j]]] = True
    A *= member[part]
    return A, r, valid


def reference_normal_equations(cols: Columns, pts: PointSet, T_world_part: np.ndarray,
                               T_cam_world: np.ndarray, K: np.ndarray, image: np.ndarray,
                               gx: np.ndarray, gy: np.ndarray, robust_kind: int = ROBUST_NONE,
                               robust_c=1.0, photo_prior: float = 0.0):
    """Numpy reference of one view's normal equations: ((n, n) H, (n,) g, (N,) residuals).

    With ``photo_prior > 0`` the rows get two more columns per part (the gain and
    offset of that part's brightness in this view), the augmented normal
    equations are damped on those and the photometric block is eliminated.
    """
    A, r, valid = reference_rows(cols, pts, T_world_part, T_cam_world, K, image, gx, gy)
    P = len(pts.part_start) - 1
    part = pts.part[valid]
    c = _per_part(robust_c, P)[part]
    om = pts.weight[valid] * robust_weights(robust_kind, c, r)
    if photo_prior > 0:
        Z = np.zeros((len(r), 2 * P))
        Z[np.arange(len(r)), 2 * part] = -pts.ref[valid]
        Z[np.arange(len(r)), 2 * part + 1] = -1.0
        A = np.concatenate([A, Z], axis=1)
    As = A * np.sqrt(om)[:, None]
    H = As.T @ As          # symmetric rank-k update (BLAS syrk)
    g = A.T @ (om * -r)
    if photo_prior > 0:
        n = cols.n
        Hzz = H[n:, n:] + np.diag(photo_prior * np.diag(H[n:, n:]))
        keep = np.diag(Hzz) > 0
        Hxz = H[:n, n:][:, keep]
        sol = np.linalg.solve(Hzz[np.ix_(keep, keep)], np.concatenate([Hxz.T, g[n:][keep, None]], axis=1))
        H = H[:n, :n] - Hxz @ sol[:, :n]
        g = g[:n] - Hxz @ sol[:, n]
    res = np.full(pts.n, np.nan)
    res[valid] = r
    return H, g, res
