"""The numba rasteriser against exact geometry and a numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

from mvtrack import raster
from mvtrack.body import load_default_body
from mvtrack.camera import Camera, look_at
from mvtrack.kinematics import forward_kinematics, rest_pose

#: Relative depth agreement where depth is exact up to float32 (1/z planes).
DEPTH_RTOL = 2e-6
#: Share of pixels where the numpy reference (float barycentrics, no snapping)
#: may label differently from the fixed-point kernel: edge ties only.
REFERENCE_TIE_FRACTION = 2e-3
NEAR = raster.DEFAULT_NEAR

K_PLAIN = np.array([[100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 1.0]])


def _render(tris, K=K_PLAIN, size=(40, 30), labels=None, cull_back=False, near=NEAR):
    """Render triangles given directly in the camera frame: (T, 3, 3) points."""
    tris = np.asarray(tris, float).reshape(-1, 3, 3)
    n = len(tris)
    verts = tris.reshape(-1, 3)
    faces = np.arange(3 * n, dtype=np.int64).reshape(n, 3)
    lab = np.ones(n, np.uint8) if labels is None else np.asarray(labels, np.uint8)
    T = np.eye(4)[None]
    return raster.render_view(verts, np.zeros(len(verts), np.int64), faces, lab, T,
                              np.ascontiguousarray(K), size[0], size[1], near, cull_back)


def _pix(u, v, z=2.0, K=K_PLAIN):
    """Camera-frame point at depth z that projects to pixel (u, v)."""
    return [(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]


def test_top_left_rule_covers_aligned_rectangle_exactly():
    # rectangle with corners on pixel centres (10, 5) - (20, 15), as two triangles
    a, b, c, d = _pix(10, 5), _pix(20, 5), _pix(20, 15), _pix(10, 15)
    lab, dep = _render([[a, b, c], [a, c, d]])
    expected = np.zeros((30, 40), bool)
    expected[5:15, 10:20] = True  # left and top edges in, right and bottom out
    assert np.array_equal(lab > 0, expected)
    assert np.allclose(dep[expected], 2.0, rtol=DEPTH_RTOL)
    assert np.all(dep[~expected] == 0)


@pytest.mark.parametrize("winding", [1, -1])
def test_shared_edges_draw_each_pixel_once(winding):
    # a fan of triangles around a centre, every edge through pixel centres
    centre = (17.0, 12.0)
    ring = [(8, 4), (17, 2), (29, 6), (31, 14), (25, 24), (12, 25), (5, 17)]
    tris = []
    for k in range(len(ring)):
        p, q = ring[k], ring[(k + 1) % len(ring)]
        tri = [_pix(*centre), _pix(*p), _pix(*q)]
        tris.append(tri[::winding])
    union, _ = _render(tris)
    singles = [(_render([t])[0] > 0) for t in tris]
    count = np.sum(singles, axis=0)
    assert count.max() == 1, "a pixel is covered by two triangles"
    assert np.array_equal(count > 0, union > 0)
    # the centre pixel (shared by all) is drawn exactly once
    assert count[12, 17] == 1


def test_depth_is_perspective_correct_on_a_slanted_plane():
    K = np.array([[120.0, 0.0, 31.3], [0.0, 95.0, 22.8], [0.0, 0.0, 1.0]])
    # plane n . p = 1 through strongly varying depth
    n = np.array([0.35, -0.2, 0.5])
    corners = []
    for u, v in [(-5, -5), (70, -5), (70, 55), (-5, 55)]:
        d = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
        corners.append(d / (n @ d))
    a, b, c, e = corners
    lab, dep = _render([[a, b, c], [a, c, e]], K=K, size=(64, 48))
    assert (lab > 0).all()
    uu, vv = np.meshgrid(np.arange(64), np.arange(48))
    d = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu, float)], -1)
    z_true = 1.0 / (d @ n)
    assert z_true.max() / z_true.min() > 1.5
    assert np.allclose(dep, z_true, rtol=DEPTH_RTOL)


def test_triangles_are_clipped_at_the_near_plane():
    K = np.array([[60.0, 0.0, 20.0], [0.0, 60.0, 15.0], [0.0, 0.0, 1.0]])
    # a floor-like triangle from behind the camera to 4 m ahead, 0.5 m below it
    a, b, c = [-3.0, 0.5, -2.0], [3.0, 0.5, -2.0], [0.0, 0.5, 4.0]
    lab, dep = _render([[a, b, c]], K=K, size=(40, 30))
    uu, vv = np.meshgrid(np.arange(40), np.arange(30))
    y = (vv - K[1, 2]) / K[1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(y > 0, 0.5 / y, np.inf)  # ray meets the plane y = 0.5
        x = np.where(np.isfinite(z), (uu - K[0, 2]) / K[0, 0] * z, np.inf)
    # inside the triangle (in the plane): between the two slanted edges, z <= 4
    inside = (z <= 4.0) & (np.abs(x) <= 3.0 * (4.0 - z) / 6.0) & (z >= NEAR)
    margin = (z <= 4.2) & (np.abs(x) <= 3.0 * (4.2 - z) / 6.0 + 0.05)
    core = (z <= 3.8) & (np.abs(x) <= 3.0 * (3.8 - z) / 6.0 - 0.05)
    drawn = lab > 0
    assert drawn.sum() > 100
    assert not (drawn & ~margin).any()
    assert not (core & ~drawn).any()
    assert np.allclose(dep[drawn & inside], z[drawn & inside], rtol=1e-5)
    # everything behind the camera: nothing drawn
    behind = [[p[0], p[1], -abs(p[2]) - 0.1] for p in (a, b, c)]
    lab_b, dep_b = _render([behind], K=K)
    assert not lab_b.any() and not dep_b.any()


def test_back_faces_are_culled_only_when_asked():
    front = [_pix(5, 5), _pix(5, 20), _pix(30, 5)]  # counter-clockwise seen from the camera
    back = front[::-1]
    for tri, visible_culled in ((front, True), (back, False)):
        lab_c, _ = _render([tri], cull_back=True)
        lab_n, _ = _render([tri], cull_back=False)
        assert lab_n.any()
        assert lab_c.any() == visible_culled


def test_nearest_surface_wins():
    far = [_pix(0, 0, 3.0), _pix(0, 29, 3.0), _pix(39, 0, 3.0)]
    near = [_pix(0, 0, 2.0), _pix(0, 29, 2.0), _pix(39, 0, 2.0)]
    for order in ((far, near, [1, 2]), (near, far, [2, 1])):
        lab, dep = _render([order[0], order[1]], labels=order[2])
        inner = lab > 0
        assert np.all(lab[inner] == 2)
        assert np.allclose(dep[inner], 2.0)


def _reference_render(verts_cam, faces, face_label, K, size, cull_back=True):
    """Plain numpy z-buffer with float barycentrics (no snapping, no clipping)."""
    w, h = size
    z = verts_cam[:, 2]
    uv = np.stack([K[0, 0] * verts_cam[:, 0] / z + K[0, 2], K[1, 1] * verts_cam[:, 1] / z + K[1, 2]], 1)
    labels = np.zeros((h, w), np.uint8)
    invz = np.zeros((h, w))
    for f, lab in zip(faces, face_label):
        p = uv[f]
        area = (p[1, 0] - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[1, 1] - p[0, 1]) * (p[2, 0] - p[0, 0])
        if area == 0 or (cull_back and area > 0):
            continue
        x0, x1 = int(max(np.ceil(p[:, 0].min()), 0)), int(min(np.floor(p[:, 0].max()), w - 1))
        y0, y1 = int(max(np.ceil(p[:, 1].min()), 0)), int(min(np.floor(p[:, 1].max()), h - 1))
        if x0 > x1 or y0 > y1:
            continue
        X, Y = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
        b = []
        for k in range(3):
            a_, c_ = p[(k + 1) % 3], p[(k + 2) % 3]
            b.append(((c_[0] - a_[0]) * (Y - a_[1]) - (c_[1] - a_[1]) * (X - a_[0])) / area)
        b = np.stack(b)
        inside = np.all(b >= 0, 0)
        iz = np.tensordot(1.0 / z[f], b, 1)
        sub_i, sub_l = invz[y0:y1 + 1, x0:x1 + 1], labels[y0:y1 + 1, x0:x1 + 1]
        upd = inside & (iz > sub_i)
        sub_i[upd] = iz[upd]
        sub_l[upd] = lab
    depth = np.where(invz > 0, 1.0 / np.where(invz > 0, invz, 1), 0.0)
    return labels, depth


def test_body_matches_numpy_reference():
    body = load_default_body()
    T = forward_kinematics(body, rest_pose(body))
    eye = np.array([2.2, -1.4, 1.6])
    cam = Camera("c", (160, 120), K=[[210.0, 0, 77.4], [0, 198.0, 63.1], [0, 0, 1]],
                 R_world_cam=look_at(eye, [0, 0, 1.0]), t_world_cam=eye)
    v, vp, f, fl = raster.pack_meshes([(p.vertices, p.faces) for p in body.parts])
    T_cam_part = np.ascontiguousarray(cam.T_cam_world @ T)
    lab, dep = raster.render_view(v, vp, f, fl, T_cam_part, np.array(cam.K), 160, 120, NEAR, True)
    Tv = T_cam_part[vp]
    v_cam = np.einsum("vij,vj->vi", Tv[:, :3, :3], v) + Tv[:, :3, 3]
    lab_r, dep_r = _reference_render(v_cam, f, fl, np.array(cam.K), (160, 120))
    assert (lab_r > 0).sum() > 2000
    diff = lab != lab_r
    assert diff.mean() < REFERENCE_TIE_FRACTION
    same = (lab == lab_r) & (lab > 0)
    assert np.allclose(dep[same], dep_r[same], rtol=DEPTH_RTOL)
    # culling back faces changes nothing on closed meshes
    lab_nc, dep_nc = raster.render_view(v, vp, f, fl, T_cam_part, np.array(cam.K), 160, 120, NEAR, False)
    assert np.array_equal(lab_nc, lab) and np.array_equal(dep_nc, dep)


def test_pack_meshes_offsets_and_labels():
    m0 = (np.zeros((3, 3)), np.array([[0, 1, 2]]))
    m1 = (np.ones((4, 3)), np.array([[0, 1, 2], [0, 2, 3]]))
    v, vp, f, fl = raster.pack_meshes([m0, m1])
    assert v.shape == (7, 3) and vp.tolist() == [0, 0, 0, 1, 1, 1, 1]
    assert f.tolist() == [[0, 1, 2], [3, 4, 5], [3, 5, 6]]
    assert fl.dtype == np.uint8 and fl.tolist() == [1, 2, 2]
    with pytest.raises(ValueError, match="255"):
        raster.pack_meshes([m0] * 256)
