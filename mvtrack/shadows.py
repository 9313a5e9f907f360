"""The body's cast shadow on the floor, for simulated recordings (numpy and OpenCV, no I/O).

A real capture volume is lit from above, and the subject's shadow lies on the
floor round the feet: background subtraction sees a darkening there that moves
with the subject. :class:`FloorShadow` casts the posed meshes along the room's
directional light (:data:`mvtrack.textures.LIGHT_DIR`, the direction towards the
light) onto the floor ``z = 0``: every triangle is projected onto the floor and
filled into a floor grid, the grid is softened (a penumbra), and each pixel
whose ray meets the floor looks its point up in the grid. :meth:`FloorShadow.factors`
gives the brightness factors ``1 - strength * coverage`` of a view.

``strength`` is the fraction of the floor's light the shadow's core removes.
With the room's Lambert shading (:data:`mvtrack.textures.AMBIENT` and
``DIFFUSE``) the light blocked entirely leaves a brightness ratio of about 0.57
(strength 0.43); one hard lamp gives darker shadows, several soft lights
weaker ones.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .errors import InputError
from .textures import LIGHT_DIR

#: Floor grid spacing (m) of the shadow map.
GRID_M = 0.005
#: Penumbra: standard deviation (m) of the softening of the shadow's edge.
SOFTNESS_M = 0.02
#: Fixed-point bits of the triangle fill (cv2.fillConvexPoly's ``shift``).
FILL_SHIFT = 8
#: A floor-map entry of a pixel that does not see the floor (grid pixels).
OFF_FLOOR = -1.0e6
#: The light must come from above: its direction's z at least this (unit vector).
MIN_LIGHT_Z = 0.1


class FloorShadow:
    """Cast shadow of a posed body on the floor, seen by pinhole cameras.

    Args:
        vertices: per part, (V_p, 3) mesh vertices in the part frame (m).
        faces: per part, (F_p, 3) triangles (indices into that part's vertices).
        cameras: pinhole cameras (no distortion) of the views to darken.
        half: the floor's half-width (m): pixels beyond it see a wall.
        light: (3,) direction towards the light (world), pointing up.
    """

    def __init__(self, vertices: Sequence[np.ndarray], faces: Sequence[np.ndarray], cameras,
                 half: float, light=LIGHT_DIR):
        if len(vertices) != len(faces):
            raise InputError(f"shadow: expected one face array per part, got {len(vertices)} vertex "
                             f"arrays and {len(faces)} face arrays")
        ldir = np.asarray(light, float).reshape(-1)
        if ldir.shape != (3,) or not np.all(np.isfinite(ldir)) or np.linalg.norm(ldir) == 0:
            raise InputError(f"shadow: light direction must be a finite non-zero (3,) vector, got {light!r}")
        ldir = ldir / np.linalg.norm(ldir)
        if ldir[2] < MIN_LIGHT_Z:
            raise InputError(f"shadow: the light must shine from above (direction z >= {MIN_LIGHT_Z}), "
                             f"got {ldir[2]:.3f}")
        #: (2,) floor offset per metre of height along the light (q = p_xy - z * slope).
        self.slope = ldir[:2] / ldir[2]
        self.vertices = [np.asarray(v, float) for v in vertices]
        offsets = np.cumsum([0] + [len(v) for v in self.vertices])[:-1]
        self.faces = np.concatenate([np.asarray(f, np.int64) + o for f, o in zip(faces, offsets)]).astype(np.int32)
        self.floor_maps = [floor_map(c, half) for c in cameras]

    def coverage(self, T_world_part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The shadow on the floor of the parts posed at ``T_world_part`` (P, 4, 4).

        Returns ``(grid, origin)``: (Ny, Nx) float32 coverage in [0, 1] on a
        :data:`GRID_M` grid, softened by :data:`SOFTNESS_M`, and the (2,) floor
        point (m) of grid cell (0, 0).
        """
        import cv2

        T = np.asarray(T_world_part, float)
        if T.shape != (len(self.vertices), 4, 4):
            raise InputError(f"shadow: expected T_world_part of shape ({len(self.vertices)}, 4, 4), "
                             f"got {T.shape}")
        p = np.concatenate([v @ t[:3, :3].T + t[:3, 3] for v, t in zip(self.vertices, T)])
        q = p[:, :2] - np.maximum(p[:, 2:3], 0.0) * self.slope
        margin = 4.0 * SOFTNESS_M
        origin = q.min(axis=0) - margin
        size = np.ceil((q.max(axis=0) + margin - origin) / GRID_M).astype(int) + 1
        grid = np.zeros((int(size[1]), int(size[0])), np.uint8)
        fixed = np.round((q - origin) / GRID_M * (1 << FILL_SHIFT)).astype(np.int32)
        for tri in fixed[self.faces]:
            cv2.fillConvexPoly(grid, tri, 255, cv2.LINE_8, FILL_SHIFT)
        cov = cv2.GaussianBlur(grid.astype(np.float32) / 255.0, (0, 0), SOFTNESS_M / GRID_M)
        return cov, origin

    def factors(self, i: int, shadow: tuple[np.ndarray, np.ndarray], strength: float) -> np.ndarray:
        """(H, W) brightness factors of view ``i``: ``1 - strength * coverage`` where
        the pixel sees the floor, 1 elsewhere; ``shadow`` from :meth:`coverage`."""
        import cv2

        cov, origin = shadow
        fx, fy = self.floor_maps[i]
        mx = ((fx - origin[0]) / GRID_M).astype(np.float32)
        my = ((fy - origin[1]) / GRID_M).astype(np.float32)
        seen = cv2.remap(cov, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        return 1.0 - float(strength) * seen


def floor_map(camera, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel of a pinhole ``camera`` meets the floor ``z = 0``.

    Returns (H, W) float64 ``x`` and ``y`` (m, world); :data:`OFF_FLOOR` where the
    ray points up or meets the floor beyond ``half`` (a wall is nearer).
    """
    w, h = camera.size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    K = np.asarray(camera.K, float)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    d = np.stack([x, y, np.ones_like(x)], axis=-1) @ np.asarray(camera.R_world_cam, float).T
    c = np.asarray(camera.t_world_cam, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -c[2] / d[..., 2]
    hit = c[:2] + d[..., :2] * np.where(np.isfinite(t), t, 0.0)[..., None]
    ok = (d[..., 2] < 0) & (t > 0) & np.all(np.abs(hit) <= half, axis=-1)
    return np.where(ok, hit[..., 0], OFF_FLOOR), np.where(ok, hit[..., 1], OFF_FLOOR)
