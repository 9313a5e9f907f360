"""The joint bundle adjustment of a board calibration, and the projection helpers it shares.

:func:`bundle_adjust` refines all cameras' intrinsics and extrinsics and all
board poses over all observations (``scipy.optimize.least_squares`` with a
sparse analytic Jacobian and a robust loss, imported when it runs). Also the
vectorised Rodrigues formula (:func:`rotvec_to_matrix`), :func:`project_points`,
the distortion models and the tolerances of the adjustment. Pure computation
on arrays.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .camera import project_cam
from .rotations import inv_T, log_so3, make_T
from .targets import Target

if TYPE_CHECKING:
    from .boards import Detection

log = logging.getLogger(__name__)

# ---- tolerances and tuning constants ------------------------------------------------
#: Scale (px) of the soft-L1 robust loss of the bundle adjustment and object fit.
ROBUST_SCALE_PX = 1.0
#: After a first adjustment, points off by more than max(OUTLIER_MIN_PX,
#: OUTLIER_REL x median) are dropped and the adjustment is run again.
OUTLIER_MIN_PX = 1.5
OUTLIER_REL = 8.0
#: Convergence of least squares (relative).
LSQ_TOL = 1e-10
#: Inner LSMR solves of the trust-region steps (sparse Jacobian): tight, or
#: the ill-conditioned intrinsics make the outer iteration crawl.
LSMR_TOL = 1e-14
LSMR_MAXITER = 5000
#: Distortion models: which of [k1, k2, p1, p2, k3] are estimated.
DISTORTION_MODELS = {
    "none": (),
    "k1": (0,),
    "k1k2": (0, 1),
    "k1k2p1p2": (0, 1, 2, 3),
    "full": (0, 1, 2, 3, 4),
}
#: The distortion model when none is named (``auto``: chosen per rig by
#: :func:`mvtrack.calibrate.select_distortion` among :data:`mvtrack.calibrate.AUTO_DISTORTION`).
DEFAULT_DISTORTION = "auto"


# ---- small vector helpers -----------------------------------------------------------
def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) matrices (vectorised Rodrigues)."""
    r = np.atleast_2d(np.asarray(r, float))
    th = np.linalg.norm(r, axis=1)
    small = th < 1e-12
    ths = np.where(small, 1.0, th)
    k = r / ths[:, None]
    K = np.zeros((len(r), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -k[:, 2], k[:, 1]
    K[:, 1, 0], K[:, 1, 2] = k[:, 2], -k[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.where(small, 0.0, np.sin(th))[:, None, None]
    c = np.where(small, 0.0, 1.0 - np.cos(th))[:, None, None]
    R = np.eye(3)[None] + s * K + c * (K @ K)
    if np.any(small):  # first order for tiny angles
        Ks = np.zeros((int(small.sum()), 3, 3))
        rs = r[small]
        Ks[:, 0, 1], Ks[:, 0, 2] = -rs[:, 2], rs[:, 1]
        Ks[:, 1, 0], Ks[:, 1, 2] = rs[:, 2], -rs[:, 0]
        Ks[:, 2, 0], Ks[:, 2, 1] = -rs[:, 1], rs[:, 0]
        R[small] = np.eye(3)[None] + Ks
    return R


def project_points(K: np.ndarray, dist: np.ndarray, T_cam_x: np.ndarray,
                   p_x: np.ndarray) -> np.ndarray:
    """(N, 3) points in frame x -> (N, 2) pixels through ``T_cam_x`` (4, 4)."""
    p_cam = np.asarray(p_x, float) @ T_cam_x[:3, :3].T + T_cam_x[:3, 3]
    return project_cam(K, dist, p_cam)


# ---- bundle adjustment --------------------------------------------------------------
@dataclass
class _Problem:
    """Flattened observations and the parameter layout of the joint adjustment."""

    cam_idx: np.ndarray      # (M,) camera index of each point
    frame_slot: np.ndarray   # (M,) index into the frame list (-1: the reference frame)
    X: np.ndarray            # (M, 3) board points
    uv: np.ndarray           # (M, 2) observed pixels
    est: tuple[int, ...]     # estimated distortion coefficients
    n_intr: int              # intrinsic parameters per camera (0 when fixed)
    n_cam: int
    frames: list[int]        # non-reference frames, slot order
    T_world_ref: np.ndarray
    fixed_K: list[np.ndarray]
    fixed_dist: list[np.ndarray]

    @property
    def cam_block(self) -> int:
        return self.n_intr + 6


def _pack(prob: _Problem, Ks, dists, T_wc: dict[int, np.ndarray], T_wb: dict[int, np.ndarray]) -> np.ndarray:
    x = []
    for c in range(prob.n_cam):
        if prob.n_intr:
            K = Ks[c]
            x += [K[0, 0], K[1, 1], K[0, 2], K[1, 2]] + [dists[c][i] for i in prob.est]
        T_cw = inv_T(T_wc[c])
        x += list(log_so3(T_cw[:3, :3])) + list(T_cw[:3, 3])
    for f in prob.frames:
        x += list(log_so3(T_wb[f][:3, :3])) + list(T_wb[f][:3, 3])
    return np.array(x, float)


def _unpack(prob: _Problem, x: np.ndarray):
    """-> Ks (C, 3, 3), dists (C, 5), R_cam_world (C, 3, 3), t_cam_world (C, 3), R_wb (F, 3, 3), t_wb (F, 3)."""
    C = prob.n_cam
    cb = x[: C * prob.cam_block].reshape(C, prob.cam_block)
    Ks = np.zeros((C, 3, 3))
    dists = np.zeros((C, 5))
    if prob.n_intr:
        Ks[:, 0, 0], Ks[:, 1, 1], Ks[:, 0, 2], Ks[:, 1, 2] = cb[:, 0], cb[:, 1], cb[:, 2], cb[:, 3]
        Ks[:, 2, 2] = 1.0
        for j, i in enumerate(prob.est):
            dists[:, i] = cb[:, 4 + j]
    else:
        Ks = np.array(prob.fixed_K)
        dists = np.array(prob.fixed_dist)
    R_cw = rotvec_to_matrix(cb[:, prob.n_intr:prob.n_intr + 3])
    t_cw = cb[:, prob.n_intr + 3:prob.n_intr + 6]
    fb = x[C * prob.cam_block:].reshape(-1, 6)
    R_wb = rotvec_to_matrix(fb[:, :3]) if len(fb) else np.zeros((0, 3, 3))
    t_wb = fb[:, 3:]
    return Ks, dists, R_cw, t_cw, R_wb, t_wb


def _left_jacobian(r: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) left Jacobians of SO(3): exp(r + d) ~ exp(J d) exp(r)."""
    th = np.linalg.norm(r, axis=1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    K = np.zeros((len(r), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -r[:, 2], r[:, 1]
    K[:, 1, 0], K[:, 1, 2] = r[:, 2], -r[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -r[:, 1], r[:, 0]
    a = np.where(small, 0.5, (1 - np.cos(ths)) / ths**2)[:, None, None]
    b = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths**3)[:, None, None]
    return np.eye(3)[None] + a * K + b * (K @ K)


def _skew_n(v: np.ndarray) -> np.ndarray:
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def _model(x: np.ndarray, prob: _Problem, jac: bool = False):
    """Projected pixels (M, 2) and, with ``jac``, the sparse Jacobian (2M, n) of the adjustment."""
    C = prob.n_cam
    Ks, dists, R_cw, t_cw, R_wb, t_wb = _unpack(prob, x)
    R_all = np.concatenate([R_wb, prob.T_world_ref[None, :3, :3]])
    t_all = np.concatenate([t_wb, prob.T_world_ref[None, :3, 3]])
    fs = prob.frame_slot  # -1 picks the appended reference pose
    q_w = np.einsum("nij,nj->ni", R_all[fs], prob.X)
    p_w = q_w + t_all[fs]
    ci = prob.cam_idx
    q_c = np.einsum("nij,nj->ni", R_cw[ci], p_w)
    p_c = q_c + t_cw[ci]
    z = np.where(np.abs(p_c[:, 2]) < 1e-9, 1e-9, p_c[:, 2])
    xn, yn = p_c[:, 0] / z, p_c[:, 1] / z
    k1, k2, p1, p2, k3 = dists[ci].T
    r2 = xn * xn + yn * yn
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    fx, fy, cx, cy = Ks[ci, 0, 0], Ks[ci, 1, 1], Ks[ci, 0, 2], Ks[ci, 1, 2]
    uv = np.stack([fx * xd + Ks[ci, 0, 1] * yd + cx, fy * yd + cy], axis=1)
    if not jac:
        return uv, None
    from scipy.sparse import csr_matrix

    M = len(xn)
    # d(xd, yd)/d(xn, yn)
    dr = k1 + 2 * k2 * r2 + 3 * k3 * r2**2
    D = np.empty((M, 2, 2))
    D[:, 0, 0] = radial + 2 * xn * xn * dr + 2 * p1 * yn + 6 * p2 * xn
    D[:, 0, 1] = 2 * xn * yn * dr + 2 * p1 * xn + 2 * p2 * yn
    D[:, 1, 0] = D[:, 0, 1]
    D[:, 1, 1] = radial + 2 * yn * yn * dr + 6 * p1 * yn + 2 * p2 * xn
    Dn = np.zeros((M, 2, 3))  # d(xn, yn)/d p_c
    Dn[:, 0, 0] = 1 / z
    Dn[:, 0, 2] = -xn / z
    Dn[:, 1, 1] = 1 / z
    Dn[:, 1, 2] = -yn / z
    F = np.zeros((M, 2, 2))
    F[:, 0, 0], F[:, 0, 1], F[:, 1, 1] = fx, Ks[ci, 0, 1], fy
    J_pc = F @ D @ Dn                                       # (M, 2, 3)
    blocks = []                                             # (M, 2, k) per parameter group
    cols = []                                               # (M, k) column indices
    base_c = ci * prob.cam_block
    if prob.n_intr:
        Ji = np.zeros((M, 2, prob.n_intr))
        Ji[:, 0, 0], Ji[:, 1, 1], Ji[:, 0, 2], Ji[:, 1, 3] = xd, yd, 1.0, 1.0
        ddist = {0: (xn * r2, yn * r2), 1: (xn * r2**2, yn * r2**2),
                 2: (2 * xn * yn, r2 + 2 * yn * yn), 3: (r2 + 2 * xn * xn, 2 * xn * yn),
                 4: (xn * r2**3, yn * r2**3)}
        for j, i in enumerate(prob.est):
            gx, gy = ddist[i]
            Ji[:, 0, 4 + j] = fx * gx + Ks[ci, 0, 1] * gy
            Ji[:, 1, 4 + j] = fy * gy
        blocks.append(Ji)
        cols.append(base_c[:, None] + np.arange(prob.n_intr)[None])
    rv_c = x[: C * prob.cam_block].reshape(C, prob.cam_block)[:, prob.n_intr:prob.n_intr + 3]
    J_rc = -_skew_n(q_c) @ _left_jacobian(rv_c)[ci]
    blocks.append(np.concatenate([J_pc @ J_rc, J_pc], axis=2))
    cols.append(base_c[:, None] + prob.n_intr + np.arange(6)[None])
    has = fs >= 0
    if np.any(has):
        fb = x[C * prob.cam_block:].reshape(-1, 6)
        J_pw = J_pc[has] @ R_cw[ci[has]]
        J_rb = -_skew_n(q_w[has]) @ _left_jacobian(fb[:, :3])[fs[has]]
        Jf = np.zeros((M, 2, 6))
        Jf[has] = np.concatenate([J_pw @ J_rb, J_pw], axis=2)
        colf = np.zeros((M, 6), np.int64)
        colf[has] = C * prob.cam_block + fs[has, None] * 6 + np.arange(6)[None]
        blocks.append(Jf)
        cols.append(colf)
    vals = np.concatenate(blocks, axis=2)                   # (M, 2, k)
    cidx = np.concatenate(cols, axis=1)                     # (M, k)
    valid = np.concatenate([np.ones((M, vals.shape[2] - (6 if np.any(has) else 0)), bool)]
                           + ([np.repeat(has[:, None], 6, axis=1)] if np.any(has) else []), axis=1)
    rows = (2 * np.arange(M))[:, None, None] + np.arange(2)[None, :, None]
    rows = np.broadcast_to(rows, vals.shape)
    cc = np.broadcast_to(cidx[:, None, :], vals.shape)
    vv = np.broadcast_to(valid[:, None, :], vals.shape)
    n = C * prob.cam_block + 6 * len(prob.frames)
    J = csr_matrix((vals[vv], (rows[vv], cc[vv])), shape=(2 * M, n))
    return uv, J


def _residuals(x: np.ndarray, prob: _Problem) -> np.ndarray:
    return (_model(x, prob)[0] - prob.uv).ravel()


def _jacobian(x: np.ndarray, prob: _Problem):
    return _model(x, prob, jac=True)[1]


def bundle_adjust(detections: list[Detection], target: Target, Ks, dists,
                  T_wc: dict[int, np.ndarray], T_wb: dict[int, np.ndarray], ref_frame: int,
                  n_cameras: int, model: str = DEFAULT_DISTORTION, fix_intrinsics: bool = False,
                  ) -> tuple[list[np.ndarray], list[np.ndarray], dict[int, np.ndarray],
                             dict[int, np.ndarray], np.ndarray, np.ndarray]:
    """Joint refinement of all cameras and board poses over all observations.

    Minimises the reprojection error of every board point in every view
    (``least_squares``, trust-region reflective, sparse finite-difference
    Jacobian, soft-L1 loss of scale :data:`ROBUST_SCALE_PX`). The reference
    frame's board pose stays fixed: it defines the world. A second pass drops
    gross outliers. Returns Ks, dists, T_world_cam, T_world_board, the final
    per-point residual norms (M,) and a (M,) mask of points kept.
    """
    from scipy.optimize import least_squares

    pts = target.points()
    frames = sorted({d.frame for d in detections} - {ref_frame})
    slot = {f: i for i, f in enumerate(frames)}
    slot[ref_frame] = -1
    cam_idx = np.concatenate([np.full(len(d.ids), d.camera) for d in detections])
    frame_slot = np.concatenate([np.full(len(d.ids), slot[d.frame]) for d in detections])
    X = np.concatenate([pts[d.ids] for d in detections])
    uv = np.concatenate([d.uv for d in detections])
    est = DISTORTION_MODELS[model]
    keep = np.ones(len(X), bool)
    x = None
    for it in range(2):
        prob = _Problem(cam_idx[keep], frame_slot[keep], X[keep], uv[keep], est,
                        0 if fix_intrinsics else 4 + len(est), n_cameras, frames, T_wb[ref_frame],
                        list(Ks), list(dists))
        x0 = _pack(prob, Ks, dists, T_wc, T_wb) if x is None else x
        res = least_squares(_residuals, x0, jac=_jacobian, method="trf", tr_solver="lsmr",
                            tr_options={"atol": LSMR_TOL, "btol": LSMR_TOL, "maxiter": LSMR_MAXITER},
                            loss="soft_l1", f_scale=ROBUST_SCALE_PX, x_scale="jac",
                            xtol=LSQ_TOL, ftol=LSQ_TOL, gtol=LSQ_TOL, max_nfev=200, args=(prob,))
        log.debug("bundle adjustment: %s after %d evaluations", res.message, res.nfev)
        x = res.x
        full = _Problem(cam_idx, frame_slot, X, uv, est, prob.n_intr, n_cameras, frames,
                        T_wb[ref_frame], list(Ks), list(dists))
        err = np.linalg.norm(_residuals(x, full).reshape(-1, 2), axis=1)
        limit = max(OUTLIER_MIN_PX, OUTLIER_REL * float(np.median(err)))
        new_keep = err <= limit
        if it == 0 and np.array_equal(new_keep, keep):
            break
        if it == 0:
            log.info("bundle adjustment: %d of %d points beyond %.2f px dropped",
                     int((~new_keep).sum()), len(err), limit)
            keep = new_keep
    Ks_o, dists_o, R_cw, t_cw, R_wb, t_wb = _unpack(prob, x)
    T_wc_o = {c: inv_T(make_T(R_cw[c], t_cw[c])) for c in range(n_cameras)}
    T_wb_o = {f: make_T(R_wb[slot[f]], t_wb[slot[f]]) for f in frames}
    T_wb_o[ref_frame] = T_wb[ref_frame]
    return list(Ks_o), list(dists_o), T_wc_o, T_wb_o, err, keep
