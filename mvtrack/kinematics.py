"""Forward kinematics, pose increments and the point Jacobian (paper eqs. 1, 2, 7, 8).

Pure functions on numpy arrays; no I/O.

A :class:`Pose` holds each part's *local* rotation (``R_world_part`` for the
root, ``R_parent_part`` otherwise) and the root's position. The chain of a part
is ``T_world_part = T_world_root @ ... @ T_parent_part`` with
``T_parent_part = [R_local, joint]`` (the joint offset is fixed in the parent
frame, as in the paper's model).

The increment of the motion parameters (the paper's ``Phi``) moves every part
about its own axes: ``R_local <- R_local @ exp(w)`` for the rotation dofs ``w``
of that part (eq. 2 integrated exactly), and the root's translation dofs ``S``
are expressed in the root's own frame, ``t_root <- t_root + R_root S`` (eq. 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .body import DOF_NAMES, Body
from .rotations import exp_so3, orthonormalize


@dataclass(frozen=True)
class Pose:
    """Articulated pose: ``R_local`` (P, 3, 3) and ``t_root`` (3,)."""

    R_local: np.ndarray
    t_root: np.ndarray

    def copy(self) -> "Pose":
        return Pose(self.R_local.copy(), self.t_root.copy())


def rest_pose(body: Body) -> Pose:
    P = len(body.parts)
    return Pose(np.tile(np.eye(3), (P, 1, 1)), np.array(body.parts[0].joint, float))


def forward_kinematics(body: Body, pose: Pose) -> np.ndarray:
    """Pose -> (P, 4, 4) ``T_world_part`` of every part (body order)."""
    P = len(body.parts)
    T = np.zeros((P, 4, 4))
    T[:, 3, 3] = 1.0
    for j in range(P):
        place_part(body, pose, T, j)
    return T


def place_part(body: Body, pose: Pose, T: np.ndarray, j: int) -> None:
    """Set ``T[j]`` (4, 4) ``T_world_part`` of part ``j`` from its parent's ``T`` (already placed) and
    ``pose`` (the one step of :func:`forward_kinematics`, shared with partial recomputations)."""
    p = body.parent_index[j]
    if p < 0:
        T[j, :3, :3] = pose.R_local[j]
        T[j, :3, 3] = pose.t_root
    else:
        Tp = T[p]
        T[j, :3, :3] = Tp[:3, :3] @ pose.R_local[j]
        T[j, :3, 3] = Tp[:3, :3] @ body.joint_offsets[j] + Tp[:3, 3]


def pose_from_world(body: Body, T_world_part: np.ndarray) -> Pose:
    """(P, 4, 4) world transforms -> Pose (child translations are implied by joints)."""
    par = body.parent_index
    R = np.empty((len(body.parts), 3, 3))
    for j in range(len(body.parts)):
        Rw = T_world_part[j, :3, :3]
        R[j] = Rw if par[j] < 0 else T_world_part[par[j], :3, :3].T @ Rw
    root = int(np.flatnonzero(par < 0)[0])
    return Pose(R, np.array(T_world_part[root, :3, 3], float))


def joint_inconsistency(body: Body, T_world_part: np.ndarray) -> float:
    """Max distance (m) between given child origins and those the joints imply."""
    T_fk = forward_kinematics(body, pose_from_world(body, T_world_part))
    return float(np.abs(T_fk[:, :3, 3] - T_world_part[:, :3, 3]).max())


def apply_increment(body: Body, pose: Pose, delta: np.ndarray) -> Pose:
    """Integrate a motion vector ``delta`` (n,) onto ``pose`` (exact exp map).

    A part's translation dofs move the root along the part's own axes (before its
    rotation increment); its rotation dofs turn it, ``R_local <- R_local exp(w)``
    (projected back onto a rotation).
    """
    lay = body.layout
    delta = np.asarray(delta, float)
    if delta.shape != (lay.n,):
        raise ValueError(f"delta: expected shape ({lay.n},), got {delta.shape}")
    part, code = lay.column_arrays()
    V = np.zeros((len(body.parts), 6))
    V[part, code] = delta
    R = pose.R_local.copy()
    t = pose.t_root.copy()
    for j in np.flatnonzero(np.any(V[:, :3] != 0, axis=1)):
        t = t + R[j] @ V[j, :3]
    rot = np.flatnonzero(np.any(V[:, 3:] != 0, axis=1))
    if len(rot):
        R[rot] = orthonormalize(R[rot] @ exp_so3(V[rot, 3:]))
    return Pose(R, t)


def increment_between(body: Body, pose_a: Pose, pose_b: Pose) -> np.ndarray:
    """A motion vector taking ``pose_a`` towards ``pose_b`` on the body's dofs.

    Exact where every changed rotation lies within the part's dofs; otherwise
    the projection onto them. Used for motion prediction and tests.
    """
    from .rotations import log_so3

    lay = body.layout
    out = np.zeros(lay.n)
    for j, part in enumerate(body.parts):
        sl = lay.part_slice(j)
        if sl.stop == sl.start:
            continue
        w = log_so3(pose_a.R_local[j].T @ pose_b.R_local[j])
        s = pose_a.R_local[j].T @ (pose_b.t_root - pose_a.t_root) if body.parent_index[j] < 0 else np.zeros(3)
        v = np.concatenate([s, w])
        for k, d in zip(range(sl.start, sl.stop), part.dof):
            out[k] = v[DOF_NAMES.index(d)]
    return out


def point_jacobian(body: Body, T_world_part: np.ndarray, part: int,
                   p_world: np.ndarray) -> np.ndarray:
    """The paper's eq. (8): d p_world / d Phi for points on one part.

    Args:
        T_world_part: (P, 4, 4) current pose.
        part: index of the part the points belong to.
        p_world: (N, 3) points (world).

    Returns:
        (N, 3, n) Jacobian; columns outside the part's chain are zero.
    """
    lay = body.layout
    p_world = np.atleast_2d(p_world)
    J = np.zeros((len(p_world), 3, lay.n))
    for k in lay.chain_columns(part):
        j, d = lay.columns[k]
        code = DOF_NAMES.index(d)
        Rk = T_world_part[j, :3, :3]
        if code < 3:
            J[:, :, k] = Rk[:, code]
        else:
            axis = Rk[:, code - 3]
            J[:, :, k] = np.cross(axis, p_world - T_world_part[j, :3, 3])
    return J


def markers_world(body: Body, T_world_part: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Names and (M, 3) world positions of all body markers."""
    names, pts = [], []
    for m, j, p in body.marker_list:
        names.append(m)
        pts.append(T_world_part[j, :3, :3] @ p + T_world_part[j, :3, 3])
    return names, np.array(pts).reshape(-1, 3)
