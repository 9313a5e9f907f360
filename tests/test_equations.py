"""The equation builder: rows against finite differences, numba against the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
from tracking_scenes import box_body, raycast, ring

from mvtrack import equations as eq
from mvtrack.camera import Camera, look_at, projection_jacobian
from mvtrack.kinematics import apply_increment, forward_kinematics, point_jacobian, rest_pose
from mvtrack.rotations import exp_so3

W, H = 320, 240
#: Wavelength (pixels) of the analytic test image; long enough that bilinear
#: sampling of the analytic gradient is accurate to a fraction of a percent.
WAVE = 40.0


def smooth_image(u, v):
    k = 2 * np.pi / WAVE
    return 120 + 50 * np.sin(k * u + 0.3) * np.cos(0.8 * k * v) + 30 * np.sin(0.6 * k * (u + v))


def smooth_gradient(u, v):
    k = 2 * np.pi / WAVE
    gx = 50 * k * np.cos(k * u + 0.3) * np.cos(0.8 * k * v) + 30 * 0.6 * k * np.cos(0.6 * k * (u + v))
    gy = -50 * 0.8 * k * np.sin(k * u + 0.3) * np.sin(0.8 * k * v) + 30 * 0.6 * k * np.cos(0.6 * k * (u + v))
    return gx, gy


def analytic_stack():
    uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    img = smooth_image(uu, vv).astype(np.float32)
    gx, gy = smooth_gradient(uu, vv)
    return img, gx.astype(np.float32), gy.astype(np.float32)


def random_pose(body, rng, scale=0.4):
    pose = rest_pose(body)
    delta = rng.normal(0, scale, body.layout.n)
    delta[:3] = rng.normal(0, 0.05, 3)
    return apply_increment(body, pose, delta)


def camera_facing(target=(0.0, 0.0, 1.0), eye=(3.2, 0.9, 1.4)):
    K = np.array([[290.0, 0, 161.3], [0, 295.0, 118.4], [0, 0, 1]])
    return Camera("c", (W, H), K=K, R_world_cam=look_at(np.array(eye), np.array(target)),
                  t_world_cam=np.array(eye))


def random_points(body, T, rng, per_part=40):
    """Points on (near) each part's mesh, grouped by part -> PointSet."""
    ps, starts = [], [0]
    for j, part in enumerate(body.parts):
        idx = rng.integers(0, len(part.vertices), per_part)
        p = part.vertices[idx] * rng.uniform(0.7, 1.0, (per_part, 1))
        ps.append(p)
        starts.append(starts[-1] + per_part)
    p = np.concatenate(ps)
    n = len(p)
    return eq.PointSet(p, rng.uniform(60, 180, n), rng.uniform(0.2, 1.0, n),
                       np.array(starts, np.int64), np.zeros((n, 2)))


def project_points(body, T, pts, cam):
    part = pts.part
    p_w = np.einsum("nij,nj->ni", T[part, :3, :3], pts.p_part) + T[part, :3, 3]
    uv, z = cam.project(p_w)
    return uv, z


def test_rows_match_finite_differences(body, rng):
    """Each pixel's row = d(warped residual)/d(motion parameter), for all 39 parameters."""
    cam = camera_facing()
    cols = eq.Columns(body)
    pose = random_pose(body, rng, 0.25)
    T = forward_kinematics(body, pose)
    pts = random_points(body, T, rng, per_part=6)
    img, gx, gy = analytic_stack()
    A, r, valid = eq.reference_rows(cols, pts, T, cam.T_cam_world, cam.K, img, gx, gy)
    assert valid.sum() > 50
    ref = pts.ref[valid]

    def resid(delta):
        Td = forward_kinematics(body, apply_increment(body, pose, delta))
        uv, _ = project_points(body, Td, pts, cam)
        return smooth_image(uv[valid, 0], uv[valid, 1]) - ref

    r0 = resid(np.zeros(cols.n))
    np.testing.assert_allclose(r, r0, atol=0.5)  # bilinear vs analytic image
    eps = 1e-6
    num = np.zeros_like(A)
    for k in range(cols.n):
        d = np.zeros(cols.n)
        d[k] = eps
        dm = d.copy()
        dm[k] = -eps
        num[:, k] = (resid(d) - resid(dm)) / (2 * eps)
    scale = np.abs(num).max(axis=1, keepdims=True) + 1e-9
    err = np.abs(A - num) / scale
    assert err.max() < 1e-2, err.max()
    # zero outside each point's chain, and non-zero on it
    part = pts.part[valid]
    for i in range(len(A)):
        chain = set(cols.chain_tab[part[i], : cols.chain_len[part[i]]])
        off = [k for k in range(cols.n) if k not in chain]
        assert np.all(A[i, off] == 0.0)


def test_reference_rows_match_kinematics_jacobians(body, rng):
    """The broadcast rows equal g^T (projection Jacobian) R_cw (point Jacobian), term by term."""
    cam = camera_facing()
    cols = eq.Columns(body)
    T = forward_kinematics(body, random_pose(body, rng))
    pts = random_points(body, T, rng, per_part=10)
    img, gx, gy = analytic_stack()
    A, r, valid = eq.reference_rows(cols, pts, T, cam.T_cam_world, cam.K, img, gx, gy)
    from mvtrack.imageops import bilinear

    part = pts.part[valid]
    p_part = pts.p_part[valid]
    for i in range(0, len(A), 7):
        j = part[i]
        p_w = T[j, :3, :3] @ p_part[i] + T[j, :3, 3]
        Jp = point_jacobian(body, T, j, p_w[None])[0]                  # (3, n)
        p_c = cam.world_to_cam(p_w[None])
        Jpi = projection_jacobian(cam.K, np.zeros(5), p_c)[0]         # (2, 3)
        uv, _ = cam.project(p_w[None])
        g = np.array([bilinear(gx, uv[:, 0], uv[:, 1])[0], bilinear(gy, uv[:, 0], uv[:, 1])[0]])
        row = g @ Jpi @ cam.R_world_cam.T @ Jp
        np.testing.assert_allclose(A[i], row, rtol=1e-9, atol=1e-9 * np.abs(row).max())


@pytest.mark.parametrize("robust,photo", [("none", 0.0), ("huber", 0.0), ("tukey", 0.0), ("huber", 0.1)])
def test_numba_builder_equals_numpy_reference(body, rng, robust, photo):
    cols = eq.Columns(body)
    T = forward_kinematics(body, random_pose(body, rng))
    img, gx, gy = analytic_stack()
    stack = eq.make_stack(img, gx, gy)
    kind = eq.ROBUST_KINDS[robust]
    ne = eq.NormalEquations(len(body.parts), cols.n)
    H_ref = np.zeros((cols.n, cols.n))
    g_ref = np.zeros(cols.n)
    for c, eye in enumerate([(3.2, 0.9, 1.4), (-0.5, 3.1, 1.0), (-2.9, -1.2, 2.0)]):
        cam = camera_facing(eye=eye)
        pts = random_points(body, T, rng, per_part=300)
        resid = np.zeros(pts.n)
        eq.accumulate(ne, pts, T, cam.T_cam_world, cam.K, stack, kind, 25.0, resid, photo_prior=photo)
        Hc, gc, rc = eq.reference_normal_equations(cols, pts, T, cam.T_cam_world, cam.K, img, gx, gy,
                                                   kind, 25.0, photo_prior=photo)
        np.testing.assert_array_equal(np.isnan(resid), np.isnan(rc))
        np.testing.assert_allclose(resid[~np.isnan(rc)], rc[~np.isnan(rc)], rtol=1e-9, atol=1e-6)
        H_ref += Hc
        g_ref += gc
    H, g = ne.finish(T, cols)
    assert ne.n_equations > 1000
    scale = np.abs(H_ref).max()
    assert np.abs(H - H_ref).max() <= 1e-9 * scale
    assert np.abs(g - g_ref).max() <= 1e-9 * np.abs(g_ref).max()
    np.testing.assert_allclose(H, H.T, atol=1e-12 * scale)


def test_unseen_part_has_zero_rows(body, rng):
    """A leaf part without points gets all-zero rows and columns of its own dofs."""
    cols = eq.Columns(body)
    T = forward_kinematics(body, random_pose(body, rng))
    img, gx, gy = analytic_stack()
    stack = eq.make_stack(img, gx, gy)
    cam = camera_facing()
    pts = random_points(body, T, rng, per_part=100)
    leaf = body.index["forearm_l"]
    keep = pts.part != leaf
    part = pts.part[keep]
    starts = np.searchsorted(part, np.arange(len(body.parts) + 1)).astype(np.int64)
    pts = eq.PointSet(pts.p_part[keep], pts.ref[keep], pts.weight[keep], starts, pts.uv_ref[keep])
    ne = eq.NormalEquations(len(body.parts), cols.n)
    eq.accumulate(ne, pts, T, cam.T_cam_world, cam.K, stack, eq.ROBUST_NONE, 1.0, np.zeros(pts.n))
    H, g = ne.finish(T, cols)
    own = np.arange(cols.n)[cols.part == leaf]
    assert np.all(H[own] == 0) and np.all(H[:, own] == 0) and np.all(g[own] == 0)
    assert np.abs(H).max() > 0


def test_extract_points_backprojects_onto_the_surface():
    body = box_body(two_parts=True)
    cam = ring(n=1, radius=2.2)[0]
    pose = apply_increment(body, rest_pose(body), np.r_[0.02, -0.03, 0.01, 0.1, -0.2, 0.3, 0.2, 0.0, -0.4])
    T = forward_kinematics(body, pose)
    grey, labels, depth = raycast(body, T, cam)
    cols = eq.Columns(body)
    for stride in (1, 2, 4):
        from mvtrack.imageops import build_pyramid

        lev = {1: 0, 2: 1, 4: 2}[stride]
        pyr = build_pyramid(grey, cam, 3, with_gradients=False)
        pts = eq.extract_points(labels, depth, cam.K, cam.T_world_cam, T, cols.active, pyr[lev].image,
                                stride, 0.25)
        assert pts.n > 100 // stride**2
        # every point lies on its box surface (one coordinate at a face)
        for j, part in enumerate(body.parts):
            p = pts.p_part[pts.part_start[j]:pts.part_start[j + 1]]
            lo, hi = part.vertices.min(0), part.vertices.max(0)
            on_face = np.min(np.minimum(np.abs(p - lo), np.abs(p - hi)), axis=1)
            assert on_face.max() < 2e-6
            inside = np.all((p > lo - 1e-5) & (p < hi + 1e-5), axis=1)
            assert inside.all()
        # the point's projection at the reference pose is its level pixel
        part = pts.part
        p_w = np.einsum("nij,nj->ni", T[part, :3, :3], pts.p_part) + T[part, :3, 3]
        uv, _ = cam.project(p_w)
        np.testing.assert_allclose((uv + 0.5) / stride - 0.5, pts.uv_ref, atol=1e-4)
        if stride == 1:
            np.testing.assert_allclose(pts.ref, grey[uv[:, 1].round().astype(int), uv[:, 0].round().astype(int)],
                                       atol=1e-3)
            assert set(np.unique(pts.weight)) == {0.25, 1.0}


def test_builder_on_rotated_two_part_body_equals_explicit_rows(rng):
    """The part-centred moment arms of the kernel against world-origin ones of the rows."""
    body = box_body(two_parts=True)
    cols = eq.Columns(body)
    T = forward_kinematics(body, rest_pose(body))
    R = exp_so3(np.array([0.2, -0.1, 0.3]))
    T = T.copy()
    T[:, :3, :3] = R @ T[:, :3, :3]
    cam = camera_facing(target=(0, 0, 1.0), eye=(2.5, 0.5, 1.2))
    pts = random_points(body, T, rng, per_part=200)
    img, gx, gy = analytic_stack()
    A, r, valid = eq.reference_rows(cols, pts, T, cam.T_cam_world, cam.K, img, gx, gy)
    ne = eq.NormalEquations(2, cols.n)
    eq.accumulate(ne, pts, T, cam.T_cam_world, cam.K, eq.make_stack(img, gx, gy), 0, 1.0, np.zeros(pts.n))
    H, g = ne.finish(T, cols)
    w = pts.weight[valid][:, None]
    np.testing.assert_allclose(H, A.T @ (w * A), rtol=1e-9, atol=1e-9 * np.abs(H).max())
    np.testing.assert_allclose(g, (w * A).T @ (-r), rtol=1e-9, atol=1e-9 * np.abs(g).max())


def test_points_occluded_at_the_estimate_are_left_out(body, rng):
    """With a region image at the estimate, a point whose warped pixel shows another part gives no row."""
    cols = eq.Columns(body)
    T = forward_kinematics(body, random_pose(body, rng))
    img, gx, gy = analytic_stack()
    stack = eq.make_stack(img, gx, gy)
    cam = camera_facing()
    pts = random_points(body, T, rng, per_part=50)
    uv, _ = project_points(body, T, pts, cam)
    labels = np.zeros((H, W), np.uint8)
    iu = np.clip(np.floor(uv[:, 0] + 0.5).astype(int), 0, W - 1)
    iv = np.clip(np.floor(uv[:, 1] + 0.5).astype(int), 0, H - 1)
    labels[iv, iu] = pts.part + 1                          # every point visible ...
    hidden = pts.part == body.index["chest"]
    labels[iv[hidden], iu[hidden]] = body.index["upper_arm_r"] + 1   # ... but the chest's
    ne = eq.NormalEquations(len(body.parts), cols.n)
    res = np.zeros(pts.n)
    eq.accumulate(ne, pts, T, cam.T_cam_world, cam.K, stack, 0, 1.0, res, vis_labels=labels, vis_stride=1)
    ne0 = eq.NormalEquations(len(body.parts), cols.n)
    res0 = np.zeros(pts.n)
    eq.accumulate(ne0, pts, T, cam.T_cam_world, cam.K, stack, 0, 1.0, res0)
    inside = np.isfinite(res0)
    assert np.all(np.isnan(res[hidden & inside]))
    keep = ~hidden & inside
    # collisions of two points on one pixel aside, the others keep their rows
    assert np.isfinite(res[keep]).mean() > 0.9
    assert ne.n_equations < ne0.n_equations
