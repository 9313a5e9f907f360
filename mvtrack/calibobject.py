"""The object method of calibration (the paper's section 2.3, Lowe's model-based method).

:func:`fit_object_camera` fits ``fx, fy, R, t`` of one camera from a single
frame by aligning the projected ridges of a polyhedral model with the image
edges (iteratively: project, search each edge sample along its normal for the
strongest edge, the face colours on either side checked by :func:`colour_match`,
solve the point-to-line least squares, repeat with a smaller search range).
:func:`object_rough_guess` derives its rough start from the image (faces found
by colour, their corners matched to the model, a DLT). Also the edge samples of
the model, :class:`EdgeImage` (colour gradients of a view) and the method's
tolerances; :func:`mvtrack.calibrate.calibrate_object` runs it for every camera
of a rig. OpenCV and SciPy are imported where they are used.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .bundle import ROBUST_SCALE_PX, project_points
from .camera import Camera
from .errors import CalibrationError
from .rotations import exp_so3, inv_T, log_so3, make_T
from .targets import ObjectTarget

log = logging.getLogger(__name__)

# ---- the object method (the paper's section 2.3) ------------------------------------
#: Gaussian smoothing (px) of the colour image before its gradients are taken.
EDGE_SMOOTH_SIGMA = 1.0
#: Search half-ranges (px) along the edge normals, coarse to fine.
EDGE_SEARCH_PX = (12.0, 6.0, 3.0, 2.0)
#: Re-measure/solve rounds per search range at most, and the projected motion
#: (px) below which a range is done.
EDGE_ROUNDS = 6
EDGE_CONVERGED_PX = 0.005
#: Spacing (px) of samples along a projected ridge; samples this close (px)
#: to either end of it are left out (corners, where edges meet).
EDGE_SAMPLE_PX = 2.0
EDGE_END_PX = 4.0
#: Fewest edge samples for a fit (8 parameters).
MIN_EDGE_SAMPLES = 24
#: Extra margin (px) beyond the search range that must be clear of other ridges.
EDGE_CLEARANCE_PX = 2.5
#: Edge candidates along a normal: local maxima of at least this fraction of
#: the profile's maximum; colours are compared this far (px) on either side.
EDGE_PEAK_REL = 0.3
EDGE_COLOUR_PROBE_PX = 2.5
#: Step (px) of the profile sampled along the normal.
EDGE_STEP_PX = 0.5
#: A sample whose edge is weaker than this fraction of the median sample is dropped.
EDGE_MIN_REL = 0.25
#: Image border (px) inside which samples are kept.
EDGE_BORDER_PX = 4.0
#: An object fit whose RMS edge distance exceeds this (px) has failed.
OBJECT_FIT_MAX_PX = 1.0
#: Colour segmentation for the rough guess: cosine between a pixel's and a
#: face's colour vectors, brightness ratio range, smallest face region (px).
FACE_COLOR_COS = 0.985
#: Focal lengths (x image width) scanned for the rough guess.
GUESS_FOCAL_RANGE = (0.3, 4.0)
GUESS_FOCAL_STEPS = 40
FACE_BRIGHTNESS = (0.45, 1.5)
MIN_FACE_PX = 40


def _visible_facets(target: ObjectTarget, T_cam_obj: np.ndarray) -> np.ndarray:
    """(F,) bool: facets whose outward normal faces the camera."""
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    V = np.asarray(target.vertices)
    out = np.zeros(len(target.facets), bool)
    for f, tris in enumerate(target.facets):
        p0 = R @ V[target.triangles[tris[0]][0]] + t
        out[f] = float(np.dot(R @ target.facet_normals[f], p0)) < 0
    return out


def _occluded(target: ObjectTarget, p_obj: np.ndarray, c_obj: np.ndarray,
              skip: set[int]) -> np.ndarray:
    """(N,) whether the segment camera -> point crosses a triangle (not in ``skip`` facets)."""
    V = np.asarray(target.vertices)
    d = p_obj - c_obj
    occ = np.zeros(len(p_obj), bool)
    for f, tris in enumerate(target.facets):
        if f in skip:
            continue
        for t in tris:
            a, b, c = V[target.triangles[t]]
            e1, e2 = b - a, c - a
            pv = np.cross(d, e2)
            det = pv @ e1
            ok = np.abs(det) > 1e-15
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            tv = c_obj - a
            u = (pv @ tv) * inv
            q = np.cross(tv, e1)
            v = (d @ q) * inv
            s = (q @ e2) * inv
            occ |= ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (s > 1e-6) & (s < 1 - 1e-6)
    return occ


def edge_samples(target: ObjectTarget, K: np.ndarray, dist: np.ndarray, T_cam_obj: np.ndarray,
                 size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """3D sample points on the visible ridges and their edge ids: (N, 3) in the object frame, (N,)."""
    vis = _visible_facets(target, T_cam_obj)
    V = np.asarray(target.vertices)
    pts, eid = [], []
    for e, ((a, b), (fa, fb)) in enumerate(zip(target.edges, target.edge_facets)):
        if not ((fa >= 0 and vis[fa]) or (fb >= 0 and vis[fb])):
            continue
        P = np.stack([V[a], V[b]])
        uv = project_points(K, dist, T_cam_obj, P)
        length = float(np.linalg.norm(uv[1] - uv[0]))
        if length < 2 * EDGE_END_PX + EDGE_SAMPLE_PX:
            continue
        n = int(np.floor((length - 2 * EDGE_END_PX) / EDGE_SAMPLE_PX)) + 1
        s = (EDGE_END_PX + np.arange(n) * EDGE_SAMPLE_PX + 0.5 * (
            length - 2 * EDGE_END_PX - (n - 1) * EDGE_SAMPLE_PX)) / length
        pts.append(V[a][None] * (1 - s[:, None]) + V[b][None] * s[:, None])
        eid.append(np.full(n, e))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, int)
    P, E = np.concatenate(pts), np.concatenate(eid)
    if not target.convex:
        c_obj = inv_T(T_cam_obj)[:3, 3]
        keep = np.ones(len(P), bool)
        for e in np.unique(E):
            m = E == e
            skip = {int(f) for f in target.edge_facets[e] if f >= 0}
            keep[m] = ~_occluded(target, P[m], c_obj, skip)
        P, E = P[keep], E[keep]
    uv = project_points(K, dist, T_cam_obj, P)
    w, h = size
    inside = ((uv[:, 0] >= EDGE_BORDER_PX) & (uv[:, 0] <= w - 1 - EDGE_BORDER_PX)
              & (uv[:, 1] >= EDGE_BORDER_PX) & (uv[:, 1] <= h - 1 - EDGE_BORDER_PX))
    return P[inside], E[inside]


class EdgeImage:
    """Colour gradients of one view, for measuring edges along normals.

    ``image``: (H, W, 3) uint8 BGR. Gradients of the Gaussian-smoothed image,
    sampled with bicubic interpolation; the edge strength along a unit normal
    ``n`` is ``|(n . grad) I|`` over the colour channels.
    """

    def __init__(self, image: np.ndarray):
        import cv2

        img = image.astype(np.float32)
        if img.ndim == 2:
            img = img[:, :, None]
        sm = cv2.GaussianBlur(img, (0, 0), EDGE_SMOOTH_SIGMA)
        if sm.ndim == 2:
            sm = sm[:, :, None]
        self.smooth = sm
        self.gx = np.stack([cv2.Sobel(sm[:, :, c], cv2.CV_32F, 1, 0, ksize=1) / 2.0
                            for c in range(sm.shape[2])], axis=2)
        self.gy = np.stack([cv2.Sobel(sm[:, :, c], cv2.CV_32F, 0, 1, ksize=1) / 2.0
                            for c in range(sm.shape[2])], axis=2)

    @staticmethod
    def _remap(img, pu, pv, interp):
        import cv2

        out = cv2.remap(img, pu.astype(np.float32), pv.astype(np.float32), interp,
                        borderMode=cv2.BORDER_REPLICATE)
        return out[..., None] if out.ndim == pu.ndim else out

    def strength(self, uv: np.ndarray, n: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """(N, S) edge strength at ``uv + s n`` for s in ``offsets`` (S,)."""
        import cv2

        pu = uv[:, None, 0] + offsets[None, :] * n[:, None, 0]
        pv = uv[:, None, 1] + offsets[None, :] * n[:, None, 1]
        gx = self._remap(self.gx, pu, pv, cv2.INTER_CUBIC)
        gy = self._remap(self.gy, pu, pv, cv2.INTER_CUBIC)
        d = gx * n[:, None, None, 0] + gy * n[:, None, None, 1]
        return np.sqrt(np.sum(d.astype(np.float64) ** 2, axis=2))

    def colours(self, uv: np.ndarray, n: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """(N, S, C) smoothed colour at ``uv + s n``."""
        import cv2

        pu = uv[:, None, 0] + offsets[None, :] * n[:, None, 0]
        pv = uv[:, None, 1] + offsets[None, :] * n[:, None, 1]
        return self._remap(self.smooth, pu, pv, cv2.INTER_LINEAR).astype(np.float64)

    def measure(self, uv: np.ndarray, n: np.ndarray, search: float,
                side_colours: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (N,) along ``n`` from ``uv`` to the edge within ``search`` px, and its strength.

        Candidates are the local maxima of the strength profile (at least
        :data:`EDGE_PEAK_REL` of its maximum); the one nearest ``uv`` is taken.
        ``side_colours``: (N, 2, C) the colours expected on the -n and +n
        sides (NaN: unknown, e.g. the background); a candidate whose sides do
        not match them is skipped. The peak is refined by a parabola through
        the logarithms of the three samples around it (exact for a Gaussian
        edge profile). Strength 0: no acceptable edge.
        """
        offs = np.arange(-search, search + 1e-9, EDGE_STEP_PX)
        g = self.strength(uv, n, offs)
        N, S = g.shape
        peak = np.zeros_like(g, bool)
        peak[:, 1:-1] = (g[:, 1:-1] > g[:, :-2]) & (g[:, 1:-1] >= g[:, 2:])
        peak &= g >= EDGE_PEAK_REL * g.max(axis=1, keepdims=True)
        if side_colours is not None:
            probe = np.array([-EDGE_COLOUR_PROBE_PX, EDGE_COLOUR_PROBE_PX])
            col = self.colours(uv, n, (offs[:, None] + probe[None, :]).ravel()).reshape(N, S, 2, -1)
            ok = np.ones((N, S), bool)
            for side in range(2):
                want = side_colours[:, side]                       # (N, C)
                known = ~np.isnan(want[:, 0])
                if not np.any(known):
                    continue
                ok[known] &= colour_match(col[known, :, side], want[known, None, :])
            peak &= ok
        dist = np.where(peak, np.abs(offs)[None, :], np.inf)
        k = np.argmin(dist, axis=1)
        found = np.isfinite(dist[np.arange(N), k])
        k = np.clip(k, 1, S - 2)
        rows = np.arange(N)
        lm, l0, lp = (np.log(np.maximum(g[rows, k + j], 1e-12)) for j in (-1, 0, 1))
        den = lm - 2 * l0 + lp
        delta = np.where(den < -1e-12, 0.5 * (lm - lp) / np.where(den < -1e-12, den, -1.0), 0.0)
        delta = np.clip(delta, -1.0, 1.0)
        return offs[k] + delta * EDGE_STEP_PX, np.where(found, g[rows, k], 0.0)


def colour_match(c: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Whether colours ``c`` (..., C) look like ``want`` (..., C) under some shading.

    Same direction in colour space (cosine >= :data:`FACE_COLOR_COS`) and a
    brightness ratio within :data:`FACE_BRIGHTNESS`.
    """
    nc = np.linalg.norm(c, axis=-1)
    nw = np.linalg.norm(want, axis=-1)
    cos = np.sum(c * want, axis=-1) / np.maximum(nc * nw, 1e-9)
    ratio = nc / np.maximum(nw, 1e-9)
    return (cos >= FACE_COLOR_COS) & (ratio >= FACE_BRIGHTNESS[0]) & (ratio <= FACE_BRIGHTNESS[1])


def _side_colours(target: ObjectTarget, K, dist, T_cam_obj, P: np.ndarray, E: np.ndarray,
                  n: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """(N, 2, 3) expected colours on the -n / +n side of each sample (NaN: background or unknown)."""
    if target.facet_colors is None:
        return None
    vis = _visible_facets(target, T_cam_obj)
    V = np.asarray(target.vertices)
    cols = np.asarray(target.facet_colors, float)
    out = np.full((len(P), 2, 3), np.nan)
    cent = np.array([V[list(lp)].mean(axis=0) if lp else V[target.triangles[tr[0]]].mean(axis=0)
                     for lp, tr in zip(target.facet_loops, target.facets)])
    for j in range(2):
        f = target.edge_facets[E, j]
        has = (f >= 0)
        has[has] &= vis[f[has]]
        if not np.any(has):
            continue
        # which side of the projected edge the facet lies on: step towards its centre
        inward = P[has] + 0.02 * (cent[f[has]] - P[has])
        side = np.sum((project_points(K, dist, T_cam_obj, inward) - uv[has]) * n[has], axis=1) > 0
        idx = np.nonzero(has)[0]
        out[idx, side.astype(int)] = cols[f[has]]
    return out


def _edge_normals(K, dist, T_cam_obj, P: np.ndarray, E: np.ndarray, target: ObjectTarget) -> np.ndarray:
    """(N, 2) unit image normals of the projected ridges at the samples."""
    V = np.asarray(target.vertices)
    a, b = target.edges[E, 0], target.edges[E, 1]
    d = V[b] - V[a]
    eps = 1e-4 * np.linalg.norm(d, axis=1, keepdims=True)
    u0 = project_points(K, dist, T_cam_obj, P - eps * d / np.linalg.norm(d, axis=1, keepdims=True))
    u1 = project_points(K, dist, T_cam_obj, P + eps * d / np.linalg.norm(d, axis=1, keepdims=True))
    t = u1 - u0
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def _clear_of_other_edges(uv: np.ndarray, n: np.ndarray, E: np.ndarray, target: ObjectTarget,
                          K, dist, T_cam_obj, reach: float) -> np.ndarray:
    """(N,) whether no other visible ridge crosses a sample's normal within ``reach`` px.

    Where two projected ridges run close together (near the corners where they
    meet, or an object face seen edge-on) the search along one normal would
    find the other edge; those samples are left out.
    """
    V = np.asarray(target.vertices)
    ids = np.unique(E)
    seg = project_points(K, dist, T_cam_obj, V[target.edges[ids].ravel()]).reshape(-1, 2, 2)
    a = seg[:, 0]                                     # (S, 2)
    d = seg[:, 1] - seg[:, 0]                         # (S, 2)
    # solve uv + s n = a + t d for every (sample, segment)
    den = n[:, None, 0] * (-d[None, :, 1]) - n[:, None, 1] * (-d[None, :, 0])
    w = a[None] - uv[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (w[..., 0] * (-d[None, :, 1]) - w[..., 1] * (-d[None, :, 0])) / den
        t = (n[:, None, 0] * w[..., 1] - n[:, None, 1] * w[..., 0]) / den
    hit = np.isfinite(s) & (np.abs(s) < reach) & (t >= -0.02) & (t <= 1.02)
    hit &= ids[None, :] != E[:, None]
    return ~np.any(hit, axis=1)


def _theta_to_camera(theta: np.ndarray, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """(8,) [fx, fy, rvec, tvec] -> K (3, 3), T_cam_obj (4, 4)."""
    K = np.array([[theta[0], 0, cx], [0, theta[1], cy], [0, 0, 1.0]])
    return K, make_T(exp_so3(theta[2:5]), theta[5:8])


def _camera_to_theta(K: np.ndarray, T_cam_obj: np.ndarray) -> np.ndarray:
    return np.concatenate([[K[0, 0], K[1, 1]], log_so3(T_cam_obj[:3, :3]), T_cam_obj[:3, 3]])


@dataclass
class ObjectFit:
    """Result of :func:`fit_object_camera` for one camera.

    Attributes:
        K: (3, 3); T_cam_obj: (4, 4); rms_px / max_px: edge distances at the end;
        points: edge samples used; P: (N, 3) samples (object frame); measured: (N, 2)
        the image edge points found; K0, T0: the rough start.
    """

    K: np.ndarray
    T_cam_obj: np.ndarray
    rms_px: float
    max_px: float
    points: int
    P: np.ndarray
    measured: np.ndarray
    K0: np.ndarray
    T0: np.ndarray


def fit_object_camera(image: np.ndarray, target: ObjectTarget, K0: np.ndarray, T0_cam_obj: np.ndarray,
                      dist: np.ndarray | None = None, name: str = "camera") -> ObjectFit:
    """Lowe's model-based fit of one view: fx, fy, R, t aligning the model ridges with image edges.

    ``K0``, ``T0_cam_obj``: the rough start (its principal point is kept);
    ``dist``: known lens distortion (default none). Iterates over
    :data:`EDGE_SEARCH_PX`: project the visible ridges, find the strongest
    edge along each sample's normal, solve the point-to-line least squares
    (soft-L1) for the 8 parameters, re-measure until the projection stops moving.
    """
    from scipy.optimize import least_squares

    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    h, w = image.shape[:2]
    edges = EdgeImage(image)
    cx, cy = float(K0[0, 2]), float(K0[1, 2])
    theta = _camera_to_theta(K0, T0_cam_obj)
    P = np.zeros((0, 3))
    m = np.zeros((0, 2))
    r = np.zeros(0)
    for search in EDGE_SEARCH_PX:
        for _ in range(EDGE_ROUNDS):
            K, T = _theta_to_camera(theta, cx, cy)
            P, E = edge_samples(target, K, dist, T, (w, h))
            if len(P) < MIN_EDGE_SAMPLES:
                raise CalibrationError(f"camera {name}: the object's ridges are not in view "
                                       f"({len(P)} edge samples)")
            uv = project_points(K, dist, T, P)
            n = _edge_normals(K, dist, T, P, E, target)
            # with known face colours a wrong nearby edge is recognised by its
            # colours; only the blur of ridges that meet must be kept clear of
            reach = (EDGE_CLEARANCE_PX if target.facet_colors is not None else search) + EDGE_CLEARANCE_PX
            clear = _clear_of_other_edges(uv, n, E, target, K, dist, T, reach)
            if clear.sum() < MIN_EDGE_SAMPLES:
                break  # ridges too close for this range: go on with a smaller one
            P, E, uv, n = P[clear], E[clear], uv[clear], n[clear]
            s, g = edges.measure(uv, n, search, _side_colours(target, K, dist, T, P, E, n, uv))
            good = g > 0
            if good.sum() < MIN_EDGE_SAMPLES:
                break
            good &= g >= EDGE_MIN_REL * np.median(g[good])
            P, uv, n, m = P[good], uv[good], n[good], uv[good] + s[good, None] * n[good]

            def resid(th, P=P, n=n, m=m):
                Kt, Tt = _theta_to_camera(th, cx, cy)
                return np.sum((m - project_points(Kt, dist, Tt, P)) * n, axis=1)

            sol = least_squares(resid, theta, method="trf", loss="soft_l1",
                                f_scale=ROBUST_SCALE_PX, x_scale="jac", xtol=1e-12, ftol=1e-12)
            K1, T1 = _theta_to_camera(sol.x, cx, cy)
            moved = float(np.abs(project_points(K1, dist, T1, P) - project_points(K, dist, T, P)).max())
            theta = sol.x
            r = sol.fun
            if moved < EDGE_CONVERGED_PX:
                break
    K, T = _theta_to_camera(theta, cx, cy)
    if len(r) == 0:
        raise CalibrationError(f"camera {name}: the object's ridges are too close together in the "
                               "image to be measured")
    rms = float(np.sqrt(np.mean(r**2)))
    if not np.isfinite(rms) or rms > OBJECT_FIT_MAX_PX or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"camera {name}: the object fit did not converge (RMS edge distance "
                               f"{rms:.2f} px); check the target's size or give a closer guess")
    return ObjectFit(K, T, rms, float(np.abs(r).max()), len(r), P, m, np.asarray(K0, float),
                     np.asarray(T0_cam_obj, float))


# ---- the rough guess for the object method ------------------------------------------
def face_regions(image: np.ndarray, target: ObjectTarget) -> dict[int, np.ndarray]:
    """Facet index -> (k, 2) image polygon of its coloured region (k = the facet's corners).

    Pixels are assigned to a facet by :func:`colour_match` against its colour;
    the largest connected region is kept and its outline simplified to as
    many corners as the facet has, ordered as a front-facing facet projects
    (negative shoelace area in image axes).
    """
    import cv2

    out: dict[int, np.ndarray] = {}
    if target.facet_colors is None:
        return out
    img = image.astype(np.float64)
    for f, col in enumerate(np.asarray(target.facet_colors, float)):
        k = len(target.facet_loops[f])
        if k < 3:
            continue
        mask = colour_match(img, col[None, None, :]).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(mask)
        if n <= 1:
            continue
        big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        if stats[big, cv2.CC_STAT_AREA] < MIN_FACE_PX:
            continue
        contours, _ = cv2.findContours((lab == big).astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)
        hull = cv2.convexHull(max(contours, key=cv2.contourArea))
        per = cv2.arcLength(hull, True)
        poly = None
        for eps in np.linspace(0.005, 0.15, 40):
            approx = cv2.approxPolyDP(hull, eps * per, True)
            if len(approx) == k:
                poly = approx.reshape(-1, 2).astype(float)
                break
            if len(approx) < k:
                break
        if poly is None:
            continue
        x, y = poly[:, 0], poly[:, 1]
        if np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0:
            poly = poly[::-1]
        out[f] = poly
    return out


def _dlt(X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N, 3) world, (N, 2) image -> (3, 4) projection matrix (normalised DLT)."""
    mx, sx = x.mean(axis=0), np.sqrt(2) / max(np.mean(np.linalg.norm(x - x.mean(axis=0), axis=1)), 1e-9)
    mX, sX = X.mean(axis=0), np.sqrt(3) / max(np.mean(np.linalg.norm(X - X.mean(axis=0), axis=1)), 1e-9)
    Tx = np.array([[sx, 0, -sx * mx[0]], [0, sx, -sx * mx[1]], [0, 0, 1]])
    TX = np.diag([sX, sX, sX, 1.0])
    TX[:3, 3] = -sX * mX
    xn = (x - mx) * sx
    Xn = np.hstack([(X - mX) * sX, np.ones((len(X), 1))])
    A = []
    for (u, v), Xh in zip(xn, Xn):
        A.append(np.concatenate([Xh, np.zeros(4), -u * Xh]))
        A.append(np.concatenate([np.zeros(4), Xh, -v * Xh]))
    P = np.linalg.svd(np.array(A))[2][-1].reshape(3, 4)
    return np.linalg.inv(Tx) @ P @ TX


def object_rough_guess(image: np.ndarray, target: ObjectTarget, name: str = "camera"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A rough K (principal point at the image centre) and T_cam_obj from the coloured faces.

    The corners of the (up to three largest) face regions are matched to the
    model's in every cyclic order; the matching whose DLT reprojects best wins,
    then fx, fy, R, t are refined on the corners with the principal point fixed.
    """
    from itertools import product

    from scipy.optimize import least_squares

    if target.facet_colors is None:
        raise CalibrationError(f"camera {name}: the object target gives no face colours, so no "
                               "rough guess can be derived; give one (K, R_world_cam, t_world_cam "
                               "in the input rig) or add colors to the target file")
    regions = face_regions(image, target)
    if len(regions) < 2:
        raise CalibrationError(f"camera {name}: {len(regions)} of the object's coloured faces "
                               "found, the rough guess needs two (is the object in view?)")
    V = np.asarray(target.vertices)
    faces = sorted(regions, key=lambda f: -abs(_poly_area(regions[f])))[:3]
    best = (np.inf, None)
    for shifts in product(*[range(len(target.facet_loops[f])) for f in faces]):
        X = np.concatenate([V[list(target.facet_loops[f])] for f in faces])
        x = np.concatenate([np.roll(regions[f], -sh, axis=0) for f, sh in zip(faces, shifts)])
        P = _dlt(X, x)
        proj = (np.hstack([X, np.ones((len(X), 1))]) @ P.T)
        if np.any(proj[:, 2] * np.sign(proj[0, 2]) <= 0):
            continue
        err = float(np.sqrt(np.mean(np.sum((proj[:, :2] / proj[:, 2:] - x) ** 2, axis=1))))
        if err < best[0]:
            best = (err, (X, x, P))
    if best[1] is None:
        raise CalibrationError(f"camera {name}: no consistent match of the object's faces")
    X, x, _ = best[1]
    # The DLT's own intrinsics are poorly determined by a dozen corners; with
    # the principal point at the image centre, scan the focal length with PnP.
    h, w = image.shape[:2]
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    best_f = (np.inf, None)
    for f in np.geomspace(GUESS_FOCAL_RANGE[0], GUESS_FOCAL_RANGE[1], GUESS_FOCAL_STEPS) * w:
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        T = _pnp(X, x, K)
        if T is None:
            continue
        err = float(np.sqrt(np.mean(np.sum((project_points(K, np.zeros(5), T, X) - x) ** 2, axis=1))))
        if err < best_f[0]:
            best_f = (err, (K, T))
    if best_f[1] is None:
        raise CalibrationError(f"camera {name}: no pose fits the object's faces")
    theta = _camera_to_theta(*best_f[1])

    def resid(th):
        Kt, Tt = _theta_to_camera(th, cx, cy)
        return (project_points(Kt, np.zeros(5), Tt, X) - x).ravel()

    sol = least_squares(resid, theta, loss="soft_l1", f_scale=2.0, x_scale="jac")
    K0, T0 = _theta_to_camera(sol.x, cx, cy)
    if not (K0[0, 0] > 0 and K0[1, 1] > 0 and T0[2, 3] > 0):
        K0, T0 = best_f[1]
    log.info("camera %s: rough guess from %d faces, corner RMS %.2f px, fx %.0f", name, len(faces),
             float(np.sqrt(np.mean(resid(_camera_to_theta(K0, T0)) ** 2))), K0[0, 0])
    return K0, T0


def _pnp(X: np.ndarray, x: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """T_cam_obj from 3D-2D matches with known K (OpenCV's iterative PnP), or None."""
    import cv2

    ok, rv, tv = cv2.solvePnP(X.astype(np.float64), x.astype(np.float64), K, np.zeros(5),
                              flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    T = make_T(cv2.Rodrigues(rv)[0], tv.ravel())
    if np.any((X @ T[:3, :3].T + T[:3, 3])[:, 2] <= 0):
        return None
    return T


def _poly_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _edge_rms(image: np.ndarray, target: ObjectTarget, cam: Camera) -> float | None:
    """RMS distance (px) from the projected ridges to the nearest image edges (within a wide range)."""
    try:
        P, E = edge_samples(target, cam.K, cam.dist, cam.T_cam_world, cam.size)
        if len(P) == 0:
            return None
        uv = project_points(cam.K, cam.dist, cam.T_cam_world, P)
        n = _edge_normals(cam.K, cam.dist, cam.T_cam_world, P, E, target)
        s, g = EdgeImage(image).measure(uv, n, EDGE_SEARCH_PX[0])
        s = s[g > 0]
        return float(np.sqrt(np.mean(s**2))) if len(s) else None
    except (ValueError, np.linalg.LinAlgError):
        return None
