"""Rotations and rigid transforms (pure numpy, no state).

Naming follows CONVENTIONS.md: ``R_a_b`` / ``T_a_b`` map points from frame
``b`` into frame ``a``. Rotation vectors and increments are ``(rx, ry, rz)``.
"""

from __future__ import annotations

import numpy as np

#: Below this angle (rad) the exponential/log maps use their Taylor series.
SMALL_ANGLE = 1e-8


def skew(w: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices, ``skew(w) @ v == cross(w, v)``."""
    w = np.asarray(w, dtype=float)
    if w.shape[-1:] != (3,):
        raise ValueError(f"w: expected shape (..., 3), got {w.shape}")
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return K


def small_rotation(w: np.ndarray) -> np.ndarray:
    """The paper's eq. (2): first-order rotation ``I + skew(w)`` (not orthonormal)."""
    return np.eye(3) + skew(np.asarray(w, dtype=float))


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) -> rotation matrices (..., 3, 3) (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    K = skew(w)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    small = th < SMALL_ANGLE
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0, np.sin(ths) / ths)
    b = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,), angle in [0, pi]."""
    R = np.asarray(R, dtype=float)
    c = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    th = float(np.arccos(c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return 0.5 * v
    if np.pi - th < 1e-4:
        # near pi: axis from the symmetric part
        S = 0.5 * (R + R.T)  # = c I + (1 - c) a a^T
        B = (S - c * np.eye(3)) / (1.0 - c)
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        i = int(np.argmax(axis))
        axis = B[i] / max(axis[i], 1e-12)
        axis /= np.linalg.norm(axis)
        if np.dot(axis, v) < 0:
            axis = -axis
        return th * axis
    return th / (2.0 * np.sin(th)) * v


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest proper rotations to ``R`` (..., 3, 3) (SVD projection)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    D = np.ones(U.shape[:-2] + (3,))
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3), (3,) -> (4, 4) homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform: ``T_b_a`` from ``T_a_b``."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """(4, 4), (N, 3) -> (N, 3): ``p_a = R_a_b p_b + t_a_b``."""
    p_b = np.asarray(p_b, dtype=float)
    return p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


_AXIS_ROT = {"x": rot_x, "y": rot_y, "z": rot_z}


def euler_to_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles (rad) in ``order`` (e.g. "zxy") -> (3, 3).

    ``R = R_order[0](a0) @ R_order[1](a1) @ R_order[2](a2)``, the BVH channel
    convention (rotations applied in the listed order about moving axes).
    """
    R = np.eye(3)
    for ax, a in zip(order.lower(), angles):
        R = R @ _AXIS_ROT[ax](a)
    return R


def matrix_to_euler(R: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix` (intrinsic angles, rad)."""
    from scipy.spatial.transform import Rotation

    # scipy: upper-case letters = intrinsic rotations
    return Rotation.from_matrix(orthonormalize(R)).as_euler(order.upper())


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (rad) of the relative rotation between two rotations."""
    c = (np.trace(R_a.T @ R_b) - 1.0) * 0.5
    return float(np.arccos(np.clip(c, -1.0, 1.0)))
