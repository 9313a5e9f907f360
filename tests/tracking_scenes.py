"""Analytic textured scenes for the tracker's tests (no renderer needed).

Bodies made of boxes (axis-aligned in their part frames) are ray-cast exactly:
region labels, depth and a smooth procedural texture fixed on each part's
surface, over a static textured background. Used to test the equation builder,
the solver and the tracker's frame solve against known truth.
"""

from __future__ import annotations

import numpy as np

from mvtrack.body import parse_body
from mvtrack.camera import Camera, look_at

#: Spatial frequencies (rad/m) and amplitudes of the part texture (wavelengths 5-16 cm).
TEXTURE_WAVES = (
    (np.array([41.0, 17.0, 29.0]), 38.0, 0.3),
    (np.array([-13.0, 53.0, 23.0]), 30.0, 1.1),
    (np.array([22.0, -31.0, 61.0]), 24.0, 2.0),
    (np.array([77.0, 40.0, -35.0]), 14.0, 0.7),
)


def texture(p_part: np.ndarray, part: np.ndarray) -> np.ndarray:
    """Grey level of points (N, 3) on parts (N,) (smooth, 0..255)."""
    out = np.full(len(p_part), 128.0)
    for k, (f, amp, ph) in enumerate(TEXTURE_WAVES):
        out += amp * np.sin(p_part @ f + ph + 0.9 * part * (k + 1))
    return out


def background(u: np.ndarray, v: np.ndarray, cam_index: int) -> np.ndarray:
    return 90.0 + 30.0 * np.sin(0.11 * u + 0.5 * cam_index) * np.cos(0.07 * v)


def box_body(two_parts: bool = False, dofs_child=("rx", "ry", "rz"), hidden: bool = False):
    """A free box (6 dof), optionally with a hinged child box and a box hidden inside the base."""
    text = """
name: boxes
parts:
  base:
    parent: null
    joint: [0.0, 0.0, 1.0]
    dof: [tx, ty, tz, rx, ry, rz]
    shape: {kind: box, center: [0, 0, 0], extents: [0.30, 0.40, 0.50]}
"""
    if two_parts:
        text += f"""
  arm:
    parent: base
    joint: [0.0, 0.20, 0.20]
    dof: [{", ".join(dofs_child)}]
    shape: {{kind: box, center: [0, 0.25, 0], extents: [0.12, 0.50, 0.12]}}
"""
    if hidden:
        text += """
  inner:
    parent: base
    joint: [0.0, 0.0, 0.0]
    dof: [rx, ry, rz]
    shape: {kind: box, center: [0, 0, 0], extents: [0.1, 0.1, 0.1]}
"""
    return parse_body(text)


def ring(n=4, radius=3.0, height=1.3, size=(320, 240), f=300.0, target=(0, 0, 1.0)):
    cams = []
    w, h = size
    for i in range(n):
        a = 0.4 + 2 * np.pi * i / n
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        cams.append(Camera(name=f"cam{i + 1}", size=size, K=K, R_world_cam=look_at(eye, target),
                           t_world_cam=eye))
    return cams


def _cast(body, T_world_part, cam, cam_index, u, v):
    K = cam.K
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1)
    d_w = d_cam @ cam.R_world_cam.T
    o_w = cam.t_world_cam
    best = np.full(len(u), np.inf)
    lab = np.zeros(len(u), np.int64)
    p_hit = np.zeros((len(u), 3))
    for j, part in enumerate(body.parts):
        lo = part.vertices.min(0)
        hi = part.vertices.max(0)
        R = T_world_part[j, :3, :3]
        t = T_world_part[j, :3, 3]
        o_p = R.T @ (o_w - t)
        d_p = d_w @ R
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - o_p) / d_p
            t2 = (hi - o_p) / d_p
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmin > 0) & (tmin < best)
        best[hit] = tmin[hit]
        lab[hit] = j + 1
        p_hit[hit] = o_p + tmin[hit, None] * d_p[hit]
    fg = lab > 0
    val = background(u, v, cam_index)
    val[fg] = texture(p_hit[fg], lab[fg] - 1)
    # ray direction has z = 1 in the camera frame, so the ray parameter is the depth z
    return lab, np.where(fg, best, 0.0), val


def raycast(body, T_world_part: np.ndarray, cam: Camera, cam_index: int = 0, supersample: int = 1):
    """Exact render of a box body: (grey float32 (H,W), labels uint8 (H,W), depth float32 (H,W)).

    ``supersample`` s averages the grey level over s x s samples per pixel
    (labels and depth are those of the pixel centre).
    """
    w, h = cam.size
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    u, v = uu.ravel(), vv.ravel()
    lab, dep, val = _cast(body, T_world_part, cam, cam_index, u, v)
    if supersample > 1:
        offs = (np.arange(supersample) + 0.5) / supersample - 0.5
        val = np.zeros_like(val)
        for oy in offs:
            for ox in offs:
                val += _cast(body, T_world_part, cam, cam_index, u + ox, v + oy)[2]
        val /= supersample**2
    return (val.reshape(h, w).astype(np.float32), lab.reshape(h, w).astype(np.uint8),
            dep.reshape(h, w).astype(np.float32))


class BoxRenderer:
    """The tracker's renderer interface over :func:`raycast` (labels, depth)."""

    def __init__(self, body, cameras):
        self.body = body
        self.cameras = list(cameras)
        self.backend = "raycast"

    def render(self, T_world_part, i):
        _, lab, dep = raycast(self.body, T_world_part, self.cameras[i], i)
        return lab, dep

    def render_all(self, T_world_part):
        return [self.render(T_world_part, i) for i in range(len(self.cameras))]


def textured_views(renderer, body, T_world_part, cameras):
    """Grey views of a mesh body: the renderer's depth back-projected, the part texture looked up.

    Returns a list of (H, W) float32 grey images (aliased edges; static background).
    """
    out = []
    for i, cam in enumerate(cameras):
        labels, depth = renderer.render(T_world_part, i)
        h, w = labels.shape
        vv, uu = np.nonzero(labels)
        z = depth[vv, uu].astype(float)
        K = cam.K
        p_cam = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], 1)
        p_w = cam.cam_to_world(p_cam)
        part = labels[vv, uu].astype(np.int64) - 1
        R = T_world_part[part, :3, :3]
        p_part = np.einsum("nji,nj->ni", R, p_w - T_world_part[part, :3, 3])
        uu_all, vv_all = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        img = background(uu_all, vv_all, i)
        img[vv, uu] = texture(p_part, part)
        out.append(img.astype(np.float32))
    return out


def wave_motion(body, n_frames, speed=1.0, seed=0):
    """A smooth whole-body motion: every rotation dof a sum of two sinusoids, the root drifting.

    Returns a list of Pose (frame 0 at a bent, asymmetric pose).
    """
    from mvtrack.kinematics import apply_increment, rest_pose

    rng = np.random.default_rng(seed)
    lay = body.layout
    amp = rng.uniform(0.15, 0.45, lay.n)
    f1 = rng.uniform(0.01, 0.03, lay.n) * speed
    ph = rng.uniform(0, 2 * np.pi, lay.n)
    poses = []
    base = rest_pose(body)
    for t in range(n_frames):
        d = amp * np.sin(2 * np.pi * f1 * t + ph)
        d[:3] = np.array([0.2 * np.sin(0.02 * speed * t), 0.1 * np.sin(0.013 * speed * t), 0.0])
        d[3:6] *= 0.3
        # build each frame from the rest pose: local rotations exp(d) per part
        poses.append(apply_increment(body, base, d))
    return poses
