"""The tracker's absolute terms (mvtrack.anchors, mvtrack.silterms; the masks: mvtrack.foreground):
rows against finite differences, masks, and the silhouette term alone pulling a displaced pose back
onto a known silhouette."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import fd_jacobian as _fd_jacobian
from conftest import ring_cameras

from mvtrack import anchors as A
from mvtrack import equations as eq
from mvtrack import foreground as FG
from mvtrack import silterms as ST
from mvtrack.imageops import bilinear
from mvtrack.kinematics import apply_increment, forward_kinematics, pose_from_world, rest_pose
from mvtrack.silhouette import (INTER_FRAME_SHIFT_PX, Background, SilhouetteOptions, clean_mask, foreground_mask, iou,
                                raw_foreground, signed_distance)


def _pose(body, rng, scale=0.2):
    d = rng.normal(0, scale, body.layout.n)
    d[:3] = [0.05, -0.03, 0.0]
    return apply_increment(body, rest_pose(body), d)


def _project(T, pts, cam, K=None):
    K = cam.K if K is None else K
    part = pts.part
    p_w = np.einsum("nij,nj->ni", T[part, :3, :3], pts.p_part) + T[part, :3, 3]
    p_c = cam.world_to_cam(p_w)
    return np.stack([K[0, 0] * p_c[:, 0] / p_c[:, 2] + K[0, 2], K[1, 1] * p_c[:, 1] / p_c[:, 2] + K[1, 2]], 1)


def _render(body, cams, T):
    from mvtrack.render import Renderer

    return Renderer(body, cams, backend="numba").render_all(T)


def _disc_frame(cam, centre, radius, levels=1):
    w, h = cam.size
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    mask = (uu - centre[0]) ** 2 + (vv - centre[1]) ** 2 < radius**2
    return ST.silhouette_frame(mask, levels), mask


def _points_on_parts(body, rng, n_per_part=8):
    ps, starts = [], [0]
    for part in body.parts:
        idx = rng.integers(0, len(part.vertices), n_per_part)
        ps.append(part.vertices[idx] * rng.uniform(0.6, 1.0, (n_per_part, 1)))
        starts.append(starts[-1] + n_per_part)
    p = np.concatenate(ps)
    return eq.PointSet(p, np.full(len(p), -ST.OUTLINE_INSET_PX), np.ones(len(p)), np.array(starts, np.int64),
                       np.zeros((len(p), 2)))


def test_silhouette_rows_match_finite_differences(body, rng, monkeypatch):
    """The outline rows: d D(proj(p)) / d(motion) over all 39 parameters, D the distance field's
    bilinear interpolant (a large disc, off-centre: a smooth field over the body), accumulated
    like the tracker does (Huber off here)."""
    monkeypatch.setattr(A, "SIL_HUBER_PX", 1e6)
    monkeypatch.setattr(A, "SIL_INSIDE_CUT_PX", 1e6)
    cam = ring_cameras(1)[0]
    cols = eq.Columns(body)
    pose = _pose(body, rng)
    T = forward_kinematics(body, pose)
    centre, radius = (-60.0, 100.0), 230.0
    frame, _ = _disc_frame(cam, centre, radius)
    pts = _points_on_parts(body, rng)
    anc = A.Anchors([cam], 1, len(body.parts), cols.active, silhouette_weight=0.7, foreground=[None])
    anc.load([frame])
    anc.sil_pts = [[pts]]
    anc.cov_pts = [[None]]
    ne = eq.NormalEquations(len(body.parts), cols.n)
    anc._add_silhouette(ne, 0, T, True)
    H, g = ne.finish(T, cols)
    D = frame.stacks[0][:, :, 0]

    def resid(Td):
        uv = _project(Td, pts, cam)
        return bilinear(D, uv[:, 0], uv[:, 1]) - pts.ref

    r = resid(T)
    assert np.ptp(r) > 20                       # points on both sides of the boundary
    J = _fd_jacobian(body, pose, resid, cols.n)
    w = 0.7 * A.FALLBACK_INFO_RATIO             # no flow points: the fallback information ratio
    H_ref = w * J.T @ J
    g_ref = -w * J.T @ r
    scale = np.abs(H_ref).max()
    assert np.abs(H - H_ref).max() < 0.03 * scale
    assert np.abs(g - g_ref).max() < 0.03 * np.abs(g_ref).max()


def test_coverage_rows_match_finite_differences(body, rng):
    """Coverage rows r = n . (q - proj(p)) against finite differences (exact: no image sampling)."""
    cam = ring_cameras(1)[0]
    cols = eq.Columns(body)
    pose = _pose(body, rng)
    T = forward_kinematics(body, pose)
    labels, depth = _render(body, [cam], T)[0]
    # the foreground: the model's own silhouette grown by a few pixels, so every grown pixel is uncovered
    import cv2

    mask = cv2.dilate((labels > 0).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    cov = ST.coverage_points(labels, depth, mask, cam.K, cam.T_world_cam, T, cols.active, stride=2)
    assert cov.size > 50
    K1 = cam.scaled(0.5).K
    ne = eq.NormalEquations(len(body.parts), cols.n)
    ST.accumulate_coverage(ne, cov, T, cam.T_cam_world, K1, huber_c=1e6, weight=1.3)
    H, g = ne.finish(T, cols)
    part = np.repeat(np.arange(len(body.parts)), np.diff(cov.part_start))
    ps = eq.PointSet(cov.p_part, np.zeros(cov.size), np.ones(cov.size), cov.part_start, np.zeros((cov.size, 2)))
    assert np.array_equal(ps.part, part)

    def resid(Td):
        uv = _project(Td, ps, cam, K1)
        return np.einsum("nd,nd->n", cov.n, cov.q - uv)

    r = resid(T)
    assert np.all(r > 0) and np.all(r < 4.0)     # uncovered pixels lie outside, within the grown band
    J = _fd_jacobian(body, pose, resid, cols.n)
    H_ref = 1.3 * J.T @ J
    g_ref = -1.3 * J.T @ r
    np.testing.assert_allclose(H, H_ref, atol=1e-5 * np.abs(H_ref).max())
    np.testing.assert_allclose(g, g_ref, atol=1e-5 * np.abs(g_ref).max())
    # the pairs' model points lie on the model's outline at the render's pose
    uv0 = _project(T, ps, cam)
    lab = labels[np.clip(np.rint(uv0[:, 1]).astype(int), 0, 239), np.clip(np.rint(uv0[:, 0]).astype(int), 0, 319)]
    assert np.mean(lab == part + 1) > 0.95


def test_template_points_register_and_compare_at_zero_residual(body, rng):
    """Registered at a pose and compared with the same image at that pose, every visible template
    point has zero residual; points the render does not show (other part, or behind) are dropped."""
    from mvtrack.tracker import ViewImages

    cams = ring_cameras(2)
    cols = eq.Columns(body)
    T = forward_kinematics(body, _pose(body, rng))
    renders = _render(body, cams, T)
    uu, vv = np.meshgrid(np.arange(320.0), np.arange(240.0))
    imgs = []
    for i, c in enumerate(cams):
        vi = ViewImages(c, 2)
        vi.fill((110 + 60 * np.sin(0.21 * uu + i) * np.cos(0.17 * vv)).astype(np.float32))
        imgs.append(vi)
    anc = A.Anchors(cams, 2, len(body.parts), cols.active, template_weight=1.0)
    anc.register_templates(T, renders, imgs)
    anc.begin(T, renders, {}, None)
    for vi in range(2):
        for lev in range(2):
            full, vis = anc.templates[vi][lev], anc.tmpl_pts[vi][lev]
            assert vis.n >= 0.95 * full.n and vis.n > 100
            ne = eq.NormalEquations(len(body.parts), cols.n)
            resid = np.zeros(vis.n)
            eq.accumulate(ne, vis, T, cams[vi].T_cam_world, imgs[vi].cameras[lev].K, imgs[vi].stacks[lev],
                          eq.ROBUST_NONE, 1.0, resid, False)
            assert np.nanmax(np.abs(resid)) < 1e-3
    # at another pose a part moved away: its points are no longer where the render shows it
    T2 = forward_kinematics(body, apply_increment(body, pose_from_world(body, T), np.r_[0.0, 0.4, 0.0,
                                                                                       np.zeros(cols.n - 3)]))
    r2 = _render(body, cams, T2)
    vis2 = A.visible_points(anc.templates[0][0], r2[0][0], r2[0][1], cams[0].K, cams[0].T_cam_world, T)
    assert vis2.n < 0.5 * anc.templates[0][0].n


def _noisy_scene(rng, colour=(40, 160, 90)):
    H, W = 240, 320
    bg = np.clip(rng.normal(120, 30, (H, W, 3)), 0, 255).astype(np.float32)
    frames = [np.clip(bg + rng.normal(0, 2, bg.shape), 0, 255).astype(np.uint8) for _ in range(9)]
    from mvtrack.silhouette import background_from_frames

    model = background_from_frames(frames)
    view = np.clip(bg + rng.normal(0, 2, bg.shape), 0, 255).astype(np.uint8)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    body = ((uu - 160) / 25.0) ** 2 + ((vv - 120) / 80.0) ** 2 < 1
    arm = (np.abs(vv - 90) < 3) & (uu > 160) & (uu < 230)
    view[body | arm] = colour
    view[5:7, 10:12] = 255   # a speck
    return model, view, body | arm


def test_fast_foreground_equals_the_silhouette_module(rng):
    model, view, truth = _noisy_scene(rng)
    fm = FG.ForegroundModel(model)
    mask = fm.mask(view)
    ref = foreground_mask(view, model)
    assert np.array_equal(mask, ref)
    assert iou(mask, truth) > 0.97
    # single-frame background (noise estimated per image)
    single = Background(model.mean, None)
    assert np.array_equal(FG.ForegroundModel(single).mask(view), foreground_mask(view, single))
    # clean_roi equals clean_mask on a raw decision; empty in, empty out
    raw = fm.raw(view)
    np.testing.assert_array_equal(FG.clean_roi(raw)[0], clean_mask(raw))
    m0, box = FG.clean_roi(np.zeros_like(raw))
    assert box is None and not m0.any()
    specks = np.zeros_like(raw)
    specks[10:12, 10:12] = 1                              # only blobs too small to keep
    m1, box = FG.clean_roi(specks)
    assert box is None and not m1.any() and not clean_mask(specks).any()


def test_chroma_kernel_equals_colour_distortion_bit_for_bit(rng):
    """The single-frame background's noise is a median of the distortion: the kernel's values are
    numpy's float32 ones exactly (random colours, and a gained background as the model passes it)."""
    from mvtrack.silhouette import colour_distortion

    view = rng.integers(0, 256, (61, 83, 3)).astype(np.uint8)
    for mean in (rng.uniform(0, 255, (61, 83, 3)).astype(np.float32),
                 np.ascontiguousarray(view.astype(np.float32) * np.float32(1.0137)), np.zeros((61, 83, 3), np.float32)):
        np.testing.assert_array_equal(FG.chroma_distortion(view, mean), colour_distortion(view, mean)[1])


def test_fast_foreground_equals_the_silhouette_module_under_a_gain(rng):
    """A brightened or recoloured frame (automatic exposure, white balance): the fast path makes the
    reference's decision, with a background model and with a single background image."""
    model, view, truth = _noisy_scene(rng)
    for gains in ((1.2, 1.2, 1.2), (1.1, 1.0, 0.92)):
        changed = np.clip(view.astype(np.float32) * np.float32(gains), 0, 255).astype(np.uint8)
        fm = FG.ForegroundModel(model)
        assert np.array_equal(fm.mask(changed), foreground_mask(changed, model))
        assert iou(fm.mask(changed), truth) > 0.95
        single = Background(model.mean, None)
        assert np.array_equal(FG.ForegroundModel(single).mask(changed), foreground_mask(changed, single))


def test_fast_foreground_drops_the_halo_of_lossy_video(rng):
    """The halo that lossy video leaves beside a contrasty subject (a weak copy of its difference, as
    subsampled chroma and ringing make it) is not foreground, in the fast path as in the reference."""
    import cv2

    model, view, truth = _noisy_scene(rng)
    k = np.ones((5, 5), np.uint8)
    ring = (cv2.dilate(truth.astype(np.uint8), k) > 0) & ~truth     # 2 px around the subject
    bgc = model.mean[ring]
    view = view.copy()
    view[ring] = np.clip(bgc + 0.2 * (np.array([40, 160, 90], np.float32) - bgc), 0, 255).astype(np.uint8)
    # the halo rule alone (shift_px 0, the default): this background is white noise, every pixel
    # an edge, where the misregistration tolerance would take the closest of 5 unrelated colours
    opt = SilhouetteOptions()
    fm = FG.ForegroundModel(model, opt)
    raw = fm.raw(view).astype(bool)
    ref = raw_foreground(view, model, opt)
    assert np.array_equal(raw, ref)
    no_halo = FG.ForegroundModel(model, replace(opt, edge_fraction=0.0)).raw(view).astype(bool)
    assert np.count_nonzero(no_halo & ring) > 0.5 * ring.sum()     # the halo is strong enough to count
    assert np.count_nonzero(raw & ring) < 0.2 * ring.sum()         # ... and suppressed
    assert iou(fm.mask(view), truth) > 0.95


def test_the_halo_has_the_background_s_brightness_a_dim_limb_does_not(rng):
    """Beside a contrasty part, a weak pixel is dropped as halo only where its brightness is the
    background's (lossy video's halo: subsampled chroma, ringing); a limb whose colour is close to
    the background's but brighter by more than ``min_difference`` stays, in the fast path as in the
    reference. Without ``halo_luma`` the limb's pixels next to the part are dropped as well."""
    import cv2

    H, W = 120, 160
    grey = np.full((H, W, 3), 100.0, np.float32)
    frames = [np.clip(grey + rng.normal(0, 1.5, grey.shape), 0, 255).astype(np.uint8) for _ in range(9)]
    from mvtrack.silhouette import LUMA_BGR, background_from_frames

    model = background_from_frames(frames)
    view = np.clip(grey + rng.normal(0, 1.5, grey.shape), 0, 255).astype(np.uint8)
    block = np.zeros((H, W), bool)
    block[40:80, 60:100] = True
    limb = np.zeros((H, W), bool)
    limb[40:80, 100:103] = True                       # 3 px wide, against the block's right side
    halo = (cv2.dilate(block.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0) & ~block & ~limb
    halo[:, 100:] = False
    strong = np.array([250.0, 20.0, 250.0], np.float32)
    c = grey[0, 0] + 0.2 * (strong - grey[0, 0])
    c += float(grey[0, 0] @ LUMA_BGR - c @ LUMA_BGR)   # the block's colour, the background's brightness
    view[block] = strong.astype(np.uint8)
    view[halo] = np.clip(c, 0, 255).astype(np.uint8)
    view[limb] = (115, 115, 115)                       # brighter by 15 grey levels, the same chromaticity
    for luma in (True, False):
        opt = SilhouetteOptions(halo_luma=luma)
        raw = FG.ForegroundModel(model, opt).raw(view).astype(bool)
        assert np.array_equal(raw, raw_foreground(view, model, opt))
        assert np.count_nonzero(raw & halo) < 0.2 * halo.sum(), (np.count_nonzero(raw & halo), halo.sum())
        if luma:
            assert np.count_nonzero(raw & limb) > 0.9 * limb.sum()
        else:
            assert np.count_nonzero(raw & limb) < 0.7 * limb.sum(), np.count_nonzero(raw & limb, axis=0)[99:104]
    no_halo = FG.ForegroundModel(model, SilhouetteOptions(edge_fraction=0.0)).raw(view).astype(bool)
    assert np.count_nonzero(no_halo & halo) > 0.8 * halo.sum()   # the halo is strong enough to count


def test_foreground_tolerates_a_background_one_pixel_off(rng):
    """Sharp background edges a pixel or two away from where the model has them (ringing of a clip
    encoded apart from the video, a camera's vibration) are not foreground with ``shift_px = 1``
    (the tracker's on inter-frame video), in the fast path as in the reference: of a 2 px band the
    tolerance leaves a 1 px line, which the score's 3x3 median removes. Without it (the default)
    they are. The subject stays whole."""
    H, W = 240, 320
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    tiles = ((uu // 16 + vv // 16) % 2).astype(np.float32)            # a chequered floor, sharp edges
    bg = np.stack([60 + 120 * tiles, 50 + 100 * tiles, 140 - 60 * tiles], 2).astype(np.float32)
    frames = [np.clip(bg + rng.normal(0, 2, bg.shape), 0, 255).astype(np.uint8) for _ in range(9)]
    from mvtrack.silhouette import background_from_frames

    model = background_from_frames(frames)
    moved = np.roll(bg, 2, axis=1)                                  # the scene two pixels to the right
    view = np.clip(moved + rng.normal(0, 2, bg.shape), 0, 255).astype(np.uint8)
    body = ((uu - 160) / 25.0) ** 2 + ((vv - 120) / 80.0) ** 2 < 1
    view[body] = (40, 200, 90)
    edges = (np.roll(tiles, 2, axis=1) != tiles) & ~body
    edges[:, :2] = False                                            # np.roll's wrap-around
    for shift in (0, 1):
        opt = SilhouetteOptions(shift_px=shift)
        fast = FG.ForegroundModel(model, opt)
        raw = fast.raw(view).astype(bool)
        assert np.array_equal(raw, raw_foreground(view, model, opt))
        assert np.array_equal(fast.mask(view), foreground_mask(view, model, opt))
        if shift == 0:
            assert np.count_nonzero(raw & edges) > 0.5 * edges.sum()
        else:
            assert np.count_nonzero(raw & edges) < 0.01 * edges.sum()
            assert iou(fast.mask(view), body) > 0.97
    assert SilhouetteOptions().shift_px == 0 and INTER_FRAME_SHIFT_PX == 1


def test_distance_field_pyramid(rng):
    cam = ring_cameras(1)[0]
    frame, mask = _disc_frame(cam, (160.0, 120.0), 50.0, levels=3)
    D0 = frame.stacks[0][:, :, 0]
    ref = signed_distance(mask)
    near = np.abs(ref) < 20
    assert np.abs(D0 - ref)[near].max() < 1.0           # blurred, 5x5 mask: within a pixel
    D2 = frame.stacks[2][:, :, 0]                        # level 2: quarter size, level pixels
    assert D2.shape == (60, 80)
    assert abs(float(D2[30, 40]) - float(ref[121, 161]) / 4) < 1.5
    # the band: exact inside the box, clamped outside it
    m2, box = FG.clean_roi(mask.astype(np.uint8), SilhouetteOptions(), ST.SIL_BAND_PX)
    fb = ST.silhouette_frame(m2, 1, box)
    assert float(fb.stacks[0][:, :, 0].max()) <= ST.SIL_BAND_PX + 1e-3


def test_silhouette_term_alone_pulls_a_displaced_pose_back(body, rng):
    """Known silhouettes of 4 views; the pose displaced (5 cm, 0.1 rad per joint); Gauss-Newton on the
    silhouette term alone (outline + coverage, re-rendered each iteration) brings it back."""
    from mvtrack.evaluate import frame_errors
    from mvtrack.render import Renderer
    from mvtrack.solver import solve_increment
    from mvtrack.tracker import PoseMath

    cams = ring_cameras(4)
    cols = eq.Columns(body)
    pm = PoseMath(body)
    rend = A.CachedRenderer(Renderer(body, cams, backend="numba"))
    pose_true = _pose(body, rng, 0.15)
    T_true = pm.fk(pose_true)
    masks = [lab > 0 for lab, _ in rend.render_all(T_true)]
    anc = A.Anchors(cams, 3, len(body.parts), cols.active, silhouette_weight=1.0, foreground=[None] * 4,
                    renderer=rend)
    anc.load([ST.silhouette_frame(m, 3) for m in masks])
    d = rng.normal(0, 0.1, cols.n)
    d[:3] = [0.05, -0.04, 0.03]
    pose = pm.apply(pose_true, d)
    err0 = frame_errors(body, pm.fk(pose), T_true)[0]
    iou0 = np.mean([iou(lab > 0, m) for (lab, _), m in zip(rend.render_all(pm.fk(pose)), masks)])
    ne = eq.NormalEquations(len(body.parts), cols.n)
    for lev in (2, 2, 2, 1, 1, 1, 0, 0, 0, 0):
        T = pm.fk(pose)
        anc.begin(T, rend.render_all(T))
        ne.reset()
        anc.add(ne, lev, T, None)
        H, g = ne.finish(T, cols)
        pose = pm.apply(pose, solve_increment(H, g, cols.is_trans).delta)
    T = pm.fk(pose)
    err1 = frame_errors(body, T, T_true)[0]
    iou1 = np.mean([iou(lab > 0, m) for (lab, _), m in zip(rend.render_all(T), masks)])
    assert err0 > 40.0
    assert err1 < 0.4 * err0, (err0, err1)
    assert iou1 > 0.95 and iou1 > iou0 + 0.1, (iou0, iou1)


def test_cached_renderer_shares_renders_at_one_pose(body):
    class Counting:
        backend = "x"

        def __init__(self):
            self.n = 0

        def render_all(self, T):
            self.n += 1
            return [T.sum()]

    inner = Counting()
    c = A.CachedRenderer(inner)
    T1, T2 = np.eye(4)[None].repeat(2, 0), 2 * np.eye(4)[None].repeat(2, 0)
    c.render_all(T1), c.render_all(T1.copy()), c.render_all(T2), c.render_all(T1)
    assert inner.n == 2
    c.render_all(3 * T1)
    c.render_all(T2)
    assert inner.n == 3
    assert c.backend == "x"


@pytest.mark.parametrize("bad", [-1.0, float("nan")])
def test_weights_must_be_non_negative(bad):
    from mvtrack.errors import InputError
    from mvtrack.tracker import TrackOptions

    with pytest.raises(InputError, match="weight"):
        TrackOptions(silhouette_weight=bad)
    with pytest.raises(InputError, match="weight"):
        TrackOptions(template_weight=bad)


def test_the_trackers_masks_drop_the_halo_on_lossy_video_only(body, rng):
    """TrackOptions.lossy_video (mvtrack track: from the video's codec) chooses the halo step, for
    colour views (a grey view has no chroma to bleed)."""
    from mvtrack.tracker import Tracker, TrackOptions

    cams = ring_cameras(2)
    colour = np.array([120, 100, 140], np.float32)
    bg = Background(np.tile(colour, (240, 320, 1)), np.full((240, 320), 2.0, np.float32))
    grey = Background(np.full((240, 320, 3), 120, np.float32), np.full((240, 320), 2.0, np.float32))
    lossy = Tracker(body, cams, TrackOptions(), backgrounds=[bg, grey])
    lossless = Tracker(body, cams, TrackOptions(lossy_video=False), backgrounds=[bg, bg])
    # a grey video stored as MJPG: JPEG's colour conversion leaves channels 2 levels apart
    jpeg_grey = Background(grey.mean + np.array([0.0, 2.0, 1.0], np.float32), grey.sigma)
    assert Tracker(body, cams, TrackOptions(), backgrounds=[jpeg_grey, bg]).anchors.foreground[0].options \
        .edge_fraction == 0.0
    assert [f.options.edge_fraction for f in lossy.anchors.foreground] == [SilhouetteOptions().edge_fraction, 0.0]
    assert [f.options.edge_fraction for f in lossless.anchors.foreground] == [0.0, 0.0]
    # the background one pixel off is tolerated on lossy colour video with inter-frame coding only
    intra = Tracker(body, cams, TrackOptions(inter_frame_video=False), backgrounds=[bg, grey])
    assert [f.options.shift_px for f in lossy.anchors.foreground] == [INTER_FRAME_SHIFT_PX, 0] == [1, 0]
    assert [f.options.shift_px for f in lossless.anchors.foreground] == [0, 0]
    assert [f.options.shift_px for f in intra.anchors.foreground] == [0, 0]
    assert [f.options.edge_fraction for f in intra.anchors.foreground] == [SilhouetteOptions().edge_fraction, 0.0]
    view = np.tile(colour.astype(np.uint8), (240, 320, 1))
    view[100:140, 100:200] = (20, 230, 40)
    subject = np.array([20, 230, 40], np.float32)
    view[98:100, 100:200] = view[140:142, 100:200] = (colour + 0.2 * (subject - colour)).astype(np.uint8)  # a weak copy
    truth = np.zeros((240, 320), bool)
    truth[100:140, 100:200] = True
    m_lossy = lossy.anchors.foreground[0].mask(view)
    m_lossless = lossless.anchors.foreground[0].mask(view)
    assert iou(m_lossy, truth) > 0.97 and np.count_nonzero(m_lossy & ~truth) < 40
    assert np.count_nonzero(m_lossless & ~truth) >= 300


def test_flow_gate_kernel_equals_the_numpy_rounding(rng):
    """The flow gate (numba): a point is gated where its level-0 pixel is off the grown mask."""
    H, W = 60, 80
    keep = rng.random((H, W)) < 0.6
    for lev in range(3):
        s = 2**lev
        uv = rng.uniform(-3, [W / s + 3, H / s + 3], size=(500, 2))   # off the image too: clamped
        uv[:50] = np.round(uv[:50] * 2) / 2                          # pixel centres and halves: ties
        weight = rng.random(500) + 0.1
        u = np.clip(np.rint((uv[:, 0] + 0.5) * s - 0.5).astype(np.int64), 0, W - 1)
        v = np.clip(np.rint((uv[:, 1] + 0.5) * s - 0.5).astype(np.int64), 0, H - 1)
        off = ~keep[v, u]
        want = np.where(off, 0.0, weight)
        n = ST._gate_kernel(uv, weight, keep, float(s))
        assert n == int(off.sum()) > 0
        np.testing.assert_array_equal(weight, want)


def test_abs_median_kernel_equals_the_numpy_median_bit_for_bit(rng):
    """equations.abs_median (the template term's robust scale) against np.median of the finite |r|."""
    abs_median = eq.abs_median

    for trial in range(300):
        n = int(rng.integers(1, 2500))
        r = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3)
        if trial % 3 == 0:
            r = np.round(r, 1)   # ties
        if trial % 4 == 0:
            r[rng.integers(0, n, size=n // 8 + 1)] = np.nan
        if trial % 5 == 0:
            r[rng.integers(0, n, size=n // 8 + 1)] = -np.inf
        a = np.abs(r)
        a = a[np.isfinite(a)]
        want = float(np.median(a)) if a.size else np.nan
        got = float(abs_median(r.copy()))
        assert got == want or (np.isnan(want) and np.isnan(got)), (n, got, want)
    assert np.isnan(abs_median(np.array([np.nan, np.inf])))
