"""Colour rendering through pyrender (mvtrack.render_color) against known truth.

- An analytic scene: a flat textured quad (smooth waves, a large
  checker) at a known pose, in front of a textured background wall, seen by a
  camera with fx != fy and an off-centre principal point: every pixel equals
  the texture at the analytic ray/plane intersection.
- The default body from four ring cameras: each part's colour covers exactly
  the pixels of the region image (pyrender labels) off the silhouettes, and
  the colours of part interiors agree with the simulator's numpy colour path.
- ``mvtrack simulate --renderer pyrender`` writes a valid video.

pyrender runs in this process on the platform :func:`mvtrack.render.gl_context`
picks (EGL, else OSMesa); a missing platform fails the tests.
"""

from __future__ import annotations


import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ring_cameras
from mvtrack import render_color as RC
from mvtrack import simulate as S
from mvtrack import textures as tex
from mvtrack.bench.render import bench_poses
from mvtrack.camera import Camera, look_at
from mvtrack.cli import main
from mvtrack.errors import RenderError
from mvtrack.render import Renderer
from mvtrack.rig import load_rig
from mvtrack.rotations import exp_so3, make_T
from mvtrack.video import open_video

#: One grey level.
LEVEL = 1.0 / 255.0
#: Analytic scene, flat shading: texture stored in 8 bits and the image read
#: back in 8 bits (half a level each), bilinear filtering of the smooth
#: texture (~0.3 levels) and of the wall's linear texture (exact).
FLAT_TOL = 2.0 * LEVEL
#: Lambert shading against pyrender's BRDF evaluated here (the model the
#: module's constants aim at): the texture stored sRGB-encoded in 8 bits (up
#: to 1.2 levels after decoding near white) and the output written as
#: ``c ** (1 / 2.2)`` in 8 bits (up to 1.1 levels after linearising), the
#: bilinear error as for FLAT_TOL. Measured: flat 1.45, here 2.4 levels; without
#: the half-pixel principal-point shift both are 24-27 levels.
PBR_TOL = 3.0 * LEVEL
#: Lambert shading against the simulator's lambert model: PBR_TOL plus
#: pyrender's Fresnel and specular terms, which the module docstring bounds
#: by about 0.01 (2.6 levels) for a surface lit and seen at moderate angles.
LAMBERT_TOL = 5.0 * LEVEL  # measured 3.4 levels
#: Default body vs the numpy colour path on part interiors (pixels whose 3x3
#: neighbourhood is one part in both region images), in grey levels. Measured
#: (EGL/llvmpipe and OSMesa alike; 4 ring views 320x240, both bench poses,
#: texture seeds 1-4 and 7): flat median 0.5-0.8, p95 6-15; lambert median
#: 1.8-2.8, p95 19-31 (this test, seed 7, arms raised: 0.55 / 6.0 and 1.8 / 19.4).
#: The medians are the smooth parts of the patterns. The p95s are the
#: patterns' step edges (textures.EDGE_SHARPNESS: ~2 mm wide), which the numpy
#: path point-samples at each pixel centre and GL reconstructs bilinearly from
#: ~5 mm texels; with lambert also the normals: the coarse meshes' vertex
#: normals tilt up to 45 deg at the cap rings, pyrender interpolates them
#: across each triangle, the numpy path blends the nearest four vertices'
#: normals (it shows bands; with a constant albedo the unlit sides agree to
#: 0.1 level, the lit sides differ by 3-8 levels median). A wrong atlas, gamma
#: or light gives medians of 10-50 levels.
FLAT_MEDIAN_TOL = 1.5
FLAT_P95_TOL = 12.0
LAMBERT_MEDIAN_TOL = 4.0
LAMBERT_P95_TOL = 30.0
#: Off the silhouettes every pixel must carry its part's colour exactly (these
#: few levels are the 8-bit texture and read-back rounding).
PART_COLOR_TOL = 3.0 * LEVEL

# ---------------------------------------------------------------------------
# the analytic scene

QUAD_HALF = 0.4             # m: the quad spans [-0.4, 0.4]^2 of its frame's z = 0 plane
CHECKER = 0.1               # m: checker squares on the quad
QUAD_CENTRE = np.array([0.0, 0.0, 1.1])
EYE = np.array([2.8, 0.5, 1.3])
WALL_X = -3.0               # the background wall: the plane x = WALL_X
WALL_Y = (-6.0, 6.0)
WALL_Z = (-4.0, 6.0)
WALL_IMAGE = (48, 64)       # (h, w) pixels of the wall's texture
#: Pixels within this many pixels of an outline or a checker edge are left out.
EDGE_PX = 1.0


def analytic_camera() -> Camera:
    K = np.array([[310.0, 0.0, 150.3], [0.0, 290.0, 131.7], [0.0, 0.0, 1.0]])
    return Camera("a", (320, 240), K=K, R_world_cam=look_at(EYE, QUAD_CENTRE), t_world_cam=EYE)


def quad_pose() -> np.ndarray:
    """The quad faces the camera, turned by a known rotation."""
    z = (EYE - QUAD_CENTRE) / np.linalg.norm(EYE - QUAD_CENTRE)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    R_face = np.stack([x, np.cross(z, x), z], axis=1)
    return make_T(R_face @ exp_so3([-0.6, -0.3, 0.4]), QUAD_CENTRE)


def quad_mesh():
    a = QUAD_HALF
    v = np.array([[-a, -a, 0.0], [a, -a, 0.0], [a, a, 0.0], [-a, a, 0.0]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


#: The smooth texture's waves (rad/m): steep enough that a colour error shows a
#: position error (0.05 per 0.5 px), smooth enough for bilinear filtering of
#: ~5 mm texels ((WAVE * texel)^2 / 8 * 0.35 ~ 0.3 levels).
WAVE = 2 * np.pi / 0.2


def smooth(p: np.ndarray) -> np.ndarray:
    """(N, 3) quad-frame points -> (N, 3) BGR: waves along x, y and the diagonal."""
    x, y = p[:, 0], p[:, 1]
    return np.stack([0.5 + 0.35 * np.sin(WAVE * x), 0.5 + 0.35 * np.cos(WAVE * y),
                     0.5 + 0.3 * np.sin(WAVE * (x - y) / np.sqrt(2) + 1.0)], axis=1)


CHECKER_COLORS = np.array([[0.2, 0.55, 0.85], [0.9, 0.35, 0.1]])


def checker(p: np.ndarray) -> np.ndarray:
    k = (np.floor(p[:, 0] / CHECKER) + np.floor(p[:, 1] / CHECKER)).astype(int) % 2
    return CHECKER_COLORS[k]


def wall_quad() -> RC.TexturedQuad:
    """The wall with a texture linear in its pixel index (bilinear filtering is exact on it)."""
    h, w = WALL_IMAGE
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    img = np.stack([0.1 + 0.8 * jj / (w - 1), 0.9 - 0.7 * ii / (h - 1), 0.3 + 0.3 * jj / (w - 1)], axis=2)
    corner = np.array([WALL_X, WALL_Y[0], WALL_Z[0]])
    return RC.TexturedQuad(corner, np.array([0.0, WALL_Y[1] - WALL_Y[0], 0.0]),
                           np.array([0.0, 0.0, WALL_Z[1] - WALL_Z[0]]), img)


def wall_color(p_world: np.ndarray) -> np.ndarray:
    """Bilinear reconstruction of the wall texture at world points (N, 3) on the wall."""
    h, w = WALL_IMAGE
    j = (p_world[:, 1] - WALL_Y[0]) / (WALL_Y[1] - WALL_Y[0]) * w - 0.5
    i = (p_world[:, 2] - WALL_Z[0]) / (WALL_Z[1] - WALL_Z[0]) * h - 0.5
    return np.stack([0.1 + 0.8 * j / (w - 1), 0.9 - 0.7 * i / (h - 1), 0.3 + 0.3 * j / (w - 1)], axis=1)


def analytic_truth(cam: Camera, T_quad: np.ndarray):
    """Per pixel: quad-frame hit point (H, W, 3), wall hit (H, W, 3), and masks
    ``on_quad`` / ``off_quad`` (the pixel and its neighbours EDGE_PX away all hit / all
    miss the quad), ``same_cell`` (those neighbours in the pixel's checker square)."""
    w, h = cam.size
    K = cam.K
    R, c = T_quad[:3, :3], T_quad[:3, 3]
    n = R[:, 2]
    cells, inside = [], []
    for du in (-EDGE_PX, 0.0, EDGE_PX):
        for dv in (-EDGE_PX, 0.0, EDGE_PX):
            u, v = np.meshgrid(np.arange(w) + du, np.arange(h) + dv)
            d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
            d = d_cam @ cam.R_world_cam.T
            t = ((c - EYE) @ n) / (d @ n)
            p_part = (EYE + d * t[..., None] - c) @ R
            inside.append((t > 0) & (np.abs(p_part[..., 0]) < QUAD_HALF) & (np.abs(p_part[..., 1]) < QUAD_HALF))
            cells.append(np.floor(p_part[..., 0] / CHECKER) * 1000 + np.floor(p_part[..., 1] / CHECKER))
            if du == 0 and dv == 0:
                centre_part = p_part
                t_wall = (WALL_X - EYE[0]) / d[..., 0]
                wall = EYE + d * t_wall[..., None]
    inside = np.stack(inside)
    cells = np.stack(cells)
    return (centre_part, wall, inside.all(axis=0), ~inside.any(axis=0), (cells == cells[4]).all(axis=0))


def pyrender_lit(albedo, n, v, l):
    """pyrender 0.1.45's mesh.frag for one directional light, metallic 0, roughness 1
    (before its gamma), plus the scene's ambient: (N, 3) linear colour."""
    f0 = RC.PYRENDER_F0
    h = (l + v) / np.linalg.norm(l + v, axis=1, keepdims=True)
    nl = np.clip(np.sum(n * l, 1), 0.001, 1.0)
    nv = np.clip(np.abs(np.sum(n * v, 1)), 0.001, 1.0)
    vh = np.clip(np.sum(v * h, 1), 0.0, 1.0)
    F = f0 + (1 - f0) * (1 - vh) ** 5
    k = 0.5  # (roughness + 1)^2 / 8
    G = nv / (nv * (1 - k) + k) * nl / (nl * (1 - k) + k)
    D = 1.0 / np.pi
    diffuse = (1 - F)[:, None] * albedo * (1 - f0) / np.pi
    spec = (F * G * D / (4 * nl * nv + 0.001))[:, None]
    return np.clip(nl[:, None] * RC.LIGHT_INTENSITY * (diffuse + spec) + albedo * RC.AMBIENT, 0, 1)


@pytest.fixture(scope="module")
def analytic():
    cam = analytic_camera()
    T = quad_pose()
    truth = analytic_truth(cam, T)
    out = {}
    for name, texture in (("smooth", smooth), ("checker", checker)):
        for shading in ("flat", "lambert"):
            r = RC.ColorRenderer([quad_mesh()], [texture], [cam], background=[wall_quad()], shading=shading)
            out[name, shading] = r.render(T[None], 0)
    return cam, T, truth, out


@pytest.mark.parametrize("name", ["smooth", "checker"])
def test_flat_quad_matches_texture_at_ray_plane_intersection(analytic, name):
    cam, T, (p_part, p_wall, on_quad, off_quad, same_cell), out = analytic
    img = out[name, "flat"]
    texture = smooth if name == "smooth" else checker
    m = on_quad & (same_cell if name == "checker" else True)
    assert m.sum() > 2000  # the quad covers a good part of the view
    err = np.abs(img[m] - texture(p_part[m])).max()
    assert err <= FLAT_TOL, f"quad: max error {err * 255:.2f} levels"
    err_bg = np.abs(img[off_quad] - wall_color(p_wall[off_quad])).max()
    assert off_quad.sum() > 30000
    assert err_bg <= FLAT_TOL, f"background: max error {err_bg * 255:.2f} levels"
    # the quad is where the analytic outline says (not shifted by half a pixel or mirrored)
    assert np.abs(img[on_quad] - wall_color(p_wall[on_quad])).max(axis=1).mean() > 0.05


def test_lambert_quad_matches_pyrender_brdf_and_simulator_lambert(analytic):
    cam, T, (p_part, p_wall, on_quad, off_quad, _), out = analytic
    img = out["smooth", "lambert"]
    n = np.broadcast_to(T[:3, 2], (on_quad.sum(), 3))
    p_world = p_part[on_quad] @ T[:3, :3].T + T[:3, 3]
    v = (EYE - p_world) / np.linalg.norm(EYE - p_world, axis=1, keepdims=True)
    l = np.broadcast_to(np.asarray(RC.LIGHT_DIR), n.shape)
    albedo = smooth(p_part[on_quad])
    nl = float(n[0] @ l[0])
    assert 0.2 < nl < 0.9  # lit, not grazing: the test sees the diffuse term
    err_pbr = np.abs(img[on_quad] - pyrender_lit(albedo, n, v, l)).max()
    assert err_pbr <= PBR_TOL, f"vs pyrender's BRDF: {err_pbr * 255:.2f} levels"
    lam = albedo * tex.lambert(n[:1])[0]
    err_lam = np.abs(img[on_quad] - lam).max()
    assert err_lam <= LAMBERT_TOL, f"vs lambert: {err_lam * 255:.2f} levels"
    # the background is drawn unlit in both modes
    assert np.abs(img[off_quad] - out["smooth", "flat"][off_quad]).max() <= LEVEL


def test_atlas_lays_triangles_flat_at_true_scale():
    """Bilinear reads of the baked atlas at points inside the triangles give the
    texture there (the GL-free half of the mapping)."""
    from mvtrack.body import load_default_body

    part = load_default_body().parts[4]  # forearm: a tapered cylinder and an ellipsoid hand
    texel = 0.004
    A = RC.build_atlas(part.vertices, part.faces, texel)
    f = lambda q: 0.5 + 0.5 * np.sin(q * 20.0)  # noqa: E731  smooth, varies on every axis
    w, h = A.size
    img = np.zeros((h, w, 3))
    img[A.texel_rows, A.texel_cols] = f(A.texel_points)
    rng = np.random.default_rng(0)
    F = len(A.positions) // 3
    bc = rng.dirichlet([1, 1, 1], F)
    p = np.einsum("fk,fkc->fc", bc, A.positions.reshape(F, 3, 3).astype(float))
    uv = np.einsum("fk,fkc->fc", bc, A.uv.reshape(F, 3, 2).astype(float))
    x, y = uv[:, 0] * w - 0.5, (1 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    got = (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy)
           + img[y0 + 1, x0] * (1 - fx) * fy + img[y0 + 1, x0 + 1] * fx * fy)
    # bilinear error of a 20 rad/m sine on 4 mm texels, (20 * 0.004)^2 / 8 * 0.5 ~ 4e-4, and
    # near the edge two paired triangles share, texels of the neighbour's plane (the hand's
    # ellipsoid folds there): measured 2.1e-3; half a texel off gives 0.02, a texel 0.04
    assert np.abs(got - f(p)).max() < 3e-3
    # isometric: every triangle's uv edges are its 3D edges over the texel
    e3 = np.linalg.norm(np.diff(A.positions.reshape(F, 3, 3), axis=1), axis=2)
    e2 = np.linalg.norm(np.diff(A.uv.reshape(F, 3, 2) * [w, h], axis=1), axis=2)
    assert np.allclose(e2 * texel, e3, atol=1e-5)


# ---------------------------------------------------------------------------
# the default body


def _interior(labels: np.ndarray) -> np.ndarray:
    """Pixels whose 3x3 neighbourhood carries one label (> 0)."""
    lo = cv2.erode(labels, np.ones((3, 3), np.uint8))
    hi = cv2.dilate(labels, np.ones((3, 3), np.uint8))
    return (lo == hi) & (labels > 0)


def _uniform(labels: np.ndarray) -> np.ndarray:
    lo = cv2.erode(labels, np.ones((3, 3), np.uint8))
    hi = cv2.dilate(labels, np.ones((3, 3), np.uint8))
    return lo == hi


@pytest.fixture(scope="module")
def body_scene():
    from mvtrack.body import load_default_body

    body = load_default_body()
    cams = ring_cameras()
    T = bench_poses(body)[1]  # arms raised, a forearm across the view of some cameras
    ref = Renderer(body, cams, backend="pyrender")
    labels = [lab for lab, _ in ref.render_all(T)]
    return body, cams, T, labels


def test_each_part_colour_covers_its_region_pixels(body_scene):
    body, cams, T, labels = body_scene
    P = len(body.parts)
    palette = np.array([[(37 * j + 20) % 256, (91 * j + 60) % 256, (53 * j + 140) % 256] for j in range(P)]) / 255.0
    textures = [lambda p, c=c: np.broadcast_to(c, (len(p), 3)) for c in palette]
    r = RC.ColorRenderer.from_body(body, textures, cams, shading="flat", bg_color=(1.0, 1.0, 1.0))
    table = np.vstack([[1.0, 1.0, 1.0], palette])  # index = label
    for i, lab in enumerate(labels):
        img = r.render(T, i)
        d = np.abs(img[:, :, None, :] - table[None, None]).max(axis=3)
        decoded = np.where(d.min(axis=2) <= PART_COLOR_TOL, d.argmin(axis=2), -1)
        off_edges = _uniform(lab)
        assert (decoded[off_edges] == lab[off_edges]).all(), \
            f"view {i}: {(decoded[off_edges] != lab[off_edges]).sum()} pixels off the region image"
        # blended colours (multisampling) only on outlines and part boundaries
        assert ((decoded == -1) <= ~off_edges).all()
        assert (lab > 0).sum() > 2000
        # the colour renderer's own region image is the same scene
        assert (r.render_labels(T, i)[off_edges] == lab[off_edges]).all()


def _agreement(body, cams, T, labels, shading):
    scene = S.Scene(body, cams, S.Appearance(shading=shading, background="plain"), np.random.default_rng(7))
    r = RC.ColorRenderer.from_body(body, scene.textures, cams, shading=shading, bg_color=S.PLAIN_BACKGROUND)
    diffs = []
    for i in range(len(cams)):
        ref, lab_np = scene.shade(i, T)
        m = _interior(lab_np) & _interior(labels[i]) & (lab_np == labels[i])
        diffs.append(np.abs(r.render(T, i)[m] - ref[m]).ravel() * 255.0)
    d = np.concatenate(diffs)
    return float(np.median(d)), float(np.percentile(d, 95))


@pytest.mark.parametrize("shading,median_tol,p95_tol", [("flat", FLAT_MEDIAN_TOL, FLAT_P95_TOL),
                                                        ("lambert", LAMBERT_MEDIAN_TOL, LAMBERT_P95_TOL)])
def test_body_colours_agree_with_numpy_path(body_scene, shading, median_tol, p95_tol):
    body, cams, T, labels = body_scene
    med, p95 = _agreement(body, cams, T, labels, shading)
    print(f"{shading}: median {med:.2f}, p95 {p95:.2f} levels")
    assert med <= median_tol and p95 <= p95_tol, f"{shading}: median {med:.2f}, p95 {p95:.2f} levels"


def test_bad_arguments_raise_render_error():
    cam = analytic_camera()
    with pytest.raises(RenderError, match="shading"):
        RC.ColorRenderer([quad_mesh()], [smooth], [cam], shading="phong")
    with pytest.raises(RenderError, match="textures"):
        RC.ColorRenderer([quad_mesh()], [], [cam])
    skewed = cam.replace(K=np.array([[300.0, 2.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]]))
    with pytest.raises(RenderError, match="skewed"):
        RC.ColorRenderer([quad_mesh()], [smooth], [skewed])


# ---------------------------------------------------------------------------
# the simulator


def test_cli_simulate_with_pyrender_writes_a_valid_video(tmp_path):
    out = tmp_path / "sim"
    res = CliRunner().invoke(main, ["-q", "simulate", "-o", str(out), "--motion", "punch", "--frames", "5",
                                    "--size", "96x72", "--calibration", "none", "--noise", "0",
                                    "--background-frames", "1", "--save-labels", "--renderer", "pyrender"])
    assert res.exit_code == 0, res.output
    rig = load_rig(out / "rig.yaml")
    with open_video(rig, str(out / "video.avi")) as src:
        frames = list(src)
    with open_video(rig, str(out / "background.avi")) as src:
        empty = next(iter(src))
    assert len(frames) == 5
    for f, views in enumerate(frames):
        for i, (view, bg) in enumerate(zip(views, empty)):
            assert view.shape == (72, 96, 3) and view.dtype == np.uint8
            lab = cv2.imread(str(out / "labels" / rig.cameras[i].name / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
            changed = np.abs(view.astype(int) - bg.astype(int)).max(axis=2) > 0
            keep = _uniform(lab)
            # the subject is drawn where its region image is, the room everywhere else
            assert not changed[keep & (lab == 0)].any()
            assert changed[keep & (lab > 0)].mean() > 0.95
            assert (lab > 0).sum() > 50
    assert "renderer: pyrender" in (out / "simulation.yaml").read_text()


def test_simulate_rejects_an_unknown_renderer(tmp_path):
    from mvtrack.errors import InputError

    with pytest.raises(InputError, match="renderer"):
        S.simulate(tmp_path, S.SimOptions(motion="punch", n_frames=1, renderer="vulkan", calibration="none"))
