"""Fit-init's outline and coverage residuals of one region in one view, in numba.

The fast path of :func:`mvtrack.fitresiduals._silhouette_terms` (which stays as the
plain numpy reference, and the tests hold the two together): one pass over the
region's box finds its outline pixels, the target pixels it leaves uncovered and
its own pixels in raster order; a second computes each sampled pixel's residual,
3D point and world gradient without the intermediate arrays of the numpy code.
The nearest region pixel of an uncovered one comes from OpenCV's distance
transform with labels in both paths (the same labels, so the same pixels).

A key-frame re-fit evaluates these terms about 25 times per view; the numpy
version spent most of its 0.5 ms a view on the calls between its array
operations.

Compiled without ``fastmath``: the arithmetic is the reference's, operation for
operation, and the rotations into world axes are the reference's own numpy
products, so the results are equal bit for bit (a re-fit's outcome can hinge on
the last bit: long runs are chaotic).
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def region_pixels(model, fg, top, bottom, left, right):
    """Outline, uncovered and region pixels of a region, each in raster order.

    Args:
        model: (h, w) bool region; fg: (h, w) bool target.
        top, bottom, left, right: whether that edge of the box is the image's border
            (region pixels on it are not outline pixels).

    Returns:
        ``(ov, ou, qv, qu, mv, mu)`` (N,) int64 rows and columns: outline pixels (a region
        pixel with a 4-neighbour outside the region; beyond the box counts as inside),
        target pixels outside the region, region pixels.
    """
    h, w = model.shape
    n_model = 0
    n_unc = 0
    for y in range(h):
        for x in range(w):
            if model[y, x]:
                n_model += 1
            elif fg[y, x]:
                n_unc += 1
    ov = np.empty(n_model, np.int64)
    ou = np.empty(n_model, np.int64)
    mv = np.empty(n_model, np.int64)
    mu = np.empty(n_model, np.int64)
    qv = np.empty(n_unc, np.int64)
    qu = np.empty(n_unc, np.int64)
    no = 0
    nm = 0
    nq = 0
    for y in range(h):
        for x in range(w):
            if not model[y, x]:
                if fg[y, x]:
                    qv[nq] = y
                    qu[nq] = x
                    nq += 1
                continue
            mv[nm] = y
            mu[nm] = x
            nm += 1
            edge = (y > 0 and not model[y - 1, x]) or (y < h - 1 and not model[y + 1, x]) \
                or (x > 0 and not model[y, x - 1]) or (x < w - 1 and not model[y, x + 1])
            if not edge:
                continue
            if (top and y == 0) or (bottom and y == h - 1) or (left and x == 0) or (right and x == w - 1):
                continue
            ov[no] = y
            ou[no] = x
            no += 1
    return ov[:no], ou[:no], qv, qu, mv, mu


@njit(cache=True, nogil=True)
def _point(K, u, v, z, g_img_u, g_img_v, p_cam, g_cam, i):
    """Pixel ``(u, v)`` at depth ``z`` -> camera point; image gradient -> camera-frame gradient
    (row i; the reference's operations in its order, see :func:`mvtrack.fitresiduals._world_gradient`)."""
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    pc0 = x * z
    pc1 = y * z
    p_cam[i, 0] = pc0
    p_cam[i, 1] = pc1
    p_cam[i, 2] = z
    iz = 1.0 / z
    xn = pc0 * iz
    yn = pc1 * iz
    g_cam[i, 0] = g_img_u * K[0, 0] * iz
    g_cam[i, 1] = (g_img_u * K[0, 1] + g_img_v * K[1, 1]) * iz
    g_cam[i, 2] = -(g_img_u * (K[0, 0] * xn + K[0, 1] * yn) + g_img_v * K[1, 1] * yn) * iz


@njit(cache=True, nogil=True)
def outline_rows(vv, uu, labels, depth, sdf, sdf_gx, sdf_gy, K, u0, v0):
    """Outline residuals of the pixels ``(vv, uu)`` of the box at offset ``(u0, v0)``.

    Returns:
        ``(r (N,), part (N,), p_cam (N, 3), g_cam (N, 3))``: ``sdf + 1/2``, the part index
        (label - 1), the back-projected point and ``d r / d p_cam``, in camera coordinates.
    """
    n = len(vv)
    r = np.empty(n)
    part = np.empty(n, np.int64)
    p_cam = np.empty((n, 3))
    g_cam = np.empty((n, 3))
    for i in range(n):
        y, x = vv[i], uu[i]
        part[i] = np.int64(labels[y, x]) - 1
        r[i] = np.float64(sdf[y, x]) + 0.5
        _point(K, np.float64(x + u0), np.float64(y + v0), np.float64(depth[y, x]),
               np.float64(sdf_gx[y, x]), np.float64(sdf_gy[y, x]), p_cam, g_cam, i)
    return r, part, p_cam, g_cam


@njit(cache=True, nogil=True)
def coverage_rows(qv, qu, lab, mv, mu, labels, depth, K, u0, v0):
    """Coverage residuals of the uncovered pixels ``(qv, qu)``: the distance to the nearest
    region pixel (``lab``: OpenCV's pixel labels of the distance transform of the region's
    complement, label k = the k-th region pixel ``(mv, mu)`` in raster order), whose point
    moves towards the pixel.

    Returns:
        ``(dist (N,), part (N,), p_cam (N, 3), g_cam (N, 3))``.
    """
    n = len(qv)
    dist = np.empty(n)
    part = np.empty(n, np.int64)
    p_cam = np.empty((n, 3))
    g_cam = np.empty((n, 3))
    for i in range(n):
        k = np.int64(lab[qv[i], qu[i]]) - 1
        y, x = mv[k], mu[k]
        d0 = np.float64(qu[i] - x)
        d1 = np.float64(qv[i] - y)
        dd = np.sqrt(d0 * d0 + d1 * d1)
        dist[i] = dd
        s = max(dd, 1e-9)
        part[i] = np.int64(labels[y, x]) - 1
        _point(K, np.float64(x + u0), np.float64(y + v0), np.float64(depth[y, x]), -(d0 / s), -(d1 / s),
               p_cam, g_cam, i)
    return dist, part, p_cam, g_cam


def silhouette_terms(cam, model: np.ndarray, labels: np.ndarray, depth: np.ndarray, fg: np.ndarray,
                     sdf: np.ndarray, sdf_gx: np.ndarray, sdf_gy: np.ndarray, outline_weight: float,
                     coverage_weight: float, scale_px: float, offset: tuple[int, int] = (0, 0),
                     border: tuple[bool, bool, bool, bool] = (True,) * 4) -> list[tuple]:
    """:func:`mvtrack.fitresiduals._silhouette_terms` (same arguments and chunks), in numba."""
    from . import fitresiduals
    from .fitresiduals import _stride_sample

    u0, v0 = offset
    K = np.ascontiguousarray(cam.K, float)
    R = cam.R_world_cam
    ov, ou, qv, qu, mv, mu = region_pixels(model, fg, *border)
    chunks = []
    if len(ou) and outline_weight > 0:
        idx, sw = _stride_sample(len(ou), fitresiduals.MAX_OUTLINE_PER_VIEW)
        r, part, pc, gc = outline_rows(ov[idx], ou[idx], labels, depth, sdf, sdf_gx, sdf_gy, K, u0, v0)
        chunks.append((r, np.full(len(r), outline_weight * sw), part, cam.cam_to_world(pc), gc @ R.T,
                       np.full(len(r), scale_px)))
    if len(qu) and len(mu) and coverage_weight > 0:
        idx, sw = _stride_sample(len(qu), fitresiduals.MAX_COVERAGE_PER_VIEW)
        _, lab = cv2.distanceTransformWithLabels((~model).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
        dist, part, pc, gc = coverage_rows(qv[idx], qu[idx], lab, mv, mu, labels, depth, K, u0, v0)
        chunks.append((dist, np.full(len(dist), coverage_weight * sw), part, cam.cam_to_world(pc), gc @ R.T,
                       np.full(len(dist), scale_px)))
    return chunks
