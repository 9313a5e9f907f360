"""The pinhole camera with OpenCV distortion (pure math, no I/O).

Axes follow OpenCV (x right, y down, z forward); pixel ``(u, v)`` with the
centre of the top-left pixel at ``(0, 0)``. Extrinsics are ``R_world_cam``,
``t_world_cam`` (the paper's eq. 5: ``p_world = R_world_cam p_cam + t_world_cam``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .rotations import inv_T, make_T

#: Points closer than this to the camera plane (m) are treated as behind it.
MIN_DEPTH = 1e-6


def _frozen(a) -> np.ndarray:
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Camera:
    """One calibrated view.

    Attributes:
        name: camera name from the rig.
        size: ``(width, height)`` of the view in pixels.
        K: (3, 3) intrinsics in the pixels of the stored view.
        dist: (5,) OpenCV distortion ``[k1, k2, p1, p2, k3]``.
        R_world_cam: (3, 3).
        t_world_cam: (3,), the camera centre in world.
    """

    name: str
    size: tuple[int, int]
    K: np.ndarray = field(default_factory=lambda: _frozen(np.eye(3)))
    dist: np.ndarray = field(default_factory=lambda: _frozen(np.zeros(5)))
    R_world_cam: np.ndarray = field(default_factory=lambda: _frozen(np.eye(3)))
    t_world_cam: np.ndarray = field(default_factory=lambda: _frozen(np.zeros(3)))
    calibrated: bool = True

    def __post_init__(self):
        object.__setattr__(self, "size", (int(self.size[0]), int(self.size[1])))
        for name in ("K", "dist", "R_world_cam", "t_world_cam"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))

    # ---- derived --------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def T_world_cam(self) -> np.ndarray:
        return make_T(self.R_world_cam, self.t_world_cam)

    @property
    def T_cam_world(self) -> np.ndarray:
        return inv_T(self.T_world_cam)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def replace(self, **kw) -> "Camera":
        from dataclasses import replace

        return replace(self, **kw)

    def scaled(self, s: float) -> "Camera":
        """The same camera for an image resized by ``s`` (pyramid levels).

        Pixel centres map as ``u' = s (u + 0.5) - 0.5``.
        """
        K = np.array(self.K)
        K[0, 0] *= s
        K[1, 1] *= s
        K[0, 2] = s * (K[0, 2] + 0.5) - 0.5
        K[1, 2] = s * (K[1, 2] + 0.5) - 0.5
        size = (int(round(self.size[0] * s)), int(round(self.size[1] * s)))
        return self.replace(K=K, size=size)

    # ---- geometry ---------------------------------------------------------------
    def world_to_cam(self, p_world: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3)."""
        return (np.asarray(p_world, float) - self.t_world_cam) @ self.R_world_cam

    def cam_to_world(self, p_cam: np.ndarray) -> np.ndarray:
        return np.asarray(p_cam, float) @ self.R_world_cam.T + self.t_world_cam

    def project(self, p_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points -> ((N, 2) pixels, (N,) depth z_cam), with distortion."""
        p_cam = self.world_to_cam(np.atleast_2d(p_world))
        return project_cam(self.K, self.dist, p_cam), p_cam[:, 2]


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, 2) normalised coordinates -> distorted, OpenCV's 5-term model."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def project_cam(K: np.ndarray, dist: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) pixels (OpenCV model)."""
    p_cam = np.atleast_2d(np.asarray(p_cam, float))
    z = np.where(np.abs(p_cam[:, 2]) < MIN_DEPTH, MIN_DEPTH, p_cam[:, 2])
    xy = p_cam[:, :2] / z[:, None]
    if np.any(dist != 0):
        xy = distort_normalized(xy, dist)
    return np.stack([K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2],
                     K[1, 1] * xy[:, 1] + K[1, 2]], axis=1)


def projection_jacobian(K: np.ndarray, dist: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """d(u, v)/d(p_cam): (N, 3) -> (N, 2, 3), distortion included (analytic)."""
    p_cam = np.atleast_2d(np.asarray(p_cam, float))
    X, Y, Z = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2]
    x, y = X / Z, Y / Z
    n = len(p_cam)
    # d(x, y)/d(X, Y, Z)
    dxy = np.zeros((n, 2, 3))
    dxy[:, 0, 0] = 1 / Z
    dxy[:, 0, 2] = -X / Z**2
    dxy[:, 1, 1] = 1 / Z
    dxy[:, 1, 2] = -Y / Z**2
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    dradial = k1 + 2 * k2 * r2 + 3 * k3 * r2**2  # d radial / d r2
    # d(xd, yd)/d(x, y)
    D = np.zeros((n, 2, 2))
    D[:, 0, 0] = radial + x * dradial * 2 * x + 2 * p1 * y + p2 * (2 * x + 4 * x)
    D[:, 0, 1] = x * dradial * 2 * y + 2 * p1 * x + p2 * 2 * y
    D[:, 1, 0] = y * dradial * 2 * x + p1 * 2 * x + 2 * p2 * y
    D[:, 1, 1] = radial + y * dradial * 2 * y + p1 * (2 * y + 4 * y) + 2 * p2 * x
    Kxy = np.array([[K[0, 0], K[0, 1]], [0.0, K[1, 1]]])
    return np.einsum("ij,njk,nkl->nil", Kxy, D, dxy)


def backproject(K: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Pinhole back-projection: (N, 2) pixels, (N,) depths -> (N, 3) p_cam.

    For an undistorted image (the tracker works on undistorted views).
    """
    uv = np.atleast_2d(np.asarray(uv, float))
    z = np.asarray(z, float)
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * (uv[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * z, y * z, z], axis=1)


def image_displacement(fx: float, fy: float, uv_c: np.ndarray, z: np.ndarray,
                       dp_cam: np.ndarray) -> np.ndarray:
    """The paper's eq. (4): small 3D displacement -> image displacement.

    ``uv_c``: (N, 2) pixel coordinates relative to the principal point
    (the paper's X, Y); ``z``: (N,); ``dp_cam``: (N, 3). Returns (N, 2)
    ``(dX, dY) = ((fx dx - X dz) / z, (fy dy - Y dz) / z)``.
    """
    dp_cam = np.atleast_2d(dp_cam)
    du = (fx * dp_cam[:, 0] - uv_c[:, 0] * dp_cam[:, 2]) / z
    dv = (fy * dp_cam[:, 1] - uv_c[:, 1] * dp_cam[:, 2]) / z
    return np.stack([du, dv], axis=1)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """R_world_cam of a camera at ``eye`` looking at ``target`` (OpenCV axes)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)
