"""Region and depth rendering against analytic truth, and backend agreement.

The pyrender backends run in subprocesses (PyOpenGL fixes its GL platform at
import, one per process); each backend renders every scene of this file once
(module fixture) and the tests compare with analytic truth and with numba.
EGL (Mesa llvmpipe on CPU machines) and OSMesa must both work: an unavailable
backend fails the tests, it does not skip them.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import trimesh

from mvtrack.body import Body, Part, load_default_body
from mvtrack.camera import Camera, look_at
from mvtrack.errors import RenderError
from mvtrack.kinematics import forward_kinematics, rest_pose
from mvtrack.render import Renderer, gl_camera_pose, gl_intrinsics
from mvtrack.rotations import exp_so3, make_T

#: Silhouette tolerance (px): pixels whose centre lies farther than this from
#: the analytic outline must be labelled exactly.
SILHOUETTE_TOL_PX = 0.5
#: Depth tolerance against analytic z (m).
DEPTH_TOL = 1e-3
#: Depth agreement between backends (m).
BACKEND_DEPTH_TOL = 1e-4
#: Largest fraction of pixels on which two backends may label differently
#: (silhouette ties: a pixel centre on an edge up to the rasterisers' precision).
BACKEND_LABEL_TIE_FRACTION = 1e-3
#: Sphere test: icosphere subdivisions (sagitta ~ 6e-4 r) and the smallest
#: cosine between ray and surface normal where depth is compared (grazing
#: pixels amplify the tessellation error 1/cos).
SPHERE_SUBDIV = 4
SPHERE_MIN_COS = 0.3
#: Points on a circle of SILHOUETTE_TOL_PX around each pixel centre that decide
#: whether a pixel is surely inside / outside the analytic outline.
RING_SAMPLES = 16
PYRENDER_BACKENDS = ("egl", "osmesa")
SUBPROCESS_TIMEOUT_S = 240


# ---------------------------------------------------------------------------
# analytic scene: a box (part 0) and a sphere (part 1)

BOX_EXTENTS = np.array([0.5, 0.3, 0.7])
SPHERE_RADIUS = 0.22


def _rot(w):
    return exp_so3(np.asarray(w, float))


def analytic_body() -> Body:
    box = trimesh.creation.box(extents=BOX_EXTENTS)
    ball = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIV, radius=SPHERE_RADIUS)
    parts = (
        Part("box", None, np.zeros(3), ("tx", "ty", "tz", "rx", "ry", "rz"),
             np.asarray(box.vertices, float), np.asarray(box.faces, np.int64)),
        Part("ball", "box", np.zeros(3), ("rx", "ry", "rz"),
             np.asarray(ball.vertices, float), np.asarray(ball.faces, np.int64)),
    )
    return Body("analytic", parts)


def analytic_poses() -> list[np.ndarray]:
    """Two poses: box tilted, the sphere partly in front of it (seen from cam 0)."""
    T0 = np.stack([make_T(_rot([0.3, -0.2, 0.5]), [0.0, 0.0, 1.0]),
                   make_T(np.eye(3), [0.45, 0.2, 1.1])])
    T1 = np.stack([make_T(_rot([-0.6, 0.4, 1.2]), [0.1, -0.1, 0.9]),
                   make_T(np.eye(3), [-0.2, -0.5, 1.3])])
    return [T0, T1]


def analytic_cameras() -> list[Camera]:
    """Non-centred principal points, fx != fy, two sizes."""
    out = []
    specs = [((320, 240), [3.0, 0.4, 1.3], 310.0, 290.0, 150.3, 131.7),
             ((200, 150), [-1.0, 2.6, 1.8], 180.0, 205.0, 110.6, 66.2)]
    for k, (size, eye, fx, fy, cx, cy) in enumerate(specs):
        eye = np.array(eye)
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        out.append(Camera(f"a{k}", size, K=K, R_world_cam=look_at(eye, [0.1, 0.0, 1.0]),
                          t_world_cam=eye))
    return out


def _pixel_rays(cam: Camera, du: float = 0.0, dv: float = 0.0) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions with z = 1 through pixel centres + (du, dv)."""
    w, h = cam.size
    u, v = np.meshgrid(np.arange(w) + du, np.arange(h) + dv)
    return np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1)


def _hit_box(T_cam_box: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray (from the camera centre, direction d with d_z = 1) vs box: z of the entry, inf if missed."""
    R, t = T_cam_box[:3, :3], T_cam_box[:3, 3]
    o = -R.T @ t  # camera centre in the box frame
    db = d @ R  # directions in the box frame
    half = BOX_EXTENTS / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / db
        t2 = (half - o) / db
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)


def _hit_sphere(c: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray vs sphere centred at c (camera frame): (z of the near hit or inf, cos(ray, normal))."""
    dd = np.sum(d * d, -1)
    dc = d @ c
    disc = dc**2 - dd * (c @ c - SPHERE_RADIUS**2)
    hit = disc >= 0
    tz = np.where(hit, (dc - np.sqrt(np.maximum(disc, 0))) / dd, np.inf)
    p = d * np.where(hit, tz, 0)[..., None]
    n = (p - c) / SPHERE_RADIUS
    cos = -np.sum(n * d, -1) / np.sqrt(dd)
    return tz, np.where(hit, cos, 0.0)


def analytic_truth(cam: Camera, T_world_part: np.ndarray):
    """Truth of one view: labels (H,W), z (H,W) (inf background), certain (H,W) bool, cos (H,W).

    ``certain``: no object's outline passes within SILHOUETTE_TOL_PX of the pixel centre.
    """
    T_cam_box = cam.T_cam_world @ T_world_part[0]
    c_ball = (cam.T_cam_world @ T_world_part[1])[:3, 3]
    d = _pixel_rays(cam)
    zb = _hit_box(T_cam_box, d)
    zs, cos = _hit_sphere(c_ball, d)
    inside_all = [np.isfinite(zb), np.isfinite(zs)]
    inside_any = [np.isfinite(zb), np.isfinite(zs)]
    for k in range(RING_SAMPLES):
        a = 2 * np.pi * k / RING_SAMPLES
        dk = _pixel_rays(cam, SILHOUETTE_TOL_PX * np.cos(a), SILHOUETTE_TOL_PX * np.sin(a))
        for o, z in enumerate((_hit_box(T_cam_box, dk), _hit_sphere(c_ball, dk)[0])):
            inside_all[o] &= np.isfinite(z)
            inside_any[o] |= np.isfinite(z)
    certain = np.ones(zb.shape, bool)
    for o in range(2):
        certain &= inside_all[o] | ~inside_any[o]
    z = np.minimum(zb, zs)
    labels = np.where(np.isinf(z), 0, np.where(zb <= zs, 1, 2)).astype(np.uint8)
    return labels, z, certain, np.where(zs <= zb, cos, 1.0)


def check_analytic(labels, depth, cam, T):
    """Assert one rendered view against analytic truth."""
    w, h = cam.size
    assert labels.shape == (h, w) and labels.dtype == np.uint8
    assert depth.shape == (h, w) and depth.dtype == np.float32
    lab_t, z_t, certain, cos = analytic_truth(cam, T)
    assert certain.mean() > 0.9
    assert (lab_t[certain] > 0).sum() > 500, "scene should fill part of the view"
    bad = certain & (labels != lab_t)
    assert not bad.any(), f"{bad.sum()} certain pixels mislabelled, e.g. {np.argwhere(bad)[:5]}"
    # background is 0 in both images, depth > 0 exactly where labelled
    assert np.array_equal(labels == 0, depth == 0)
    both = (labels > 0) & np.isfinite(z_t) & (labels == lab_t) & (cos >= SPHERE_MIN_COS)
    err = np.abs(depth[both] - z_t[both])
    assert err.max() < DEPTH_TOL, f"depth error {err.max() * 1e3:.3f} mm"


def occlusion_cameras() -> list[Camera]:
    """Four cameras around the body at 3.5 m (the first looks at its front)."""
    cams = []
    for k, a in enumerate(np.deg2rad([0.0, 90.0, 180.0, 270.0]) + 0.3):
        eye = np.array([3.5 * np.cos(a), 3.5 * np.sin(a), 1.4])
        K = np.array([[330.0, 0, 163.2], [0, 318.0, 117.9], [0, 0, 1]])
        cams.append(Camera(f"c{k}", (320, 240), K=K, R_world_cam=look_at(eye, [0, 0, 1.1]),
                           t_world_cam=eye))
    return cams


def arm_in_front_pose(body):
    """The right arm raised forward and the forearm bent across the chest."""
    pose = rest_pose(body)
    R = pose.R_local.copy()
    i_up, i_fore = body.index["upper_arm_r"], body.index["forearm_r"]
    R[i_up] = _rot([0.0, -1.2, 0.0])  # upper arm forward-down (about y: z -> +x)
    R[i_fore] = _rot([1.3, 0.0, 0.0])  # forearm across the chest towards +y
    from mvtrack.kinematics import Pose

    return forward_kinematics(body, Pose(R, pose.t_root))


def body_poses(body) -> list[np.ndarray]:
    rest = forward_kinematics(body, rest_pose(body))
    rest_turned = rest.copy()
    Rz = make_T(_rot([0, 0, 0.7]), [0.1, -0.05, 0.0])
    rest_turned = np.einsum("ij,pjk->pik", Rz, rest_turned)
    return [rest, arm_in_front_pose(body), rest_turned]


# ---------------------------------------------------------------------------
# pyrender in subprocesses

_WORKER = textwrap.dedent("""
    import pickle, sys, logging
    logging.basicConfig(level=logging.INFO)
    from mvtrack.render import Renderer
    with open(sys.argv[2], "rb") as fh:
        jobs = pickle.load(fh)
    out = []
    for body, cams, poses in jobs:
        r = Renderer(body, cams, backend=sys.argv[1])
        out.append((r.backend, [r.render_all(T) for T in poses]))
    with open(sys.argv[3], "wb") as fh:
        pickle.dump(out, fh)
""")


def render_in_subprocess(backend, jobs, tmp_path, env=None):
    """Render ``jobs`` = [(body, cameras, poses)] with ``backend`` in a fresh process."""
    src, dst = tmp_path / f"jobs_{backend}.pkl", tmp_path / f"out_{backend}.pkl"
    with open(src, "wb") as fh:
        pickle.dump(jobs, fh)
    full_env = dict(os.environ, **(env or {}))
    full_env.pop("PYOPENGL_PLATFORM", None)
    proc = subprocess.run([sys.executable, "-c", _WORKER, backend, str(src), str(dst)],
                          capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S, env=full_env,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if proc.returncode != 0:
        raise AssertionError(f"pyrender {backend} worker failed:\n{proc.stderr[-3000:]}")
    with open(dst, "rb") as fh:
        return pickle.load(fh), proc.stderr


@pytest.fixture(scope="module")
def scenes():
    body = load_default_body()
    return [(analytic_body(), analytic_cameras(), analytic_poses()),
            (body, occlusion_cameras(), body_poses(body))]


@pytest.fixture(scope="module")
def numba_results(scenes):
    out = []
    for body, cams, poses in scenes:
        r = Renderer(body, cams, backend="numba")
        out.append([r.render_all(T) for T in poses])
    return out


@pytest.fixture(scope="module", params=PYRENDER_BACKENDS)
def gl_results(request, scenes, tmp_path_factory):
    backend = request.param
    results, log = render_in_subprocess(backend, scenes, tmp_path_factory.mktemp(backend))
    for used, _ in results:
        assert used == backend
    return backend, [r for _, r in results], log


# ---------------------------------------------------------------------------
# tests


def test_gl_camera_pose_maps_opencv_axes_to_opengl():
    R = look_at([2.0, -1.0, 1.5], [0.0, 0.0, 1.0])
    T_world_cam = make_T(R, [2.0, -1.0, 1.5])
    T_gl = gl_camera_pose(T_world_cam)
    # same centre; OpenGL x = OpenCV x, y = -y, and it looks along its -z = OpenCV +z
    assert np.allclose(T_gl[:3, 3], T_world_cam[:3, 3])
    assert np.allclose(T_gl[:3, 0], R[:, 0])
    assert np.allclose(T_gl[:3, 1], -R[:, 1])
    assert np.allclose(-T_gl[:3, 2], R[:, 2])
    assert np.allclose(np.linalg.det(T_gl[:3, :3]), 1.0)
    # a point in front of the OpenCV camera has negative z in the GL camera frame
    p_world = np.array([0.0, 0.0, 1.0, 1.0])
    p_gl = np.linalg.inv(T_gl) @ p_world
    p_cv = np.linalg.inv(T_world_cam) @ p_world
    assert np.allclose(p_gl[:3], p_cv[:3] * [1, -1, -1])


def test_gl_intrinsics_shift_principal_point_half_pixel():
    K = np.array([[300.0, 0, 150.25], [0, 280.0, 120.75], [0, 0, 1]])
    assert gl_intrinsics(K) == (300.0, 280.0, 150.75, 121.25)


@pytest.mark.parametrize("cull_back", [None, False])
def test_numba_matches_analytic_box_and_sphere(cull_back):
    body, cams, poses = analytic_body(), analytic_cameras(), analytic_poses()
    r = Renderer(body, cams, backend="numba", cull_back=cull_back)
    assert r.backend == "numba"
    assert r.cull_back is (cull_back is None)
    for T in poses:
        views = r.render_all(T)
        assert len(views) == len(cams)
        for i, (cam, (lab, dep)) in enumerate(zip(cams, views)):
            check_analytic(lab, dep, cam, T)
            lab1, dep1 = r.render(T, i)
            assert np.array_equal(lab1, lab) and np.array_equal(dep1, dep)


def test_gl_matches_analytic_box_and_sphere(gl_results):
    backend, results, _ = gl_results
    _, cams, poses = analytic_body(), analytic_cameras(), analytic_poses()
    for T, views in zip(poses, results[0]):
        for cam, (lab, dep) in zip(cams, views):
            check_analytic(lab, dep, cam, T)


def _occlusion_checks(body, cams, views):
    """Arm-in-front pose, camera 0 facing the body: the forearm hides chest pixels."""
    i_chest, i_fore = body.index["chest"] + 1, body.index["forearm_r"] + 1
    lab_arm = views[0][0]
    r_rest = Renderer(body, cams[:1], backend="numba")
    lab_rest, dep_rest = r_rest.render(forward_kinematics(body, rest_pose(body)), 0)
    hidden = (lab_rest == i_chest) & (lab_arm == i_fore)
    assert hidden.sum() > 50, "the forearm should cover part of the chest"
    # where the forearm is drawn over the rest-pose chest it is nearer than the chest
    dep_arm = views[0][1]
    assert np.all(dep_arm[hidden] < dep_rest[hidden])


def test_numba_body_occlusion(numba_results):
    body, cams = load_default_body(), occlusion_cameras()
    views = numba_results[1][1]
    _occlusion_checks(body, cams, views)
    for lab, dep in views:
        present = set(np.unique(lab)) - {0}
        assert present <= set(range(1, len(body.parts) + 1))
        assert len(present) >= 8


def test_gl_body_occlusion_and_agreement_with_numba(gl_results, numba_results, scenes):
    backend, results, _ = gl_results
    for s, (body, cams, poses) in enumerate(scenes):
        for p in range(len(poses)):
            for c in range(len(cams)):
                lab_n, dep_n = numba_results[s][p][c]
                lab_g, dep_g = results[s][p][c]
                diff = lab_n != lab_g
                assert diff.mean() < BACKEND_LABEL_TIE_FRACTION, (
                    f"{backend} scene {s} pose {p} cam {c}: {diff.sum()} labels differ")
                # differing pixels are silhouette ties: next to a pixel of the other label
                for y, x in np.argwhere(diff):
                    nb_n = lab_n[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2]
                    assert (nb_n == lab_g[y, x]).any(), f"({y},{x}) differs away from an edge"
                same = (lab_n == lab_g) & (lab_n > 0)
                err = np.abs(dep_n[same] - dep_g[same])
                assert err.max() < BACKEND_DEPTH_TOL, f"{backend}: depth differs {err.max() * 1e3:.3f} mm"
    _occlusion_checks(scenes[1][0], scenes[1][1], results[1][1])


def test_gl_backend_is_logged(gl_results):
    backend, _, log = gl_results
    assert f"pyrender on {backend}" in log


def test_pyrender_auto_falls_back_to_osmesa(tmp_path):
    body, cams = analytic_body(), analytic_cameras()[:1]
    poses = analytic_poses()[:1]
    # an EGL device index that does not exist makes EGL fail on every machine
    results, log = render_in_subprocess("pyrender", [(body, cams, poses)], tmp_path,
                                        env={"EGL_DEVICE_ID": "99"})
    assert results[0][0] == "osmesa"
    lab, dep = results[0][1][0][0]
    check_analytic(lab, dep, cams[0], poses[0])


def test_no_working_backend_is_a_one_line_render_error():
    code = textwrap.dedent("""
        import sys
        sys.path.insert(0, "tests")
        from test_render import analytic_body, analytic_cameras
        from mvtrack.errors import RenderError
        from mvtrack.render import Renderer
        try:
            Renderer(analytic_body(), analytic_cameras(), backend="pyrender")
        except RenderError as exc:
            print("ERR", exc.exit_code, str(exc))
    """)
    env = dict(os.environ, MVTRACK_GL="egl", EGL_DEVICE_ID="99")
    env.pop("PYOPENGL_PLATFORM", None)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=SUBPROCESS_TIMEOUT_S,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("ERR")]
    assert len(lines) == 1 and lines[0].startswith("ERR 5 no off-screen rendering backend works (egl: ")


def test_mvtrack_gl_env_forces_platform(tmp_path):
    body, cams, poses = analytic_body(), analytic_cameras()[:1], analytic_poses()[:1]
    results, _ = render_in_subprocess("pyrender", [(body, cams, poses)], tmp_path,
                                      env={"MVTRACK_GL": "osmesa"})
    assert results[0][0] == "osmesa"


_CONTEXT_WORKER = textwrap.dedent("""
    import json, pickle, sys
    import numpy as np
    from mvtrack import render
    from mvtrack.errors import RenderError
    with open(sys.argv[2], "rb") as fh:
        jobs = pickle.load(fh)
    def rss_mb():
        return int(open("/proc/self/statm").read().split()[1]) * 4096 / 1e6
    (b0, c0, p0), (b1, c1, p1) = jobs
    r0 = render.Renderer(b0, c0, backend=sys.argv[1])
    r1 = render.Renderer(b1, c1, backend=sys.argv[1])
    ref0, ref1 = r0.render_all(p0[0]), r1.render_all(p1[0])
    cache = len(render.gl_context().offscreen._renderer._program_cache._program_cache)
    renderer_id = id(render.gl_context().offscreen._renderer)
    m0 = rss_mb()
    same = True
    for k in range(15):  # alternate the two scenes in the one context
        for r, p, ref in ((r0, p0, ref0), (r1, p1, ref1)):
            for (la, da), (lb, db) in zip(r.render_all(p[0]), ref):
                same &= bool(np.array_equal(la, lb) and np.array_equal(da, db))
    out = {"same": same, "rss_growth_mb": rss_mb() - m0,
           "cache_before": cache,
           "same_gl_renderer": renderer_id == id(render.gl_context().offscreen._renderer),
           "cache_after": len(render.gl_context().offscreen._renderer._program_cache._program_cache)}
    other = "egl" if sys.argv[1] == "osmesa" else "osmesa"
    try:
        render.Renderer(b0, c0, backend=other)
        out["switch_error"] = None
    except RenderError as exc:
        out["switch_error"] = str(exc)
    print(json.dumps(out))
""")
#: Memory a GL process may gain over 30 alternating multi-view renders (MB);
#: the unpatched OSMesa path gained about 4 MB per render.
GL_RSS_GROWTH_MB = 20.0


@pytest.mark.parametrize("backend", PYRENDER_BACKENDS)
def test_gl_context_is_shared_reused_and_does_not_leak(backend, scenes, tmp_path):
    import json

    src = tmp_path / "jobs.pkl"
    body, cams, poses = scenes[1]
    with open(src, "wb") as fh:
        pickle.dump([scenes[0], (body, cams, poses[:1])], fh)
    env = dict(os.environ)
    env.pop("PYOPENGL_PLATFORM", None)
    proc = subprocess.run([sys.executable, "-c", _CONTEXT_WORKER, backend, str(src)],
                          capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["same"], "alternating two renderers changed their images"
    assert out["same_gl_renderer"], "the GL context was re-created"
    assert out["cache_after"] == out["cache_before"], "shaders recompiled per render"
    assert out["rss_growth_mb"] < GL_RSS_GROWTH_MB
    assert "one GL platform per process" in out["switch_error"]


def test_bad_backend_names_raise_render_error(monkeypatch):
    body, cams = analytic_body(), analytic_cameras()
    with pytest.raises(RenderError, match="unknown render backend"):
        Renderer(body, cams, backend="vulkan")
    monkeypatch.setenv("MVTRACK_RENDER", "nonsense")
    with pytest.raises(RenderError, match="MVTRACK_RENDER"):
        Renderer(body, cams)
    monkeypatch.setenv("MVTRACK_RENDER", "numba")
    assert Renderer(body, cams).backend == "numba"


def test_render_checks_arguments():
    body, cams = analytic_body(), analytic_cameras()
    r = Renderer(body, cams, backend="numba")
    with pytest.raises(ValueError, match="expected shape"):
        r.render(np.zeros((3, 4, 4)), 0)
    with pytest.raises(IndexError):
        r.render(analytic_poses()[0], 2)
