"""The residuals of a fit and their Jacobian rows.

:func:`_evaluate` renders the model in every view and stacks the residuals of
all views (:func:`_view_terms`: outline, coverage, colour-class and edge terms,
see :mod:`mvtrack.fitinit`), each with the 3D point it moves with and its
gradient with respect to that point; :func:`_silhouette_terms` is the numpy
reference of the numba kernels in :mod:`mvtrack.fitterms`. :class:`_Kinematics`
and :func:`_shape_rows` chain the gradients into Jacobian rows of the motion
vector and of the body's scale factors; :func:`_cauchy`, :func:`_group_weights`
and :func:`_cost` weigh the residuals. Pure array code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .body import Body
from .camera import Camera
from .fitlevels import _LevelView

if TYPE_CHECKING:
    from .fitinit import FitOptions

# ---- tuning constants ---------------------------------------------------------
#: Outline and coverage terms by the numba kernels of :mod:`mvtrack.fitterms` (False: the numpy
#: reference, :func:`_silhouette_terms`).
FAST_TERMS = True
#: Cauchy scale of the edge residuals (level pixels).
EDGE_SCALE_PX = 1.5
#: At most this many outline / coverage pixels per view and evaluation (strided).
MAX_OUTLINE_PER_VIEW = 2500
MAX_COVERAGE_PER_VIEW = 2500
#: A (view, part) group whose median |residual| exceeds this many times the
#: median of the same part over the views is down-weighted (quadratically).
GROUP_OUTLIER_RATIO = 3.0
#: Groups with fewer residuals than this keep weight 1 (too few to judge).
GROUP_MIN_COUNT = 6
#: Depth jump (m) that makes a label boundary an occluding contour (edge term).
DEPTH_JUMP = 0.03
#: Margin (px) of the box around model and foreground in which residuals are computed.
ROI_MARGIN = 3


_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)


@dataclass
class _Terms:
    """Residuals of one evaluation (all views stacked); N residuals."""

    r: np.ndarray          # (N,) residual (level px)
    w: np.ndarray          # (N,) term weight x sampling weight
    group: np.ndarray      # (N,) view * P + part
    part: np.ndarray       # (N,) part index of the 3D point
    p_world: np.ndarray    # (N, 3) the 3D point the residual moves with
    g_world: np.ndarray    # (N, 3) d r / d p_world
    scale: np.ndarray      # (N,) Cauchy scale of each residual
    masks: list            # per view (h, w) bool model silhouette
    labels: list           # per view (h, w) uint8


def _stride_sample(n: int, cap: int) -> tuple[np.ndarray, float]:
    if n <= cap:
        return np.arange(n), 1.0
    idx = np.linspace(0, n - 1, cap).round().astype(np.int64)
    return idx, n / cap


def _points_from_pixels(cam: Camera, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres with depths -> (p_cam (N, 3), p_world (N, 3)) (pinhole)."""
    K = cam.K
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    p_cam = np.stack([x * z, y * z, z], axis=1)
    return p_cam, cam.cam_to_world(p_cam)


def _world_gradient(cam: Camera, p_cam: np.ndarray, g_img: np.ndarray) -> np.ndarray:
    """(N, 2) image-space gradient -> (N, 3) gradient w.r.t. the world point (pinhole).

    ``g_img @ J`` with the pinhole projection Jacobian ``J`` (as
    :func:`mvtrack.camera.projection_jacobian` without distortion), then into world axes.
    """
    K = cam.K
    iz = 1.0 / p_cam[:, 2]
    x, y = p_cam[:, 0] * iz, p_cam[:, 1] * iz
    gu, gv = g_img[:, 0], g_img[:, 1]
    g_cam = np.empty_like(p_cam)
    g_cam[:, 0] = gu * K[0, 0] * iz
    g_cam[:, 1] = (gu * K[0, 1] + gv * K[1, 1]) * iz
    g_cam[:, 2] = -(gu * (K[0, 0] * x + K[0, 1] * y) + gv * K[1, 1] * y) * iz
    return g_cam @ cam.R_world_cam.T


def _outline(model: np.ndarray, border: tuple[bool, bool, bool, bool] = (True,) * 4) -> np.ndarray:
    """(h, w) bool outline of a region: its pixels with a 4-neighbour outside it (beyond the box
    counts as inside), those on the box edges that are image borders (top, bottom, left, right) left out."""
    er = cv2.erode(model.astype(np.uint8), _CROSS, borderType=cv2.BORDER_REPLICATE)
    outline = model & (er == 0)
    if border[0]:
        outline[0, :] = False
    if border[1]:
        outline[-1, :] = False
    if border[2]:
        outline[:, 0] = False
    if border[3]:
        outline[:, -1] = False
    return outline


def _silhouette_terms(cam: Camera, model: np.ndarray, labels: np.ndarray, depth: np.ndarray,
                      fg: np.ndarray, sdf: np.ndarray, sdf_gx: np.ndarray, sdf_gy: np.ndarray,
                      outline_weight: float, coverage_weight: float, scale_px: float,
                      offset: tuple[int, int] = (0, 0), border: tuple[bool, bool, bool, bool] = (True,) * 4
                      ) -> list[tuple]:
    """Outline and coverage residuals of one model region against one target mask.

    All images may be a crop of the view whose top-left pixel is ``offset``
    ``(u0, v0)``; ``border`` says which crop edges (top, bottom, left, right)
    are image borders (model pixels there are not outline pixels).

    Args:
        model: (h, w) bool region of the model (its silhouette, or the pixels of
            one colour class of parts).
        labels, depth: the rendered region and depth images.
        fg, sdf, sdf_gx, sdf_gy: the target mask, its (smoothed) signed distance
            field and the field's gradients.

    Returns:
        chunks ``(r, w, part, p_world, g_world, scale)`` of (N,) / (N, 3) arrays.
    """
    chunks = []
    u0, v0 = offset
    vv, uu = np.nonzero(_outline(model, border))
    if len(uu) and outline_weight > 0:
        idx, sw = _stride_sample(len(uu), MAX_OUTLINE_PER_VIEW)
        vv, uu = vv[idx], uu[idx]
        part = labels[vv, uu].astype(np.int64) - 1
        p_cam, p_world = _points_from_pixels(cam, (uu + u0).astype(float), (vv + v0).astype(float),
                                             depth[vv, uu].astype(float))
        r = sdf[vv, uu].astype(float) + 0.5
        g = np.stack([sdf_gx[vv, uu], sdf_gy[vv, uu]], 1).astype(float)
        chunks.append((r, np.full(len(r), outline_weight * sw), part, p_world,
                       _world_gradient(cam, p_cam, g), np.full(len(r), scale_px)))
    # coverage: target pixels outside the region, pulled by their nearest region pixel
    unc = fg & ~model
    qv, qu = np.nonzero(unc)
    if len(qu) and model.any() and coverage_weight > 0:
        idx, sw = _stride_sample(len(qu), MAX_COVERAGE_PER_VIEW)
        qv, qu = qv[idx], qu[idx]
        _, lab = cv2.distanceTransformWithLabels((~model).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
        mv, mu = np.nonzero(model)           # raster order = label order
        k = lab[qv, qu].astype(np.int64) - 1
        mv, mu = mv[k], mu[k]
        d = np.stack([qu - mu, qv - mv], 1).astype(float)
        dist = np.linalg.norm(d, axis=1)
        n = d / np.maximum(dist, 1e-9)[:, None]
        part = labels[mv, mu].astype(np.int64) - 1
        p_cam, p_world = _points_from_pixels(cam, (mu + u0).astype(float), (mv + v0).astype(float),
                                             depth[mv, mu].astype(float))
        chunks.append((dist, np.full(len(dist), coverage_weight * sw), part, p_world,
                       _world_gradient(cam, p_cam, -n), np.full(len(dist), scale_px)))
    return chunks


def _view_terms(i: int, lv: _LevelView, labels: np.ndarray, depth: np.ndarray, n_parts: int,
                options: FitOptions, use_edges: bool, scale_px: float) -> dict[str, np.ndarray]:
    """Residuals of one view (see the module docstring); computed in the box around model and foreground."""
    cam = lv.camera
    H, W = labels.shape
    full_model = labels > 0
    rows_any = np.flatnonzero(full_model.any(axis=1))
    cols_any = np.flatnonzero(full_model.any(axis=0))
    if len(rows_any) == 0:
        return {}
    y0, y1, x0, x1 = rows_any[0], rows_any[-1] + 1, cols_any[0], cols_any[-1] + 1
    if lv.fg_box is not None:
        y0, y1 = min(y0, lv.fg_box[0]), max(y1, lv.fg_box[1])
        x0, x1 = min(x0, lv.fg_box[2]), max(x1, lv.fg_box[3])
    y0, x0 = max(0, y0 - ROI_MARGIN), max(0, x0 - ROI_MARGIN)
    y1, x1 = min(H, y1 + ROI_MARGIN), min(W, x1 + ROI_MARGIN)
    roi = (slice(y0, y1), slice(x0, x1))
    border = (y0 == 0, y1 == H, x0 == 0, x1 == W)
    labels_c, depth_c = labels[roi], depth[roi]
    model = full_model[roi]
    terms = _silhouette_terms
    if FAST_TERMS:
        from .fitterms import silhouette_terms as terms
    chunks = terms(cam, model, labels_c, depth_c, lv.fg[roi], lv.sdf[roi], lv.sdf_gx[roi],
                   lv.sdf_gy[roi], options.outline_weight, options.coverage_weight, scale_px, (x0, y0), border)
    # colour classes: the same terms per group of similarly coloured parts
    for cls in lv.classes:
        region = cls.part_lut[labels_c]
        chunks += terms(cam, region, labels_c, depth_c, cls.fg[roi], cls.sdf[roi], cls.sdf_gx[roi],
                        cls.sdf_gy[roi], options.colour_weight, options.colour_weight, scale_px, (x0, y0), border)
    # edges: occluding contours inside the silhouette against image edges
    if use_edges and lv.edge_dt is not None:
        lab = labels.astype(np.int32)            # full view (the box above is for the silhouettes)
        dep = np.where(full_model, depth, np.inf)
        occl = np.zeros_like(full_model)
        for dv, du in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            nb_lab = np.roll(lab, (-dv, -du), axis=(0, 1))
            nb_dep = np.roll(dep, (-dv, -du), axis=(0, 1))
            occl |= full_model & (nb_lab > 0) & (nb_lab != lab) & (nb_dep > depth + DEPTH_JUMP)
        occl[0, :] = occl[-1, :] = False
        occl[:, 0] = occl[:, -1] = False
        ev, eu = np.nonzero(occl)
        if len(eu):
            idx, sw = _stride_sample(len(eu), MAX_OUTLINE_PER_VIEW)
            ev, eu = ev[idx], eu[idx]
            part = labels[ev, eu].astype(np.int64) - 1
            p_cam, p_world = _points_from_pixels(cam, eu.astype(float), ev.astype(float), depth[ev, eu].astype(float))
            r = lv.edge_dt[ev, eu].astype(float)
            g = np.stack([lv.edge_gx[ev, eu], lv.edge_gy[ev, eu]], 1).astype(float)
            chunks.append((r, np.full(len(r), options.edge_weight * sw), part, p_world,
                           _world_gradient(cam, p_cam, g), np.full(len(r), EDGE_SCALE_PX)))
    if not chunks:
        return {}
    r, wt, part, pw, gw, sc = (np.concatenate(c) for c in zip(*chunks))
    return {"r": r, "w": wt, "part": part, "group": i * n_parts + part, "p_world": pw, "g_world": gw,
            "scale": sc}


def _evaluate(renderer, lviews: list[_LevelView], T: np.ndarray, n_parts: int, options: FitOptions,
              use_edges: bool, scale_px: float) -> _Terms:
    keys = ("r", "w", "part", "group", "p_world", "g_world", "scale")
    acc = {k: [] for k in keys}
    masks, labels_all = [], []
    for i, lv in enumerate(lviews):
        labels, depth = renderer.render(T, i)
        masks.append(labels > 0)
        labels_all.append(labels)
        t = _view_terms(i, lv, labels, depth, n_parts, options, use_edges, scale_px)
        for k in keys:
            if t:
                acc[k].append(t[k])
    if not acc["r"]:
        z = np.zeros(0)
        return _Terms(z, z, z.astype(np.int64), z.astype(np.int64), np.zeros((0, 3)), np.zeros((0, 3)), z,
                      masks, labels_all)
    cat = {k: np.concatenate(v) for k, v in acc.items()}
    return _Terms(cat["r"], cat["w"], cat["group"], cat["part"], cat["p_world"], cat["g_world"],
                  cat["scale"], masks, labels_all)


def _cauchy(r: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cauchy loss ``c^2/2 log(1 + (r/c)^2)`` and its IRLS weight ``1/(1 + (r/c)^2)``."""
    q = (r / c) ** 2
    return 0.5 * c * c * np.log1p(q), 1.0 / (1.0 + q)


def _group_weights(terms: _Terms, n_views: int, n_parts: int, scale_px: float) -> np.ndarray:
    """(n_views * n_parts,) weights: 1, or less for a group far off the other views."""
    G = np.ones(n_views * n_parts)
    if len(terms.r) == 0:
        return G
    a = np.abs(terms.r)
    # each group's median at once: sorted by group, then by |r| within the group; the middle
    # element(s) of each run (the same values as np.median of each group: 0.5 (x + y) is exact)
    order = np.lexsort((a, terms.group))
    g_sorted, a_sorted = terms.group[order], a[order]
    groups = np.arange(n_views * n_parts)
    starts = np.searchsorted(g_sorted, groups)
    cnt = np.searchsorted(g_sorted, groups, side="right") - starts
    lo = np.clip(starts + (cnt - 1) // 2, 0, len(a) - 1)
    hi = np.clip(starts + cnt // 2, 0, len(a) - 1)
    med = np.where(cnt >= GROUP_MIN_COUNT, 0.5 * (a_sorted[lo] + a_sorted[hi]), np.nan)
    med = med.reshape(n_views, n_parts)
    for j in range(n_parts):
        col = med[:, j]
        ok = np.isfinite(col)
        if ok.sum() < 3:
            continue
        ref = max(float(np.median(col[ok])), scale_px)
        for c in np.flatnonzero(ok):
            if col[c] > GROUP_OUTLIER_RATIO * ref:
                G[c * n_parts + j] = (GROUP_OUTLIER_RATIO * ref / col[c]) ** 2
    return G


def _cost(terms: _Terms, G: np.ndarray) -> float:
    if len(terms.r) == 0:
        return 0.0
    rho, _ = _cauchy(terms.r, terms.scale)
    return float(np.sum(terms.w * G[terms.group] * rho))


class _Kinematics:
    """Column geometry for the point Jacobian of many points at once."""

    def __init__(self, body: Body):
        lay = body.layout
        self.n = lay.n
        self.col_part, self.col_code = lay.column_arrays()
        P = len(body.parts)
        self.chain_mask = np.zeros((P, lay.n), bool)
        for j in range(P):
            self.chain_mask[j, lay.chain_columns(j)] = True

    def rows(self, T: np.ndarray, part: np.ndarray, p_world: np.ndarray, g_world: np.ndarray) -> np.ndarray:
        """(N, n) d r / d delta given d r / d p_world (N, 3) (the paper's eq. 8 chained)."""
        Rk = T[self.col_part, :3, :3]                                   # (n, 3, 3)
        ok = T[self.col_part, :3, 3]                                    # (n, 3)
        is_rot = self.col_code >= 3
        axis = Rk[np.arange(self.n), :, self.col_code % 3]              # (n, 3)
        # translation columns: dp = axis; rotation columns: dp = axis x (p - o), and
        # g . (a x (p - o)) = a . (p x g) - g . (a x o)
        rot = np.cross(p_world, g_world) @ axis.T - g_world @ np.cross(axis, ok).T
        rows = np.where(is_rot[None, :], rot, g_world @ axis.T)
        return rows * self.chain_mask[part]


def _shape_rows(body: Body, T: np.ndarray, groups: list[list[int]], part: np.ndarray,
                p_world: np.ndarray, g_world: np.ndarray) -> np.ndarray:
    """(N, 2 + G) d r / d (log scale, log length factors, log girth) for points fixed on their parts.

    Scaling the body by ``s`` about its root moves a point by ``(p - t_root) d log s``;
    a length factor of group ``G`` moves it along every joint offset in its chain
    whose parent is in ``G``, and along the part's own z axis if the part is in ``G``;
    the girth moves it away from its part's z axis, by its offset across that axis.
    """
    P = len(body.parts)
    root = int(np.flatnonzero(body.parent_index < 0)[0])
    out = np.empty((len(part), 2 + len(groups)))
    out[:, 0] = np.einsum("nd,nd->n", g_world, p_world - T[root, :3, 3])
    par = body.parent_index
    off = body.joint_offsets
    zax = T[part, :3, 2]                                                 # (N, 3)
    pz = np.einsum("nd,nd->n", zax, p_world - T[part, :3, 3])
    for gi, members in enumerate(groups):
        inG = np.zeros(P, bool)
        inG[members] = True
        V = np.zeros((P, 3))
        for k in range(P):
            for a in body.ancestors[k]:
                if par[a] >= 0 and inG[par[a]]:
                    V[k] += T[par[a], :3, :3] @ off[a]
        d = V[part] + np.where(inG[part], pz, 0.0)[:, None] * zax
        out[:, 1 + gi] = np.einsum("nd,nd->n", g_world, d)
    out[:, -1] = np.einsum("nd,nd->n", g_world, p_world - T[part, :3, 3] - pz[:, None] * zax)
    return out
