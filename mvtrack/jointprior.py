"""The prior on a pose's joint angles and the soft joint limits.

:func:`joint_prior` pulls the local rotation of every non-root part weakly
towards a reference (the rest pose, or the pose a fit starts from), stiffer
for twists, and keeps each joint softly within its :func:`joint_limits`
(knees and elbows bend one way); it returns the cost with its gradient and
Gauss-Newton Hessian in the motion vector, :func:`joint_prior_cost` the cost
alone. Pure array code.
"""

from __future__ import annotations

import numpy as np

from .body import Body
from .kinematics import Pose

# ---- tuning constants ---------------------------------------------------------
#: Prior on every non-root joint's rotation away from rest, ``JOINT_PRIOR / 2 *
#: sum(c_k w_k^2)`` for the local rotation vector ``w`` (rad), in units of the
#: full-resolution silhouette cost (divided by 4 per pyramid level). It only
#: decides what the silhouettes cannot see: the twist of nearly round parts,
#: which the factor on the z (long) axis makes stiffer.
JOINT_PRIOR = 10.0
TWIST_PRIOR_FACTOR = 4.0
#: Soft joint limits of the default body's parts (by name prefix; right side,
#: the left mirrors rx and rz), as ranges (deg) of the local rotation vector's
#: components (rx, ry, rz); ``None`` = unlimited. Knees and elbows bend one way
#: and barely twist, hips twist little: without them a bent knee can be faked by
#: twisting thigh and shin. Anatomical ranges as in :mod:`mvtrack.motions`.
JOINT_LIMITS_DEG = {
    "shin_r": ((-8.0, 8.0), (-5.0, 150.0), (-30.0, 30.0)),
    "forearm_r": ((-20.0, 10.0), (-150.0, 5.0), (-90.0, 90.0)),
    "thigh_r": ((-55.0, 30.0), (-130.0, 35.0), (-50.0, 50.0)),
    "chest": ((-35.0, 35.0), (-30.0, 60.0), (-45.0, 45.0)),
    "waist": ((-25.0, 25.0), (-30.0, 30.0), (-35.0, 35.0)),
    "head": ((-40.0, 40.0), (-50.0, 70.0), (-80.0, 80.0)),
}


def _inv_right_jacobian(w: np.ndarray) -> np.ndarray:
    """(3,) rotation vector -> (3, 3) ``d log(exp(w) exp(d)) / d d`` at ``d = 0``."""
    from .rotations import skew

    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 12.0
    c = 1.0 / th**2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th)) if th < np.pi - 1e-6 else 1.0 / th**2
    return np.eye(3) + 0.5 * K + c * (K @ K)


def joint_limits(body: Body) -> np.ndarray:
    """(P, 3, 2) limits (rad) of every part's local rotation vector (-inf/inf where free).

    From :data:`JOINT_LIMITS_DEG` by part name (``_l`` parts mirror the ``_r``
    entry's rx and rz); the root and unknown parts are free.
    """
    lim = np.tile(np.array([-np.inf, np.inf]), (len(body.parts), 3, 1))
    for j, name in enumerate(body.names):
        if body.parent_index[j] < 0:
            continue
        key, mirror = name, False
        if name not in JOINT_LIMITS_DEG and name.endswith("_l") and name[:-2] + "_r" in JOINT_LIMITS_DEG:
            key, mirror = name[:-2] + "_r", True
        if key not in JOINT_LIMITS_DEG:
            continue
        rng = np.radians(np.array(JOINT_LIMITS_DEG[key], float))
        if mirror:
            rng[0] = -rng[0][::-1]
            rng[2] = -rng[2][::-1]
        lim[j] = rng
    return lim


def _rotvecs(R: np.ndarray) -> np.ndarray:
    """(P, 3, 3) rotations -> (P, 3) rotation vectors (batched; exact near a half turn too)."""
    from .rotations import log_so3

    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) * 0.5, -1.0, 1.0)
    th = np.arccos(cos)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = np.where(th < 1e-6, 0.5, th / (2.0 * np.sin(np.maximum(th, 1e-12))))
    w = v * s[:, None]
    for j in np.flatnonzero(th > np.pi - 1e-3):
        w[j] = log_so3(R[j])
    return w


def _local_rotvecs(body: Body, pose: Pose) -> np.ndarray:
    """(P, 3) rotation vectors of the local rotations (from rest)."""
    return _rotvecs(pose.R_local)


def _prior_vecs(pose: Pose, reference: np.ndarray | None) -> np.ndarray:
    """(P, 3) rotation vectors of the local rotations relative to ``reference`` (None: rest)."""
    if reference is None:
        return _rotvecs(pose.R_local)
    return _rotvecs(np.swapaxes(reference, 1, 2) @ pose.R_local)


def joint_prior_cost(body: Body, pose: Pose, twist_factor: float = TWIST_PRIOR_FACTOR,
                     limit_weight: float = 0.0, limits: np.ndarray | None = None,
                     reference: np.ndarray | None = None) -> float:
    """The cost of :func:`joint_prior` alone."""
    free = body.parent_index >= 0
    c = np.array([1.0, 1.0, twist_factor])
    u = _prior_vecs(pose, reference)
    cost = 0.5 * float(np.sum(c * u[free] ** 2))
    if limit_weight > 0:
        w = _local_rotvecs(body, pose)
        lim = joint_limits(body) if limits is None else limits
        viol = np.maximum(w - lim[..., 1], 0.0) + np.minimum(w - lim[..., 0], 0.0)
        cost += 0.5 * limit_weight * float(np.sum(viol[free] ** 2))
    return cost


def joint_prior(body: Body, pose: Pose, twist_factor: float = TWIST_PRIOR_FACTOR,
                limit_weight: float = 0.0, limits: np.ndarray | None = None,
                reference: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Prior on the local rotations of the non-root parts, and soft joint limits.

    ``1/2 sum_j sum_k c_k u_jk^2`` with ``c = (1, 1, twist_factor)`` for the
    rotation vectors ``u_j`` of each local rotation relative to ``reference``
    ((P, 3, 3) local rotations; None: the rest pose), plus ``limit_weight / 2``
    times the squared excess of each component of the local rotation vector
    over its :func:`joint_limits`. Returns the cost, its gradient (n,) and its
    Gauss-Newton Hessian (n, n) with respect to the motion vector.
    """
    from .body import DOF_NAMES

    lay = body.layout
    c = np.array([1.0, 1.0, twist_factor])
    lim = joint_limits(body) if limits is None else limits
    W = _local_rotvecs(body, pose)
    U = W if reference is None else _prior_vecs(pose, reference)
    cost = 0.0
    g = np.zeros(lay.n)
    H = np.zeros((lay.n, lay.n))
    for j, part in enumerate(body.parts):
        if body.parent_index[j] < 0:
            continue
        w, u = W[j], U[j]
        viol = np.maximum(w - lim[j, :, 1], 0.0) + np.minimum(w - lim[j, :, 0], 0.0)
        cost += 0.5 * float(np.sum(c * u * u)) + 0.5 * limit_weight * float(np.sum(viol * viol))
        sl = lay.part_slice(j)
        if sl.stop == sl.start:
            continue
        axes = [DOF_NAMES.index(d) - 3 for d in part.dof]
        Ju = _inv_right_jacobian(u)[:, axes]         # (3, k): d u / d delta
        Jw = Ju if reference is None else _inv_right_jacobian(w)[:, axes]
        active = (viol != 0.0).astype(float) * limit_weight
        g[sl] = Ju.T @ (c * u) + Jw.T @ (active * viol)
        H[sl, sl] = Ju.T @ (c[:, None] * Ju) + Jw.T @ (active[:, None] * Jw)
    return cost, g, H
