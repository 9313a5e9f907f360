"""Synthetic calibration recordings: boards and objects rendered exactly into each camera.

Every output pixel (or sub-pixel sample) is undistorted exactly (Newton on
OpenCV's 5-term model) into a ray, the ray is intersected with the target
(the board plane, or the object's triangles and the floor), and the target is
looked up there; a background and Gaussian noise are added. Corner positions
in the images therefore agree with :func:`mvtrack.camera.project_cam` of the
true corners to a few hundredths of a pixel, lens distortion included, which
is what the calibration tests rely on.

Entry points:

- :func:`board_poses` -> (n, 4, 4) ``T_world_board``: a board moved through the
  capture volume, each pose facing a pair of neighbouring cameras (or one),
  optionally first lying on the floor with its frame at the world
  origin (z down, the printed side up; see :func:`floor_board_pose`).
- :func:`synthesize_calibration` -> iterator of per-frame view lists in rig
  camera order, (H, W, 3) uint8 BGR: what a calibration video holds.
- :func:`render_board`, :func:`render_object`: one view.

Anti-aliasing: chessboard squares and plate edges are filtered analytically
with a Gaussian point-spread function of :data:`PSF_SIGMA` px (exact for
locally straight edges, symmetric about every corner); ChArUco markers and
objects are averaged over jittered sub-pixel samples.

No file I/O; randomness only from the ``rng`` passed in.
"""

from __future__ import annotations

import functools
import logging
from typing import Iterator

import numpy as np

from .camera import Camera, distort_normalized
from .rig import Rig
from .rotations import exp_so3, inv_T, make_T
from .targets import CharucoTarget, ObjectTarget, Target

log = logging.getLogger(__name__)

#: Jittered sub-pixel samples per pixel side: ChArUco markers, object views.
DEFAULT_SUPERSAMPLE = 4
OBJECT_SUPERSAMPLE = 4
#: Standard deviation (px) of the Gaussian point-spread function of the
#: simulated lens and sensor (board edges are filtered with it analytically).
PSF_SIGMA = 0.5
#: Grey levels of the printed board (0..255).
BOARD_BLACK = 30.0
BOARD_WHITE = 220.0
#: Grey level of a board seen from behind (unprinted plate).
BOARD_BACK = 150.0
#: Standard deviation of the additive image noise (grey levels).
DEFAULT_NOISE = 1.0
#: Newton iterations and tolerance for exact undistortion (normalised units).
UNDISTORT_ITERS = 20
UNDISTORT_TOL = 1e-12
#: Texture pixels per ChArUco square (marker cells need a fine texture).
CHARUCO_TEXELS_PER_SQUARE = 140
#: Board poses: maximum tilt of the board normal away from its viewers (rad),
#: default in-plane roll range (rad), margin kept inside the image (fraction of
#: the width), largest angle between a viewer's ray and the board normal (rad).
MAX_TILT = np.deg2rad(35.0)
DEFAULT_ROLL = np.deg2rad(25.0)
IMAGE_MARGIN = 0.04
MAX_VIEW_ANGLE = np.deg2rad(65.0)
#: Attempts to draw one board pose that its viewers see whole.
POSE_ATTEMPTS = 200
#: Floor and wall grey levels of the object scene.
FLOOR_GREY = 95.0
WALL_GREY = 140.0
#: Amplitude (grey levels) and fade distance (m) of the floor's pattern.
FLOOR_PATTERN = 10.0
FLOOR_PATTERN_RANGE = 6.0


# ---- exact undistortion -------------------------------------------------------------
def undistort_normalized(xy_d: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Invert :func:`mvtrack.camera.distort_normalized`: (N, 2) distorted -> (N, 2) ideal.

    Newton iterations with the analytic 2x2 Jacobian, started at the
    distorted point; converges to ~1e-12 for the mild distortions cameras have.
    """
    xy_d = np.asarray(xy_d, float)
    if not np.any(np.asarray(dist) != 0):
        return xy_d.copy()
    k1, k2, p1, p2, k3 = dist
    xy = xy_d.copy()
    for _ in range(UNDISTORT_ITERS):
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        dradial = k1 + 2 * k2 * r2 + 3 * k3 * r2**2
        f = distort_normalized(xy, dist) - xy_d
        a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        c = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        d = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
        det = a * d - b * c
        dx = (d * f[:, 0] - b * f[:, 1]) / det
        dy = (-c * f[:, 0] + a * f[:, 1]) / det
        xy[:, 0] -= dx
        xy[:, 1] -= dy
        if max(np.abs(dx).max(), np.abs(dy).max()) < UNDISTORT_TOL:
            break
    return xy


@functools.lru_cache(maxsize=8)
def _pixel_map_cached(key: tuple) -> np.ndarray:
    w, h, K, dist = key
    K = np.array(K).reshape(3, 3)
    uu, vv = np.meshgrid(np.arange(-1, w + 1, dtype=float), np.arange(-1, h + 1, dtype=float))
    yd = (vv.ravel() - K[1, 2]) / K[1, 1]
    xd = (uu.ravel() - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    xy = undistort_normalized(np.stack([xd, yd], axis=1), np.array(dist)).reshape(h + 2, w + 2, 2)
    xy.setflags(write=False)
    return xy


def pixel_map(camera: Camera) -> np.ndarray:
    """(H+2, W+2, 2) exact undistorted normalised coordinates of the pixel centres.

    Entry ``[v + 1, u + 1]`` belongs to pixel ``(u, v)``; a one-pixel border
    lets sub-pixel positions be interpolated everywhere in the image.
    """
    key = (camera.width, camera.height, tuple(np.asarray(camera.K).ravel().round(12)),
           tuple(np.asarray(camera.dist).round(15)))
    return _pixel_map_cached(key)


def rays_at(camera: Camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3) rays ``(x, y, 1)`` in the camera frame through pixel positions ``(u, v)``.

    Bilinear interpolation of :func:`pixel_map`; the undistortion map is so
    smooth that this adds < 1e-4 px at sub-pixel positions (exact at centres).
    """
    m = pixel_map(camera)
    u = np.clip(np.asarray(u, float) + 1.0, 0.0, m.shape[1] - 1.000001)
    v = np.clip(np.asarray(v, float) + 1.0, 0.0, m.shape[0] - 1.000001)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    fu = (u - u0)[..., None]
    fv = (v - v0)[..., None]
    xy = ((1 - fv) * ((1 - fu) * m[v0, u0] + fu * m[v0, u0 + 1])
          + fv * ((1 - fu) * m[v0 + 1, u0] + fu * m[v0 + 1, u0 + 1]))
    return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)


def _jittered_samples(box: tuple[int, int, int, int], ss: int,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Stratified jittered sample positions: (Hb*ss, Wb*ss) arrays u, v for a pixel box."""
    u0, v0, u1, v1 = box
    w, h = u1 - u0, v1 - v0
    gu = (np.arange(w * ss) + rng.uniform(0, 1, (h * ss, w * ss))) / ss - 0.5 + u0
    gv = (np.arange(h * ss)[:, None] + rng.uniform(0, 1, (h * ss, w * ss))) / ss - 0.5 + v0
    return gu, gv


def _downsample(img: np.ndarray, ss: int) -> np.ndarray:
    """Box-filter (H*ss, W*ss[, C]) -> (H, W[, C]) float."""
    if ss == 1:
        return img
    h, w = img.shape[0] // ss, img.shape[1] // ss
    return img.reshape(h, ss, w, ss, *img.shape[2:]).mean(axis=(1, 3))


def _finish(grey_or_bgr: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    img = grey_or_bgr
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return img


# ---- backgrounds ---------------------------------------------------------------------
def smooth_background(size: tuple[int, int], rng: np.random.Generator, mean: float = 110.0,
                      amplitude: float = 35.0, cells: int = 6) -> np.ndarray:
    """(H, W) float grey background: low-frequency random pattern (bicubic upsampled noise)."""
    import cv2

    w, h = size
    coarse = rng.uniform(-1.0, 1.0, (cells, cells * w // max(h, 1) + 2)).astype(np.float32)
    big = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return mean + amplitude * np.clip(big, -1.5, 1.5)


# ---- boards ----------------------------------------------------------------------
@functools.lru_cache(maxsize=4)
def _charuco_texture(target: CharucoTarget) -> tuple[np.ndarray, float, float, bool]:
    """The ChArUco markers as a texture: (Ht, Wt) bool, True on black marker cells.

    Returns the mask, the texel size (m), the plate origin x0 = y0 (m) in our
    board frame, and whether square (0, 0) is black.
    """
    tpx = CHARUCO_TEXELS_PER_SQUARE
    texel = target.square / tpx
    cols, rows = target.squares
    img = target.cv_board().generateImage((cols * tpx, rows * tpx), marginSize=0, borderBits=1)
    black = img < 128
    i = np.arange(cols * tpx) // tpx
    j = np.arange(rows * tpx) // tpx
    first_black = bool(black[tpx // 2, tpx // 2])
    square_black = ((i[None, :] + j[:, None]) % 2 == 0) == first_black
    markers = black & ~square_black
    markers.setflags(write=False)
    return markers, texel, -target.square, first_black


def _step(d_px: np.ndarray) -> np.ndarray:
    """Gaussian-filtered unit step at signed pixel distance ``d_px`` (PSF_SIGMA)."""
    from scipy.special import ndtr

    return ndtr(d_px / PSF_SIGMA)


def _filtered_square_wave(Xr: np.ndarray, px_per_unit: np.ndarray) -> np.ndarray:
    """Filtered ``(-1)**floor(Xr)``: exact for a straight edge under a Gaussian PSF.

    ``Xr``: position in squares; ``px_per_unit``: pixels per square along the
    image gradient of ``Xr``.
    """
    i = np.rint(Xr)
    sign = 1.0 - 2.0 * (np.abs(i) % 2)
    return sign * (2.0 * _step((Xr - i) * px_per_unit) - 1.0)


def _board_pixels(camera: Camera, target: Target, T_board_cam: np.ndarray,
                  box: tuple[int, int, int, int], ss: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Plate coverage and printed grey level of the pixels in ``box``: two (Hb, Wb) arrays.

    The chessboard squares and the plate edges are filtered analytically with
    a Gaussian PSF (exact for locally straight edges; symmetric about every
    corner, so corner detectors find the true corners); ChArUco markers are
    sampled ``ss x ss`` times per pixel with jitter.
    """
    u0, v0, u1, v1 = box
    m = pixel_map(camera)[v0 + 1:v1 + 1, u0 + 1:u1 + 1]
    rays = np.concatenate([m, np.ones(m.shape[:2] + (1,))], axis=2)
    R, c = T_board_cam[:3, :3], T_board_cam[:3, 3]
    d = rays @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -c[2] / d[..., 2]
    hit = np.isfinite(s) & (s > 0)
    s = np.where(hit, s, 0.0)
    X = c[0] + s * d[..., 0]
    Y = c[1] + s * d[..., 1]
    # metres per pixel along the image gradient of X and Y (finite differences)
    if X.shape[0] > 1 and X.shape[1] > 1:
        gXv, gXu = np.gradient(X)
        gYv, gYu = np.gradient(Y)
        mX = np.maximum(np.hypot(gXu, gXv), 1e-12)
        mY = np.maximum(np.hypot(gYu, gYv), 1e-12)
    else:
        gXu = gXv = gYu = gYv = np.zeros_like(X)
        mX = mY = np.ones_like(X)
    px0, py0, px1, py1 = target.plate_extent()
    cover = (_step((X - px0) / mX) * _step((px1 - X) / mX)
             * _step((Y - py0) / mY) * _step((py1 - Y) / mY))
    cover = np.where(hit, cover, 0.0)
    if c[2] >= 0:  # seen from behind: a plain plate
        return cover, np.full(X.shape, BOARD_BACK)
    sq = target.square
    sx0, sy0, sx1, sy1 = target.squares_extent()
    inside = (_step((X - sx0) / mX) * _step((sx1 - X) / mX)
              * _step((Y - sy0) / mY) * _step((sy1 - Y) / mY))
    wx = _filtered_square_wave((X - sx0) / sq, sq / mX)
    wy = _filtered_square_wave((Y - sy0) / sq, sq / mY)
    first_black = True
    marker = 0.0
    if isinstance(target, CharucoTarget):
        # markers: ss x ss jittered samples per pixel, board coordinates from
        # the pixel centre's by the local affine map (second-order exact)
        tex, texel, x0, first_black = _charuco_texture(target)
        hb, wb = X.shape
        du = rng.uniform(-0.5, 0.5, (hb, wb, ss * ss))
        dv = rng.uniform(-0.5, 0.5, (hb, wb, ss * ss))
        strata = (np.arange(ss * ss) % ss + 0.5) / ss - 0.5, (np.arange(ss * ss) // ss + 0.5) / ss - 0.5
        du = strata[0] + du / ss
        dv = strata[1] + dv / ss
        Xs = X[..., None] + gXu[..., None] * du + gXv[..., None] * dv
        Ys = Y[..., None] + gYu[..., None] * du + gYv[..., None] * dv
        ti = np.floor((Xs - x0) / texel).astype(np.int64)
        tj = np.floor((Ys - x0) / texel).astype(np.int64)
        ok = hit[..., None] & (ti >= 0) & (ti < tex.shape[1]) & (tj >= 0) & (tj < tex.shape[0])
        hitm = np.zeros(ti.shape, bool)
        hitm[ok] = tex[tj[ok], ti[ok]]
        marker = hitm.mean(axis=2)
    parity = wx * wy if first_black else -wx * wy
    black = np.clip(inside * (1.0 + parity) / 2.0 + marker, 0.0, 1.0)
    return cover, BOARD_WHITE - (BOARD_WHITE - BOARD_BLACK) * black


def _outline_bbox(camera: Camera, T_cam_target: np.ndarray, outline: np.ndarray,
                  pad: int = 2) -> tuple[int, int, int, int] | None:
    """Pixel box ``(u0, v0, u1, v1)`` (exclusive ends) around the projected ``outline``.

    ``outline``: (N, 3) points in the target frame sampled densely along its
    silhouette (distortion bends straight edges). ``None``: nothing in view;
    the whole image when part of it lies behind the camera.
    """
    from .camera import project_cam

    p_cam = outline @ T_cam_target[:3, :3].T + T_cam_target[:3, 3]
    if np.all(p_cam[:, 2] <= 0):
        return None
    if np.any(p_cam[:, 2] <= 0.05):
        return (0, 0, camera.width, camera.height)
    uv = project_cam(camera.K, camera.dist, p_cam)
    u0 = max(0, int(np.floor(uv[:, 0].min())) - pad)
    v0 = max(0, int(np.floor(uv[:, 1].min())) - pad)
    u1 = min(camera.width, int(np.ceil(uv[:, 0].max())) + pad + 1)
    v1 = min(camera.height, int(np.ceil(uv[:, 1].max())) + pad + 1)
    if u1 <= u0 or v1 <= v0:
        return None
    return (u0, v0, u1, v1)


def _rect_outline(x0, y0, x1, y1, n: int = 24) -> np.ndarray:
    """(4n, 3) points along the sides of a rectangle in the z = 0 plane."""
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    sides = [np.stack([x0 + (x1 - x0) * t, np.full(n, y0)], 1),
             np.stack([np.full(n, x1), y0 + (y1 - y0) * t], 1),
             np.stack([x1 - (x1 - x0) * t, np.full(n, y1)], 1),
             np.stack([np.full(n, x0), y1 - (y1 - y0) * t], 1)]
    xy = np.vstack(sides)
    return np.hstack([xy, np.zeros((len(xy), 1))])


def render_board(camera: Camera, target: Target, T_world_board: np.ndarray,
                 background: np.ndarray | None = None, noise: float = DEFAULT_NOISE,
                 rng: np.random.Generator | None = None,
                 supersample: int = DEFAULT_SUPERSAMPLE) -> np.ndarray:
    """One view of a board: (H, W, 3) uint8 BGR.

    ``background``: (H, W) float grey (default mid grey). The board's printed
    side is seen when the camera is on its -z side; from behind the plate is
    plain grey. Only the pixels around the projected plate are ray-traced;
    see :func:`_board_pixels` for the anti-aliasing.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    if background is None:
        background = np.full((camera.height, camera.width), 120.0)
    out = np.array(background, np.float64)
    T_board_cam = inv_T(np.asarray(T_world_board, float)) @ camera.T_world_cam
    box = _outline_bbox(camera, inv_T(T_board_cam), _rect_outline(*target.plate_extent()))
    if box is not None:
        u0, v0, u1, v1 = box
        cover, value = _board_pixels(camera, target, T_board_cam, box, int(supersample), rng)
        out[v0:v1, u0:u1] = (1.0 - cover) * out[v0:v1, u0:u1] + cover * value
    return _finish(out, noise, rng)


# ---- objects ------------------------------------------------------------------------
def _shade(normal_world: np.ndarray) -> float:
    """Mild Lambertian shading factor in [0.75, 1] (light from above, in front)."""
    light = np.array([0.3, -0.4, 0.87])
    light /= np.linalg.norm(light)
    return 0.75 + 0.25 * max(0.0, float(np.dot(normal_world, light)))


def _object_scene(camera: Camera, target: ObjectTarget | None, T_world_obj: np.ndarray,
                  rays: np.ndarray, floor: bool) -> np.ndarray:
    """(N, 3) BGR float of rays (N, 3) in the camera frame: object, else floor, else wall.

    ``target=None``: the room only.
    """
    n = len(rays)
    img = _room(camera, rays, floor)
    if target is None:
        return img
    T_obj_cam = inv_T(np.asarray(T_world_obj, float)) @ camera.T_world_cam
    R, c = T_obj_cam[:3, :3], T_obj_cam[:3, 3]
    d = rays @ R.T
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    depth = np.full(n, np.inf)
    face = np.full(n, -1, np.int64)
    V = np.asarray(target.vertices, float)
    for f, tris in enumerate(target.facets):
        for t in tris:
            a, b, cc = V[target.triangles[t]]
            nrm = np.cross(b - a, cc - a)
            den = dx * nrm[0] + dy * nrm[1] + dz * nrm[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.dot(nrm, a - c) / den
            cand = np.isfinite(s) & (s > 0) & (s < depth)
            if not np.any(cand):
                continue
            idx = np.nonzero(cand)[0]
            si = s[idx]
            X = c[None] + si[:, None] * d[idx]
            inside = np.ones(len(idx), bool)
            for p0, p1 in ((a, b), (b, cc), (cc, a)):
                m = np.cross(nrm, p1 - p0)  # in-plane inward normal of the edge
                inside &= (X - p0) @ m >= 0
            idx = idx[inside]
            depth[idx] = si[inside]
            face[idx] = f
    colors = target.facet_colors_or_default().astype(np.float64)
    R_world_obj = np.asarray(T_world_obj, float)[:3, :3]
    for f in range(len(target.facets)):
        m = face == f
        if np.any(m):
            img[m] = colors[f] * _shade(R_world_obj @ target.facet_normals[f])
    return img


def _room(camera: Camera, rays: np.ndarray, floor: bool) -> np.ndarray:
    """(N, 3) BGR float: the floor z = 0 (a faint, smooth pattern) or the wall."""
    img = np.full((len(rays), 3), WALL_GREY)
    dw = rays @ camera.R_world_cam.T
    cw = camera.t_world_cam
    with np.errstate(divide="ignore", invalid="ignore"):
        sf = -cw[2] / dw[:, 2]
    on_floor = floor & np.isfinite(sf) & (sf > 0)
    if np.any(on_floor):
        fx = cw[0] + sf[on_floor] * dw[on_floor, 0]
        fy = cw[1] + sf[on_floor] * dw[on_floor, 1]
        # fades with distance so that the horizon does not alias
        fade = np.exp(-np.hypot(fx, fy) / FLOOR_PATTERN_RANGE)
        img[on_floor] = (FLOOR_GREY + FLOOR_PATTERN * fade * np.sin(0.8 * fx) * np.cos(0.9 * fy))[:, None]
    return img


def render_object(camera: Camera, target: ObjectTarget, T_world_obj: np.ndarray,
                  noise: float = DEFAULT_NOISE, rng: np.random.Generator | None = None,
                  supersample: int = OBJECT_SUPERSAMPLE, floor: bool = True) -> np.ndarray:
    """One view of a polyhedral object with coloured faces standing in a room.

    Exact per sample: every ray is intersected with every triangle (nearest hit
    wins), then with the floor plane ``z = 0`` of the world; what is left is a
    plain wall. Around the object, every pixel averages ``supersample**2``
    jittered samples (unbiased anti-aliasing of its edges); the rest of the
    image is sampled at pixel centres. (H, W, 3) uint8 BGR.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    ss = int(supersample)
    h, w = camera.height, camera.width
    m = pixel_map(camera)[1:-1, 1:-1].reshape(-1, 2)
    rays = np.hstack([m, np.ones((len(m), 1))])
    out = _object_scene(camera, None, T_world_obj, rays, floor).reshape(h, w, 3)
    V = np.asarray(target.vertices, float)
    t = np.linspace(0.0, 1.0, 16)[:, None, None]
    E = np.asarray(target.edges)
    outline = (V[E[:, 0]][None] * (1 - t) + V[E[:, 1]][None] * t).reshape(-1, 3)
    box = _outline_bbox(camera, camera.T_cam_world @ np.asarray(T_world_obj, float),
                        np.vstack([V, outline]), pad=3)
    if box is not None:
        u0, v0, u1, v1 = box
        gu, gv = _jittered_samples(box, ss, rng)
        r = rays_at(camera, gu, gv).reshape(-1, 3)
        sub = _object_scene(camera, target, T_world_obj, r, floor)
        out[v0:v1, u0:u1] = _downsample(sub.reshape(gu.shape + (3,)), ss)
    return _finish(out, noise, rng)


# ---- poses ------------------------------------------------------------------------
def floor_board_pose(target: Target, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) T_world_board of a board lying printed side up on the floor.

    Its first inner corner at ``origin``, board x along world +x, board y along
    world -y, board z = world -z (into the floor). ``mvtrack calibrate --floor``
    maps exactly this pose to the identity, so a calibration against it lands
    in the same world.
    """
    return make_T(np.diag([1.0, -1.0, -1.0]), np.asarray(origin, float))


def volume_centre(rig: Rig) -> np.ndarray:
    """(3,) the point closest (least squares) to all optical axes: where the cameras look."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in rig.cameras:
        z = cam.R_world_cam[:, 2]
        P = np.eye(3) - np.outer(z, z)
        A += P
        b += P @ cam.t_world_cam
    if np.linalg.cond(A) > 1e8:
        cam = rig.cameras[0]
        return cam.t_world_cam + 3.0 * cam.R_world_cam[:, 2]
    return np.linalg.solve(A, b)


def _board_centre_offset(target: Target) -> np.ndarray:
    x0, y0, x1, y1 = target.squares_extent()
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])


def _neighbour_sets(rig: Rig, centre: np.ndarray, singles: bool = False) -> list[tuple[int, ...]]:
    """Single cameras (``singles``) and pairs of cameras neighbouring in azimuth about ``centre``."""
    n = len(rig.cameras)
    az = [np.arctan2(*(c.t_world_cam - centre)[[1, 0]]) for c in rig.cameras]
    order = list(np.argsort(az))
    sets: list[tuple[int, ...]] = []
    for k in range(n):
        if singles or n == 1:
            sets.append((int(order[k]),))
        if n > 1:
            sets.append((int(order[k]), int(order[(k + 1) % n])))
    return sets


def board_sees_whole(cam: Camera, target: Target, T_world_board: np.ndarray,
                     margin: float = IMAGE_MARGIN, max_angle: float = MAX_VIEW_ANGLE) -> bool:
    """Whether ``cam`` sees the printed side with all corners inside the image."""
    T_cam_board = cam.T_cam_world @ T_world_board
    pts = target.points()
    p_cam = pts @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    if np.any(p_cam[:, 2] <= 0.1):
        return False
    nrm = T_cam_board[:3, 2]
    ctr = p_cam.mean(axis=0)
    cosang = np.dot(nrm, ctr) / np.linalg.norm(ctr)
    if cosang < np.cos(max_angle):  # also rejects the back side (cos < 0)
        return False
    from .camera import project_cam

    uv = project_cam(cam.K, cam.dist, p_cam)
    m = margin * cam.width
    x0, y0, x1, y1 = target.plate_extent()
    plate = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
    uvp = project_cam(cam.K, cam.dist, plate @ T_cam_board[:3, :3].T + T_cam_board[:3, 3])
    allp = np.vstack([uv, uvp])
    return bool(np.all((allp[:, 0] >= m) & (allp[:, 0] <= cam.width - 1 - m)
                       & (allp[:, 1] >= m) & (allp[:, 1] <= cam.height - 1 - m)))


def board_poses(rig: Rig, target: Target, n_frames: int, rng: np.random.Generator,
                floor_first: bool = False, roll: float = DEFAULT_ROLL,
                spread: float = 0.3, tilt: float = MAX_TILT, partial: float = 0.0,
                singles: bool = False) -> np.ndarray:
    """(n, 4, 4) T_world_board for a board carried through the capture volume.

    Frames cycle through neighbouring pairs of cameras (and single cameras
    with ``singles``; a pair that cannot see the board whole together gives
    way to its first camera alone). Pairs see the board obliquely, which
    pins focal lengths down, and link the cameras. Each pose
    faces its viewers (normal tilted by up to ``tilt``, rolled in-plane by up
    to ``roll``), sits at a random place between the volume centre and its
    viewers (``spread``: the random offset as a fraction of the viewing
    distance), and is drawn again until every viewer sees the whole board.
    ``floor_first``: frame 0 is :func:`floor_board_pose` at the world origin.
    ``partial``: the fraction of poses then slid sideways until about a third
    of the board leaves the image of its first viewer (partial views, for
    ChArUco boards).
    """
    from .camera import look_at

    centre = volume_centre(rig)
    sets = _neighbour_sets(rig, centre, singles)
    poses = []
    off = _board_centre_offset(target)
    if floor_first:
        poses.append(floor_board_pose(target))
    k = 0
    while len(poses) < n_frames:
        if not sets:
            raise ValueError(f"no board pose that a camera of the rig sees whole "
                             f"({target.describe()})")
        viewers = sets[k % len(sets)]
        k += 1
        eyes = np.array([rig.cameras[i].t_world_cam for i in viewers])
        dist0 = float(np.mean(np.linalg.norm(eyes - centre, axis=1)))
        for attempt in range(POSE_ATTEMPTS):
            shrink = 1.0 - attempt / POSE_ATTEMPTS
            towards = rng.uniform(0.15, 0.6) * shrink
            pos = centre + towards * (eyes.mean(axis=0) - centre)
            pos = pos + rng.uniform(-1, 1, 3) * spread * dist0 * shrink * np.array([1, 1, 0.5])
            facing = (eyes - pos) / np.linalg.norm(eyes - pos, axis=1, keepdims=True)
            f = facing.mean(axis=0)
            f /= np.linalg.norm(f)
            R = look_at(pos + f, pos)  # board axes = a viewer's upright camera axes
            axis = rng.normal(size=3)
            axis -= np.dot(axis, f) * f
            axis /= np.linalg.norm(axis)
            # a clear tilt about a random in-plane axis: focal lengths need views
            # that are not square on
            R = exp_so3(axis * rng.uniform(0.4 * tilt, tilt)) @ R
            R = R @ exp_so3(np.array([0.0, 0.0, rng.uniform(-roll, roll)]))
            t = pos - R @ off
            T = make_T(R, t)
            if all(board_sees_whole(rig.cameras[i], target, T) for i in viewers):
                if partial > 0 and rng.uniform() < partial:
                    T = _slide_out(rig.cameras[viewers[0]], target, T, rng)
                poses.append(T)
                break
        else:
            # these cameras cannot see the board whole together: fall back to
            # the first alone (or drop a single camera that never can)
            log.debug("no pose found for viewers %s", viewers)
            i = sets.index(viewers)
            if len(viewers) > 1 and (viewers[0],) not in sets:
                sets[i] = (viewers[0],)
            else:
                sets.pop(i)
    return np.array(poses[:n_frames])


def _slide_out(cam: Camera, target: Target, T: np.ndarray, rng: np.random.Generator,
               fraction: float = 1.0 / 3.0) -> np.ndarray:
    """Move the board along the camera's image x or y until ``fraction`` of its corners are outside."""
    from .camera import project_cam

    axis = cam.R_world_cam[:, int(rng.integers(0, 2))] * (1 if rng.uniform() < 0.5 else -1)
    pts = target.points()
    step = 0.02 * float(np.ptp(pts, axis=0).max())
    out = np.array(T)
    for _ in range(200):
        T_cam = cam.T_cam_world @ out
        uv = project_cam(cam.K, cam.dist, pts @ T_cam[:3, :3].T + T_cam[:3, 3])
        inside = ((uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height))
        if 1.0 - inside.mean() >= fraction:
            break
        out[:3, 3] += step * axis
    return out


def object_pose(origin=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """(4, 4) T_world_obj of an object standing on the floor (its frame is z up)."""
    return make_T(exp_so3(np.array([0.0, 0.0, yaw])), np.asarray(origin, float))


# ---- recordings -------------------------------------------------------------------
def synthesize_calibration(rig: Rig, target: Target, n_frames: int, rng: np.random.Generator,
                           poses: np.ndarray | None = None, noise: float = DEFAULT_NOISE,
                           supersample: int = DEFAULT_SUPERSAMPLE,
                           floor_first: bool = False) -> Iterator[list[np.ndarray]]:
    """Yield ``n_frames`` frames, each a list of (H, W, 3) uint8 BGR views in rig camera order.

    Boards: ``poses`` (n, 4, 4) T_world_board, default :func:`board_poses`.
    Objects: ``poses`` (n, 4, 4) or (4, 4) T_world_obj, default the object at the
    world origin (static; only the noise differs between frames). Backgrounds
    are drawn once per camera.
    """
    if isinstance(target, ObjectTarget):
        if poses is None:
            poses = object_pose()
        poses = np.asarray(poses, float)
        if poses.ndim == 2:
            poses = np.repeat(poses[None], n_frames, axis=0)
        for k in range(n_frames):
            yield [render_object(cam, target, poses[k], noise, rng, max(supersample, OBJECT_SUPERSAMPLE))
                   for cam in rig.cameras]
        return
    if poses is None:
        poses = board_poses(rig, target, n_frames, rng, floor_first=floor_first)
    poses = np.asarray(poses, float)
    bgs = [smooth_background(cam.size, rng) for cam in rig.cameras]
    for k in range(min(n_frames, len(poses))):
        yield [render_board(cam, target, poses[k], bgs[i], noise, rng, supersample)
               for i, cam in enumerate(rig.cameras)]
