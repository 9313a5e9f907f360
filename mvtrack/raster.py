"""A numba z-buffer rasteriser of the body meshes: region (label) and depth images.

Pure functions, no global state. One call renders one view:
:func:`render_view` transforms the part meshes into the camera frame, clips
every triangle at the near plane, and scan-converts it into a label image and a
depth image.

Conventions (CONVENTIONS.md section 1):

- OpenCV camera axes (x right, y down, z forward), pinhole ``K`` only (no
  distortion: the tracker works on undistorted views).
- A pixel is sampled at its centre; the centre of pixel ``(row, col)`` is the
  image point ``(u, v) = (col, row)``.
- Labels: ``0`` background, ``j + 1`` for part ``j``. Depth: z along the optical
  axis in metres, ``0`` for background.

How it works:

- Vertices are snapped to a fixed-point grid of ``1 / SUBPIXEL`` pixel and the
  edge functions are evaluated exactly in int64, so a pixel on an edge shared by
  two triangles is drawn by exactly one of them (top-left fill rule: a pixel
  centre on an edge belongs to the triangle if that edge is a left edge, or a
  horizontal top edge; the rule OpenGL rasterisers use).
- Depth is interpolated perspective-correctly: ``1 / z`` is affine in screen
  space; its plane through the (unsnapped) projected vertices is evaluated at
  each pixel centre and inverted; the z-buffer holds ``1 / z`` (larger is
  nearer; ties keep the triangle drawn first).
- Triangles are clipped at ``z = near`` (a polygon of up to four vertices, drawn
  as a fan), so geometry behind the camera never appears.
- With ``cull_back`` a triangle whose vertices appear clockwise from the camera
  (its outward normal, by the right-hand rule, points away) is skipped. In
  image coordinates (v down) a front face has a negative signed area.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Fixed-point sub-pixel resolution of snapped vertices (bits): 1/256 px, as
#: GPU rasterisers use; silhouettes move by at most 1/512 px.
SUBPIXEL_BITS = 8
SUBPIXEL = 1 << SUBPIXEL_BITS
#: Triangles with a projected vertex further than this from the image origin
#: (pixels) are dropped, keeping the int64 edge functions exact. With a near
#: plane of centimetres only geometry hundreds of metres to the side reaches it.
MAX_SCREEN_COORD = float(1 << 22)
#: Default near plane (m): triangles are clipped at z = near.
DEFAULT_NEAR = 0.05


@njit(cache=True, nogil=True, fastmath=True)
def _snap(u):
    """Pixel coordinate -> int64 fixed point (1/SUBPIXEL px)."""
    return np.int64(np.round(u * SUBPIXEL))


@njit(cache=True, nogil=True, fastmath=True)
def _draw_triangle(x0, y0, u0, v0, w0, x1, y1, u1, v1, w1, x2, y2, u2, v2, w2,
                   label, cull_back, labels, invz):
    """Scan-convert one projected triangle.

    ``u*, v*``: pixel coordinates of the vertices (float); ``x*, y*``: the same
    snapped by :func:`_snap`; ``w*``: their 1/z. Coverage uses the snapped
    vertices (exact integer edge functions); depth is the exact plane of 1/z
    through the unsnapped vertices, clamped to the vertices' range. Writes
    ``labels`` (H, W) uint8 and ``invz`` (H, W) float32 in place.
    """
    area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
    if area == 0:
        return
    if area > 0:  # clockwise from the camera: a back face
        if cull_back:
            return
    else:  # make the orientation positive for the inside test
        x1, y1, x2, y2 = x2, y2, x1, y1
    H, W = labels.shape
    # bounding box in pixel indices (pixel i has its centre at i * SUBPIXEL)
    xmin = max(min(x0, x1, x2), 0)
    xmax = min(max(x0, x1, x2), (W - 1) * SUBPIXEL)
    ymin = max(min(y0, y1, y2), 0)
    ymax = min(max(y0, y1, y2), (H - 1) * SUBPIXEL)
    if xmin > xmax or ymin > ymax:
        return
    ix0 = -((-xmin) // SUBPIXEL)  # ceil
    ix1 = xmax // SUBPIXEL
    iy0 = -((-ymin) // SUBPIXEL)
    iy1 = ymax // SUBPIXEL
    if ix0 > ix1 or iy0 > iy1:
        return
    # 1/z is affine in screen space: w(u, v) = w0 + gu (u - u0) + gv (v - v0)
    du1 = u1 - u0
    dv1 = v1 - v0
    du2 = u2 - u0
    dv2 = v2 - v0
    det = du1 * dv2 - dv1 * du2
    if det == 0.0:
        return
    gu = ((w1 - w0) * dv2 - (w2 - w0) * dv1) / det
    gv = ((w2 - w0) * du1 - (w1 - w0) * du2) / det
    wmin = min(w0, w1, w2)
    wmax = max(w0, w1, w2)
    # edge k is opposite vertex k: E_k(p) = A_k (px - x) + B_k (py - y), inward normal (A_k, B_k)
    a0 = -(y2 - y1)
    b0 = x2 - x1
    a1 = -(y0 - y2)
    b1 = x0 - x2
    a2 = -(y1 - y0)
    b2 = x1 - x0
    # top-left rule: a pixel centre exactly on an edge is inside only if the
    # edge's inward normal points right, or down for a horizontal edge
    t0 = 0 if (a0 > 0 or (a0 == 0 and b0 > 0)) else 1
    t1 = 0 if (a1 > 0 or (a1 == 0 and b1 > 0)) else 1
    t2 = 0 if (a2 > 0 or (a2 == 0 and b2 > 0)) else 1
    # per row, the run of pixel columns inside all three edges, found exactly
    # from the integer edge functions: E_k(ix) = e_k + A_k (ix - ix0) >= t_k
    s0 = a0 * SUBPIXEL
    s1 = a1 * SUBPIXEL
    s2 = a2 * SUBPIXEL
    px0 = ix0 * SUBPIXEL
    n = ix1 - ix0
    for iy in range(iy0, iy1 + 1):
        py = iy * SUBPIXEL
        e0 = a0 * (px0 - x1) + b0 * (py - y1) - t0
        e1 = a1 * (px0 - x2) + b1 * (py - y2) - t1
        e2 = a2 * (px0 - x0) + b2 * (py - y0) - t2
        lo = _span_lo(e0, s0, 0)
        lo = _span_lo(e1, s1, lo)
        lo = _span_lo(e2, s2, lo)
        hi = _span_hi(e0, s0, n)
        hi = _span_hi(e1, s1, hi)
        hi = _span_hi(e2, s2, hi)
        if lo > hi:
            continue
        zrow = invz[iy]
        lrow = labels[iy]
        wrow = w0 + gu * (ix0 - u0) + gv * (iy - v0)
        for d in range(lo, hi + 1):
            w = min(max(wrow + gu * d, wmin), wmax)
            iz = np.float32(w)
            ix = ix0 + d
            if iz > zrow[ix]:
                zrow[ix] = iz
                lrow[ix] = label


@njit(cache=True, nogil=True, fastmath=True)
def _span_lo(e, step, lo):
    """Smallest d >= lo with e + step * d >= 0 (any d when step == 0 and e >= 0)."""
    if step > 0:
        if e < 0:
            return max(lo, -(e // step))  # ceil(-e / step)
        return lo
    if step == 0 and e < 0:
        return np.int64(1) << 62  # empty
    return lo


@njit(cache=True, nogil=True, fastmath=True)
def _span_hi(e, step, hi):
    """Largest d <= hi with e + step * d >= 0."""
    if step < 0:
        if e < 0:
            return np.int64(-1)
        return min(hi, e // (-step))
    return hi


@njit(cache=True, nogil=True, fastmath=True)
def _project_draw(ax, ay, az, bx, by, bz, cx_, cy_, cz, K, label, cull_back, labels, invz):
    """Project a triangle with every vertex at z >= near and draw it."""
    fx = K[0, 0]
    s = K[0, 1]
    ppx = K[0, 2]
    fy = K[1, 1]
    ppy = K[1, 2]
    ua = (fx * ax + s * ay) / az + ppx
    va = fy * ay / az + ppy
    ub = (fx * bx + s * by) / bz + ppx
    vb = fy * by / bz + ppy
    uc = (fx * cx_ + s * cy_) / cz + ppx
    vc = fy * cy_ / cz + ppy
    lim = MAX_SCREEN_COORD
    if (abs(ua) > lim or abs(va) > lim or abs(ub) > lim or abs(vb) > lim
            or abs(uc) > lim or abs(vc) > lim):
        return
    _draw_triangle(_snap(ua), _snap(va), ua, va, 1.0 / az, _snap(ub), _snap(vb), ub, vb, 1.0 / bz,
                   _snap(uc), _snap(vc), uc, vc, 1.0 / cz, label, cull_back, labels, invz)


@njit(cache=True, nogil=True, fastmath=True)
def _clip_draw(p, i0, i1, i2, near, K, label, cull_back, labels, invz):
    """Clip triangle ``(p[i0], p[i1], p[i2])`` (camera frame) at z = near, draw it."""
    ax, ay, az = p[i0, 0], p[i0, 1], p[i0, 2]
    bx, by, bz = p[i1, 0], p[i1, 1], p[i1, 2]
    cx_, cy_, cz = p[i2, 0], p[i2, 1], p[i2, 2]
    n_behind = (az < near) + (bz < near) + (cz < near)
    if n_behind == 0:
        _project_draw(ax, ay, az, bx, by, bz, cx_, cy_, cz, K, label, cull_back, labels, invz)
        return
    if n_behind == 3:
        return
    # rotate (keeping the winding) so that vertex a is the odd one out:
    # behind when one is behind, in front when two are
    odd_behind = n_behind == 1
    for _ in range(2):
        if (az < near) == odd_behind:
            break
        ax, ay, az, bx, by, bz, cx_, cy_, cz = bx, by, bz, cx_, cy_, cz, ax, ay, az
    # points where edges a-b and c-a cross the near plane
    tab = (near - az) / (bz - az)
    abx = ax + tab * (bx - ax)
    aby = ay + tab * (by - ay)
    tca = (near - cz) / (az - cz)
    cax = cx_ + tca * (ax - cx_)
    cay = cy_ + tca * (ay - cy_)
    if odd_behind:  # quad (ab, b, c, ca) as a fan
        _project_draw(abx, aby, near, bx, by, bz, cx_, cy_, cz, K, label, cull_back, labels, invz)
        _project_draw(abx, aby, near, cx_, cy_, cz, cax, cay, near, K, label, cull_back, labels, invz)
    else:  # triangle (a, ab, ca)
        _project_draw(ax, ay, az, abx, aby, near, cax, cay, near, K, label, cull_back, labels, invz)


@njit(cache=True, nogil=True, fastmath=True)
def render_view(vertices, vertex_part, faces, face_label, T_cam_part, K, width, height,
                near, cull_back):
    """Render the label and depth image of one view.

    Args:
        vertices: (V, 3) float64 mesh vertices, each in its part's frame.
        vertex_part: (V,) int64 part index of each vertex.
        faces: (F, 3) int64 vertex indices (winding counter-clockwise seen from
            outside when ``cull_back``).
        face_label: (F,) uint8 label drawn for each face (part index + 1).
        T_cam_part: (P, 4, 4) float64 pose of every part in the camera frame.
        K: (3, 3) float64 pinhole intrinsics (OpenCV pixels).
        width, height: image size in pixels.
        near: near plane (m), > 0.
        cull_back: skip back faces (closed, outward-oriented meshes only).

    Returns:
        labels (H, W) uint8 and depth (H, W) float32 (z in metres, 0 = background).
    """
    V = vertices.shape[0]
    p = np.empty((V, 3))
    uvw = np.empty((V, 3))  # projected u, v and 1/z of vertices in front of the near plane
    xy = np.empty((V, 2), np.int64)  # snapped u, v
    ok = np.empty(V, np.bool_)  # in front of the near plane and within MAX_SCREEN_COORD
    fx, s, ppx, fy, ppy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    for i in range(V):
        T = T_cam_part[vertex_part[i]]
        x, y, z = vertices[i, 0], vertices[i, 1], vertices[i, 2]
        for r in range(3):
            p[i, r] = T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3]
        ok[i] = False
        if p[i, 2] >= near:
            w = 1.0 / p[i, 2]
            u = (fx * p[i, 0] + s * p[i, 1]) * w + ppx
            v = fy * p[i, 1] * w + ppy
            uvw[i, 0], uvw[i, 1], uvw[i, 2] = u, v, w
            if abs(u) <= MAX_SCREEN_COORD and abs(v) <= MAX_SCREEN_COORD:
                ok[i] = True
                xy[i, 0] = _snap(u)
                xy[i, 1] = _snap(v)
    labels = np.zeros((height, width), np.uint8)
    # the depth image holds 1/z while drawing (larger is nearer, 0 background)
    depth = np.zeros((height, width), np.float32)
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        if ok[a] and ok[b] and ok[c]:
            _draw_triangle(xy[a, 0], xy[a, 1], uvw[a, 0], uvw[a, 1], uvw[a, 2],
                           xy[b, 0], xy[b, 1], uvw[b, 0], uvw[b, 1], uvw[b, 2],
                           xy[c, 0], xy[c, 1], uvw[c, 0], uvw[c, 1], uvw[c, 2],
                           face_label[f], cull_back, labels, depth)
        else:
            _clip_draw(p, a, b, c, near, K, face_label[f], cull_back, labels, depth)
    # 1/z -> z (a branch-free loop the compiler vectorises)
    flat = depth.reshape(-1)
    for i in range(flat.shape[0]):
        d = flat[i]
        flat[i] = np.float32(1.0) / d if d > 0 else np.float32(0.0)
    return labels, depth


def pack_meshes(meshes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate per-part meshes for :func:`render_view`.

    Args:
        meshes: sequence of ``(vertices (V_j, 3), faces (F_j, 3))``, one per part.

    Returns:
        vertices (V, 3) float64, vertex_part (V,) int64, faces (F, 3) int64 (global
        indices), face_label (F,) uint8 (part index + 1).
    """
    if len(meshes) > 255:
        raise ValueError(f"at most 255 parts fit uint8 labels, got {len(meshes)}")
    verts, vpart, faces, flab = [], [], [], []
    offset = 0
    for j, (v, f) in enumerate(meshes):
        v = np.asarray(v, np.float64).reshape(-1, 3)
        f = np.asarray(f, np.int64).reshape(-1, 3)
        verts.append(v)
        vpart.append(np.full(len(v), j, np.int64))
        faces.append(f + offset)
        flab.append(np.full(len(f), j + 1, np.uint8))
        offset += len(v)
    return (np.ascontiguousarray(np.concatenate(verts)), np.concatenate(vpart),
            np.ascontiguousarray(np.concatenate(faces)), np.concatenate(flab))
