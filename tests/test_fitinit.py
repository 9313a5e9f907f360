"""fit-init: the silhouette fit on rendered frames, its Jacobians, body scaling and the command.

Test frames: the region renderer's labels from a ring of 4 cameras (320x240),
a colour per part with a smooth texture, a textured background, Gaussian
noise; silhouettes from background subtraction, as the command makes them.
"""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import ring_cameras

from mvtrack.body import load_body
from mvtrack.bodyscale import limb_groups, scale_body
from mvtrack.fitinit import FitOptions, default_torso, fit_pose, render_labels
from mvtrack.fitlevels import downscale_mask
from mvtrack.fitoverlay import overlay_image
from mvtrack.fitresiduals import _Kinematics, _shape_rows
from mvtrack.fitsearch import locate_on_floor, search_heading
from mvtrack.guess import GuessSpec, pose_from_spec
from mvtrack.imageops import level_camera
from mvtrack.jointprior import joint_prior
from mvtrack.kinematics import Pose, apply_increment, forward_kinematics, point_jacobian, rest_pose
from mvtrack.partcolours import classify_colours, colour_classes, part_colours
from mvtrack.render import Renderer
from mvtrack.rotations import exp_so3
from mvtrack.silhouette import Background, SilhouetteOptions, foreground_mask

#: Sensor noise of the test frames (grey levels).
NOISE = 4.0
#: Joint error bound of the issue (m).
MAX_MEAN_JOINT_ERROR = 0.015


# ---------------------------------------------------------------------------
# test frames


def joint_points(body, T):
    """(M, 3) joint centres: every part frame origin and every distal marker."""
    pts = [T[:, :3, 3]]
    for _, j, p in body.marker_list:
        if np.linalg.norm(p) > 1e-9:
            pts.append((T[j, :3, :3] @ p + T[j, :3, 3])[None])
    return np.concatenate(pts)


def mean_joint_error(body, T_a, T_b, body_b=None) -> float:
    return float(np.linalg.norm(joint_points(body, T_a) - joint_points(body_b or body, T_b), axis=1).mean())


def render_views(body, cams, pose, rng, palette=None):
    """(views, backgrounds) BGR uint8: parts in their colours over a textured background."""
    rend = Renderer(body, cams, backend="numba")
    T = forward_kinematics(body, pose)
    P = len(body.parts)
    if palette is None:
        hsv = np.stack([rng.integers(0, 180, P + 1), rng.integers(150, 255, P + 1),
                        rng.integers(90, 230, P + 1)], 1).astype(np.uint8)
        palette = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0].astype(float)
    views, bgs = [], []
    for i, c in enumerate(cams):
        lab, _ = rend.render(T, i)
        h, w = lab.shape
        yy, xx = np.mgrid[0:h, 0:w]
        base = 125 + 35 * np.sin(xx / 17.0 + i) * np.cos(yy / 13.0)
        bg = np.stack([base + 8 * np.sin(yy / 9.0), base + 8 * np.cos(xx / 7.0), base + 6 * np.sin((xx + yy) / 11.0)], 2)
        tex = cv2.GaussianBlur(rng.normal(0, 1, (h, w, 3)).astype(np.float32), (0, 0), 2.0) * 20
        img = bg.copy()
        img[lab > 0] = (palette[lab] + tex)[lab > 0]
        views.append(np.clip(img + rng.normal(0, NOISE, img.shape), 0, 255).astype(np.uint8))
        bgs.append(np.clip(bg + rng.normal(0, NOISE, bg.shape), 0, 255).astype(np.uint8))
    return views, bgs


def masks_of(views, bgs):
    return [foreground_mask(v, Background(b.astype(np.float32))) for v, b in zip(views, bgs)]


def walking_pose(body, rng):
    """The walking preset with every joint angle drawn around it (sd 7 degrees)."""
    p = pose_from_spec(body, GuessSpec(preset="walking", heading_deg=25, at=(0.2, -0.1)))
    d = np.zeros(body.layout.n)
    d[3:] = rng.normal(0, 0.12, body.layout.n - 3)
    d[3:6] *= 0.3
    return apply_increment(body, p, d)


def perturbed(pose, rng, trans=0.15, deg=20.0):
    """Every joint rotated by ``deg`` about a random axis, the root moved by ``trans``."""
    R = pose.R_local.copy()
    for j in range(len(R)):
        ax = rng.normal(size=3)
        R[j] = R[j] @ exp_so3(ax / np.linalg.norm(ax) * np.deg2rad(deg))
    d = rng.normal(size=3)
    return Pose(R, pose.t_root + trans * d / np.linalg.norm(d))


@pytest.fixture(scope="module")
def cams():
    return ring_cameras()


# ---------------------------------------------------------------------------
# the math


def test_point_rows_match_the_point_jacobian(body, rng):
    pose = apply_increment(body, pose_from_spec(body, GuessSpec(preset="walking")), rng.normal(0, 0.3, body.layout.n))
    T = forward_kinematics(body, pose)
    part = rng.integers(0, len(body.parts), 20)
    p = T[part, :3, 3] + rng.normal(0, 0.1, (20, 3))
    g = rng.normal(size=(20, 3))
    rows = _Kinematics(body).rows(T, part, p, g)
    ref = np.stack([g[i] @ point_jacobian(body, T, part[i], p[i:i + 1])[0] for i in range(20)])
    np.testing.assert_allclose(rows, ref, atol=1e-12)


def test_scale_body_girth_scales_across_the_part_axes_only(body):
    b = scale_body(body, 1.0, {}, girth=1.2)
    for p0, p1 in zip(body.parts, b.parts):
        np.testing.assert_allclose(p1.vertices, p0.vertices * [1.2, 1.2, 1.0])
        np.testing.assert_array_equal(p1.joint, p0.joint)


def test_limb_segment_ratio_prior_pairs_each_limb(body, cams):
    """The ratio prior ties upper arm to forearm and thigh to shin (group b's parts are children of a's)."""
    from mvtrack.fitinit import _Fitter

    f = _Fitter(cams, body, [np.zeros((c.height, c.width), bool) for c in cams], None, rest_pose(body),
                FitOptions(fit_body=True))
    names = ["scale", *f.group_names, "girth"]
    pairs = {(names[int(np.flatnonzero(r > 0)[0])], names[int(np.flatnonzero(r < 0)[0])]) for r in f.ratio_D}
    assert pairs == {("upper_arm", "forearm"), ("thigh", "shin")}


def test_shape_rows_match_finite_differences(body, rng):
    pose = apply_increment(body, pose_from_spec(body, GuessSpec(preset="walking")), rng.normal(0, 0.3, body.layout.n))
    T = forward_kinematics(body, pose)
    groups = limb_groups(body)
    names = list(groups)
    assert names == ["upper_arm", "forearm", "thigh", "shin"]
    N = 15
    part = rng.integers(0, len(body.parts), N)
    p = T[part, :3, 3] + rng.normal(0, 0.1, (N, 3))
    g = rng.normal(size=(N, 3))
    S = _shape_rows(body, T, [groups[k] for k in names], part, p, g)
    p_part = np.einsum("nji,nj->ni", T[part, :3, :3], p - T[part, :3, 3])
    eps = 1e-6
    assert S.shape == (N, 2 + len(names))    # log scale, log lengths, log girth
    for k in range(2 + len(names)):
        f = np.zeros(2 + len(names))
        f[k] = eps
        lengths = {n: np.exp(f[1 + i]) for i, n in enumerate(names)}
        b2 = scale_body(body, np.exp(f[0]), lengths, girth=np.exp(f[-1]))
        T2 = forward_kinematics(b2, pose)
        zf = np.ones(len(body.parts))
        for n, v in lengths.items():
            zf[groups[n]] = v
        gf = np.full(N, np.exp(f[-1]))
        pp = p_part * np.stack([gf, gf, zf[part]], 1) * np.exp(f[0])
        p2 = np.einsum("nij,nj->ni", T2[part, :3, :3], pp) + T2[part, :3, 3]
        np.testing.assert_allclose(S[:, k], np.einsum("nd,nd->n", g, (p2 - p) / eps), atol=1e-5)


def test_joint_prior_gradient(body, rng):
    pose = apply_increment(body, pose_from_spec(body, GuessSpec()), rng.normal(0, 0.6, body.layout.n))
    c, g, H = joint_prior(body, pose)
    fd = np.array([(joint_prior(body, apply_increment(body, pose, e * 1e-6))[0] - c) / 1e-6
                   for e in np.eye(body.layout.n)])
    np.testing.assert_allclose(g, fd, atol=1e-4)
    assert np.all(np.linalg.eigvalsh(H) >= -1e-12)
    assert joint_prior(body, pose_from_spec(body, GuessSpec()))[0] == 0.0


def test_scale_body(body):
    big = scale_body(body, 1.1, {"forearm": 1.2})
    fr, ua = body.index["forearm_r"], body.index["upper_arm_r"]
    np.testing.assert_allclose(big.parts[ua].joint, body.parts[ua].joint * 1.1)
    np.testing.assert_allclose(big.parts[fr].joint, body.parts[fr].joint * 1.1)     # upper arm not stretched
    np.testing.assert_allclose(big.parts[fr].markers["hand_r"], np.array([0, 0, -0.38]) * 1.1 * 1.2)
    np.testing.assert_allclose(big.parts[0].joint, body.parts[0].joint)               # rest root kept
    z = big.parts[fr].vertices[:, 2]
    assert z.min() == pytest.approx(body.parts[fr].vertices[:, 2].min() * 1.32)
    with pytest.raises(ValueError, match="unknown limb groups"):
        scale_body(body, 1.0, {"tail": 1.1})


def test_default_torso(body):
    assert default_torso(body) == ("abdomen", "chest", "waist")


def test_downscaled_masks_match_downscaled_cameras(body, cams):
    """A mask halved twice lines up with the quarter-size camera's render."""
    pose = pose_from_spec(body, GuessSpec(preset="t-pose"))
    full = render_labels(body, cams, pose)
    small = render_labels(body, [level_camera(c, 2) for c in cams], pose)
    for f, s in zip(full, small):
        d = downscale_mask(f > 0, 2)
        assert d.shape == s.shape
        assert np.count_nonzero(d ^ (s > 0)) < 0.2 * np.count_nonzero(s > 0)


def test_locate_on_floor(body, cams, rng):
    pose = pose_from_spec(body, GuessSpec(at=(0.4, -0.3)))
    masks = [lab > 0 for lab in render_labels(body, cams, pose)]
    x, y = locate_on_floor(cams, masks)
    assert np.hypot(x - 0.4, y + 0.3) < 0.05


def test_colour_classes_link_completely():
    mean = np.array([[0, 0, 0], [20, 0, 0], [40, 0, 0], [200, 200, 200]], float)
    spread = np.full((4, 3), 10.0)
    count = np.array([100, 100, 100, 0])
    # 0-1 and 1-2 are alike, 0-2 are not: no chain through 1; part 3 has no model
    classes = colour_classes(mean, spread, count)
    assert sorted(map(len, classes)) == [1, 2] and sum(map(len, classes)) == 3


def test_part_colours_and_classification(body, cams, rng):
    pose = walking_pose(body, rng)
    views, bgs = render_views(body, cams, pose, rng)
    labels = render_labels(body, cams, pose)
    masks = [lab > 0 for lab in labels]
    colours = part_colours(views, labels, masks, len(body.parts))
    assert len(colours.classes) >= 6
    cls = classify_colours(views[0], masks[0], colours)
    assert (cls[~masks[0]] == -1).all()


# ---------------------------------------------------------------------------
# the fit


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_from_a_guess_15cm_and_20deg_off(body, cams, seed):
    """The issue's bound: from 15 cm / 20 degrees in every joint to < 15 mm mean joint error."""
    rng = np.random.default_rng(seed)
    truth = walking_pose(body, rng)
    views, bgs = render_views(body, cams, truth, rng)
    masks = masks_of(views, bgs)
    init = perturbed(truth, rng)
    T_true = forward_kinematics(body, truth)
    assert mean_joint_error(body, forward_kinematics(body, init), T_true) > 0.15
    t0 = time.perf_counter()
    res = fit_pose(cams, body, masks, init, views=views)
    seconds = time.perf_counter() - t0
    err = mean_joint_error(body, res.T_world_part, T_true)
    print(f"seed {seed}: mean joint error {1000 * err:.1f} mm, {seconds:.2f} s, IoU {np.round(res.iou_after, 3)}")
    assert err < MAX_MEAN_JOINT_ERROR
    assert np.all(res.iou_after > res.iou_before) and np.all(res.iou_after > 0.9)
    assert seconds < 60.0      # typically 1-3 s; a generous bound for loaded test machines


def test_restarts_keep_the_best_silhouette_match(body, cams):
    """restarts=2 runs the seeds 0 and 1 and keeps the fit with the higher mean IoU (the same pose as
    that seed's own fit); the fit-init command's default is FIT_INIT_RESTARTS; a fit without a
    search stage is deterministic and runs once."""
    from mvtrack.cli.fit_init import fit_init_cmd
    from mvtrack.fitinit import FIT_INIT_RESTARTS

    rng = np.random.default_rng(3)
    truth = walking_pose(body, rng)
    views, bgs = render_views(body, cams, truth, rng)
    masks = masks_of(views, bgs)
    init = perturbed(truth, rng)
    singles = [fit_pose(cams, body, masks, init, FitOptions(seed=k), views=views) for k in (0, 1)]
    both = fit_pose(cams, body, masks, init, FitOptions(restarts=2), views=views)
    means = [float(np.mean(r.iou_after)) for r in singles]
    print("mean IoU of seeds 0, 1:", means)
    best = singles[int(np.argmax(means))]
    assert float(np.mean(both.iou_after)) == max(means)
    np.testing.assert_allclose(both.T_world_part, best.T_world_part)
    assert next(p for p in fit_init_cmd.params if p.name == "restarts").default == FIT_INIT_RESTARTS
    with pytest.raises(ValueError, match="restarts must be at least 1, got 0"):
        fit_pose(cams, body, masks, init, FitOptions(restarts=0))


def test_fit_silhouettes_only(body, cams):
    """Without the colour classes (no views) the silhouettes alone still converge.

    Hands are their weak point: a forearm seen against the trunk in most views
    has no silhouette to follow (12 seeds: mean 14 mm, worst 34 mm).
    """
    errs = []
    for seed in (0, 1, 2):
        rng = np.random.default_rng(seed)
        truth = walking_pose(body, rng)
        views, bgs = render_views(body, cams, truth, rng)
        res = fit_pose(cams, body, masks_of(views, bgs), perturbed(truth, rng))
        errs.append(mean_joint_error(body, res.T_world_part, forward_kinematics(body, truth)))
    print(f"silhouettes only: {np.round(np.array(errs) * 1000, 1)} mm")
    assert np.mean(errs) < 0.02 and max(errs) < 0.035


def test_standing_preset_converges_on_the_first_walk_frame(body, cams):
    """The issue's second bound: the standing preset placed by floor position and heading only."""
    from mvtrack.motions import root_heading, walk

    truth = walk(body, 90, 30.0, np.random.default_rng(0))[0]
    rng = np.random.default_rng(7)
    views, bgs = render_views(body, cams, truth, rng)
    masks = masks_of(views, bgs)
    heading = float(np.degrees(root_heading(body, truth)))
    at = tuple(np.round(truth.t_root[:2], 1))       # as a user would give it
    init = pose_from_spec(body, GuessSpec(at=at, heading_deg=round(heading / 15) * 15, preset="standing"))
    res = fit_pose(cams, body, masks, init, views=views)
    T_true = forward_kinematics(body, truth)
    before = mean_joint_error(body, forward_kinematics(body, init), T_true)
    err = mean_joint_error(body, res.T_world_part, T_true)
    print(f"walk frame 0 from standing: {1000 * before:.0f} -> {1000 * err:.1f} mm")
    assert err < MAX_MEAN_JOINT_ERROR
    assert np.all(res.iou_after > 0.9)


def test_robust_to_a_part_hidden_in_one_view(body, cams):
    """A forearm missing from one view's images (an occluder the background model holds)."""
    rng = np.random.default_rng(1)
    truth = walking_pose(body, rng)
    views, bgs = render_views(body, cams, truth, rng)
    labels = render_labels(body, cams, truth)
    j = body.index["forearm_r"] + 1
    c = int(np.argmax([np.count_nonzero(lab == j) for lab in labels]))
    hide = labels[c] == j
    views[c] = views[c].copy()
    views[c][hide] = bgs[c][hide]
    masks = masks_of(views, bgs)
    res = fit_pose(cams, body, masks, perturbed(truth, rng), views=views)
    err = mean_joint_error(body, res.T_world_part, forward_kinematics(body, truth))
    print(f"forearm hidden in {cams[c].name}: {1000 * err:.1f} mm")
    assert err < MAX_MEAN_JOINT_ERROR


def test_body_scaling_recovers_size_limb_lengths_and_girth(body, cams):
    true_body = scale_body(body, 1.06, {"forearm": 1.1, "thigh": 0.95}, girth=1.12)
    rng = np.random.default_rng(0)
    truth = walking_pose(true_body, rng)
    views, bgs = render_views(true_body, cams, truth, rng)
    masks = masks_of(views, bgs)
    init = perturbed(truth, rng, 0.05, 5.0)
    T_true = forward_kinematics(true_body, truth)
    plain = fit_pose(cams, body, masks, init, views=views)
    fitted = fit_pose(cams, body, masks, init, FitOptions(fit_body=True), views=views)
    f = fitted.body_factors
    print("body factors", {k: round(v, 3) for k, v in f.items()})
    assert f["scale"] == pytest.approx(1.06, abs=0.02)
    assert f["forearm"] == pytest.approx(1.1, abs=0.04)
    assert f["thigh"] == pytest.approx(0.95, abs=0.03)
    assert f["girth"] == pytest.approx(1.12, abs=0.03)
    err_plain = mean_joint_error(plain.body, plain.T_world_part, T_true, true_body)
    err_fit = mean_joint_error(fitted.body, fitted.T_world_part, T_true, true_body)
    assert err_fit < 0.01 < err_plain


def test_refine_from_a_close_estimate(body, cams):
    """The tracker's key-frame re-fit: a few cm / degrees off, two levels, no search."""
    rng = np.random.default_rng(3)
    truth = walking_pose(body, rng)
    views, bgs = render_views(body, cams, truth, rng)
    res = fit_pose(cams, body, masks_of(views, bgs), perturbed(truth, rng, 0.03, 4.0), FitOptions.refine(),
                   views=views)
    assert {s.level for s in res.stages} == {0, 1}
    assert mean_joint_error(body, res.T_world_part, forward_kinematics(body, truth)) < 0.01


def test_edge_term(body, cams):
    """The optional edge term (occluding contours against image edges) runs and keeps a close fit."""
    rng = np.random.default_rng(6)
    truth = walking_pose(body, rng)
    views, bgs = render_views(body, cams, truth, rng)
    res = fit_pose(cams, body, masks_of(views, bgs), perturbed(truth, rng, 0.03, 4.0),
                   FitOptions.refine(edge_weight=0.5), views=views)
    assert mean_joint_error(body, res.T_world_part, forward_kinematics(body, truth)) < MAX_MEAN_JOINT_ERROR


def test_heading_search(body, cams):
    """No heading given: the searched start, after its coarse fit, faces the right way."""
    from mvtrack.motions import root_heading

    truth = pose_from_spec(body, GuessSpec(preset="walking", heading_deg=100, at=(0.3, 0.2)))
    masks = [lab > 0 for lab in render_labels(body, cams, truth)]
    _, pose = search_heading(cams, body, masks,
                             lambda d: pose_from_spec(body, GuessSpec(at=(0.3, 0.2), heading_deg=d)))
    h = np.degrees(root_heading(body, pose))
    assert abs((h - 100 + 180) % 360 - 180) < 30


def test_fit_input_errors(body, cams):
    from mvtrack.errors import TrackingError

    pose = pose_from_spec(body, GuessSpec())
    empty = [np.zeros((240, 320), bool)] * 4
    with pytest.raises(TrackingError, match="no foreground"):
        fit_pose(cams, body, empty, pose)
    with pytest.raises(ValueError, match="3 masks for 4 cameras"):
        fit_pose(cams, body, empty[:3], pose)
    distorted = [c.replace(dist=np.array([0.1, 0, 0, 0, 0])) for c in cams]
    masks = [lab > 0 for lab in render_labels(body, cams, pose)]
    with pytest.raises(ValueError, match="undistort"):
        fit_pose(distorted, body, masks, pose)
    far = Pose(pose.R_local, pose.t_root + np.array([0.0, 0.0, 50.0]))
    with pytest.raises(TrackingError, match="projects into no view"):
        fit_pose(cams, body, masks, far)


def test_overlay_image(body, cams):
    pose = pose_from_spec(body, GuessSpec())
    lab = render_labels(body, cams, pose)[0]
    view = np.full((240, 320, 3), 100, np.uint8)
    out = overlay_image(view, lab, lab > 0)
    assert out.shape == view.shape and out.dtype == np.uint8
    assert (out[lab == 0] == 100).all()
    assert not (out[lab > 0] == 100).all()


# ---------------------------------------------------------------------------
# the command


@pytest.fixture(scope="module")
def recording(tmp_path_factory, body):
    """A 6-frame quad recording of a walking pose, a background clip, truth and guess."""
    from mvtrack.posefile import PoseFrame, write_poses
    from mvtrack.rig import Layout, Rig, write_rig
    from mvtrack.video import VideoSink

    out = tmp_path_factory.mktemp("rec")
    cams = ring_cameras()
    rig = Rig(fps=30.0, layout=Layout("quad", tuple(c.name for c in cams)), cameras=tuple(cams))
    write_rig(rig, out / "rig.yaml")
    rng = np.random.default_rng(11)
    truth = walking_pose(body, rng)
    hsv = np.stack([rng.integers(0, 180, 13), rng.integers(150, 255, 13), rng.integers(90, 230, 13)], 1)
    palette = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2BGR)[0].astype(float)
    with VideoSink(rig, str(out / "video.avi")) as sink:
        for k in range(6):
            sink.write(render_views(body, cams, truth, np.random.default_rng(100 + k), palette)[0])
    with VideoSink(rig, str(out / "background.avi")) as sink:
        for k in range(3):
            sink.write(render_views(body, cams, truth, np.random.default_rng(200 + k))[1])
    write_poses([PoseFrame.from_T(0, 0.0, "ok", body, forward_kinematics(body, truth))], out / "truth.jsonl")
    (out / "guess.yaml").write_text(f"at: [{truth.t_root[0]:.2f}, {truth.t_root[1]:.2f}]\nheading: 30\n"
                                    "preset: walking\n")
    return out, truth


def run_cli(args):
    from mvtrack.cli import main

    return CliRunner().invoke(main, ["-q"] + [str(a) for a in args], catch_exceptions=False)


def test_cli_fit_init(recording, body, tmp_path):
    from mvtrack.posefile import read_single_pose

    rec, truth = recording
    out = tmp_path / "init.jsonl"
    r = run_cli(["fit-init", rec / "rig.yaml", rec / "video.avi", "--body", "configs/body_default.yaml",
                 "--guess", rec / "guess.yaml", "--background", rec / "background.avi",
                 "--overlays", tmp_path / "ov", "-o", out])
    assert r.exit_code == 0, r.output
    lines = r.output.strip().splitlines()
    assert lines[0].split() == ["view", "IoU", "before", "IoU", "after"]
    assert [ln.split()[0] for ln in lines[1:]] == ["cam1", "cam2", "cam3", "cam4", "mean"]
    before, after = map(float, lines[-1].split()[1:])
    assert after > 0.9 and after > before
    pf = read_single_pose(out)
    assert pf.frame == 0 and pf.status == "ok"
    assert pf.extra["fit_init"]["mean_iou_after"] == pytest.approx(after, abs=1e-3)
    err = mean_joint_error(body, pf.T_array(body), forward_kinematics(body, truth))
    assert err < MAX_MEAN_JOINT_ERROR
    for cam in ("cam1", "cam4"):
        for tag in ("before", "after"):
            img = cv2.imread(str(tmp_path / "ov" / f"{cam}_{tag}.png"))
            assert img is not None and img.shape == (240, 320, 3)


def test_cli_json_fit_body_and_at_heading(recording, body, tmp_path):
    rec, truth = recording
    out = tmp_path / "init.jsonl"
    r = run_cli(["fit-init", rec / "rig.yaml", rec / "video.avi", "--body", "configs/body_default.yaml",
                 "--at", f"{truth.t_root[0]:.2f},{truth.t_root[1]:.2f}", "--heading", "30", "--preset", "walking",
                 "--background", rec / "background.avi", "--fit-body", tmp_path / "fitted.yaml", "--json",
                 "-o", out])
    assert r.exit_code == 0, r.output
    report = json.loads(r.output)
    assert set(report["views"]) == {"cam1", "cam2", "cam3", "cam4"}
    # no cast shadow in this scene: every view keeps the default shadow bound
    assert {v["shadow_bound"] for v in report["views"].values()} == {SilhouetteOptions().shadow_min_brightness}
    assert report["body_factors"]["scale"] == pytest.approx(1.0, abs=0.03)
    fitted = load_body(tmp_path / "fitted.yaml")
    assert fitted.names == body.names


def test_cli_pose_file_guess_and_background_image(recording, body, tmp_path):
    """A pose-file guess (moved by --at), a quad background image, silhouettes only, -o -."""
    from mvtrack.posefile import PoseFrame, parse_pose_line, write_poses
    from mvtrack.rig import load_rig
    from mvtrack.video import open_video

    rec, truth = recording
    rig = load_rig(rec / "rig.yaml")
    bg = next(iter(open_video(rig, str(rec / "background.avi"))))
    quad = np.zeros((480, 640, 3), np.uint8)
    for k, name in enumerate(rig.layout.tiles):
        r, c = divmod(k, 2)
        quad[r * 240:(r + 1) * 240, c * 320:(c + 1) * 320] = bg[rig.names.index(name)]
    cv2.imwrite(str(tmp_path / "bg.png"), quad)
    guess = perturbed(truth, np.random.default_rng(4), 0.0, 10.0)
    write_poses([PoseFrame.from_T(0, 0.0, "ok", body, forward_kinematics(body, guess))], tmp_path / "g.jsonl")
    r = run_cli(["fit-init", rec / "rig.yaml", rec / "video.avi", "--body", "configs/body_default.yaml",
                 "--guess", tmp_path / "g.jsonl", "--at", f"{truth.t_root[0] + 0.1},{truth.t_root[1]}",
                 "--background", tmp_path / "bg.png", "--no-colours", "-o", "-"])
    assert r.exit_code == 0, r.output
    line = [ln for ln in r.output.splitlines() if ln.startswith("{")][0]
    pf = parse_pose_line(line)
    assert mean_joint_error(body, pf.T_array(body), forward_kinematics(body, truth)) < 0.03


def test_cli_errors(recording, tmp_path):
    rec, _ = recording
    base = ["fit-init", rec / "rig.yaml", rec / "video.avi", "--body", "configs/body_default.yaml",
            "-o", tmp_path / "x.jsonl"]
    r = run_cli(base + ["--at", "1;2"])
    assert r.exit_code == 3 and "--at: expected x,y" in r.output and len(r.output.strip().splitlines()) == 1
    r = run_cli(base + ["--guess", tmp_path / "missing.yaml"])
    assert r.exit_code == 3 and "missing.yaml" in r.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("preset: sitting\n")
    r = run_cli(base + ["--guess", bad])
    assert r.exit_code == 3 and "bad.yaml: preset: expected one of" in r.output
    r = run_cli(base + ["--frame", "99"])
    assert r.exit_code == 4
    assert not (tmp_path / "x.jsonl").exists()


def test_cli_a_still_subject_without_a_clip_says_what_to_give(recording, tmp_path):
    """A video whose subject never moves: its temporal median is the subject, no view has foreground;
    the error says why and what to give."""
    from mvtrack.rig import load_rig
    from mvtrack.video import VideoSink, open_video

    rec, _ = recording
    rig = load_rig(rec / "rig.yaml")
    first = next(iter(open_video(rig, str(rec / "video.avi"))))
    sink = VideoSink(rig, str(tmp_path / "still.avi"), codec="ffv1")
    for _ in range(5):
        sink.write(first)
    sink.close()
    r = run_cli(["fit-init", rec / "rig.yaml", tmp_path / "still.avi", "--body", "configs/body_default.yaml",
                 "--guess", rec / "guess.yaml", "-o", tmp_path / "x.jsonl"])
    assert r.exit_code == 6
    assert r.output.strip().splitlines()[-1] == (
        "mvtrack fit-init: error: frame 0: no foreground in any view against the video's temporal median, which "
        "holds a subject that barely moves: give --background with a clip of the empty scene")
    assert not (tmp_path / "x.jsonl").exists()


def test_cli_on_the_shipped_sample(body, tmp_path):
    """make demo's step: the pitch sample from its rough guess (standing, position and heading)."""
    from mvtrack.posefile import read_single_pose

    sample = "data_samples"
    out = tmp_path / "init.jsonl"
    r = run_cli(["fit-init", f"{sample}/rig.yaml", f"{sample}/video.avi", "--body", "configs/body_default.yaml",
                 "--guess", f"{sample}/guess.yaml", "--background", f"{sample}/background.avi", "--json",
                 "-o", out])
    assert r.exit_code == 0, r.output
    report = json.loads(r.output)
    truth = read_single_pose(f"{sample}/truth.jsonl").T_array(body)
    err = mean_joint_error(body, read_single_pose(out).T_array(body), truth)
    print(f"shipped sample: {1000 * err:.1f} mm, IoU {report['mean_iou_before']} -> {report['mean_iou_after']}, "
          f"{report['seconds']} s")
    assert err < MAX_MEAN_JOINT_ERROR


def test_group_medians_equal_numpy_median_per_group():
    """_group_weights' one-pass group medians equal np.median of each group exactly (re-fits must not
    change with the speed-up)."""
    from types import SimpleNamespace

    from mvtrack import fitresiduals as F

    rng = np.random.default_rng(7)
    lowered = 0
    for trial in range(60):
        n_views, n_parts = 4, 12
        n = int(rng.integers(1, 2500))
        group = rng.integers(0, n_views * n_parts, n)
        if trial % 3 == 0:   # a few crowded groups, many empty
            group = rng.choice(rng.integers(0, n_views * n_parts, 5), n)
        r = rng.standard_normal(n) * rng.choice([0.1, 1.0, 10.0], n)
        if trial % 4 == 0:
            r = np.round(r, 1)   # ties
        if trial % 2 == 0:
            r = np.where(group // n_parts == 1, 20.0 * r, r)   # view 2 far off: its groups down-weighted
        terms = SimpleNamespace(r=r, group=group)
        a = np.abs(r)
        med = np.full(n_views * n_parts, np.nan)
        for g in range(n_views * n_parts):
            if np.count_nonzero(group == g) >= F.GROUP_MIN_COUNT:
                med[g] = np.median(a[group == g])
        med = med.reshape(n_views, n_parts)
        G = np.ones(n_views * n_parts)
        for j in range(n_parts):
            col = med[:, j]
            ok = np.isfinite(col)
            if ok.sum() < 3:
                continue
            ref = max(float(np.median(col[ok])), 1.5)
            for c in np.flatnonzero(ok):
                if col[c] > F.GROUP_OUTLIER_RATIO * ref:
                    G[c * n_parts + j] = (F.GROUP_OUTLIER_RATIO * ref / col[c]) ** 2
        assert np.array_equal(F._group_weights(terms, n_views, n_parts, 1.5), G), trial
        lowered += bool(np.any(G < 1))
    assert lowered >= 10



def test_cli_fit_init_warns_of_a_body_that_does_not_match(recording, tmp_path):
    """Fitting the 1.60 m body to the default body's recording: the fit ends well below what a
    matching body reaches, and fit-init says so (with the remedy); a matching body says nothing."""
    rec, _ = recording
    args = ["fit-init", rec / "rig.yaml", rec / "video.avi", "--guess", rec / "guess.yaml",
            "--background", rec / "background.avi", "-o", tmp_path / "init.jsonl", "--restarts", "1"]
    small = run_cli(args + ["--body", "configs/body_small.yaml"])
    assert small.exit_code == 0, small.output
    text = small.output + (small.stderr if small.stderr_bytes is not None else "")
    assert "the body may not match the subject's size (--fit-body BODY_OUT.yaml fits it" in text
    same = run_cli(args + ["--body", "configs/body_default.yaml"])
    assert "may not match" not in same.output + (same.stderr if same.stderr_bytes is not None else "")


def test_a_model_far_from_the_subject_s_size_is_resized_at_the_coarse_level(body, cams):
    """A subject 10 % smaller and thinner than the model: the coarse level ends below BODY_EARLY_IOU,
    so the body stage runs there already, and the fit recovers the size; a subject of the model's
    own size gets no coarse body stage."""
    import mvtrack.fitinit as fi

    true_body = scale_body(body, 0.9, {}, girth=0.9)
    rng = np.random.default_rng(4)
    truth = walking_pose(true_body, rng)
    views, bgs = render_views(true_body, cams, truth, rng)
    res = fit_pose(cams, body, masks_of(views, bgs), perturbed(truth, rng, 0.05, 5.0), FitOptions(fit_body=True),
                   views=views)
    coarse = max(FitOptions().levels)
    assert any(s.level == coarse and s.stage == "body" for s in res.stages)
    assert res.body_factors["scale"] == pytest.approx(0.9, abs=0.03)
    assert res.body_factors["girth"] == pytest.approx(0.9, abs=0.04)
    T_true = forward_kinematics(true_body, truth)
    assert mean_joint_error(res.body, res.T_world_part, T_true, true_body) < 0.015
    truth2 = walking_pose(body, np.random.default_rng(0))
    v2, b2 = render_views(body, cams, truth2, np.random.default_rng(0))
    res2 = fit_pose(cams, body, masks_of(v2, b2), perturbed(truth2, np.random.default_rng(1), 0.05, 5.0),
                    FitOptions(fit_body=True), views=v2)
    assert not any(s.level == coarse and s.stage == "body" for s in res2.stages)
    assert fi.BODY_EARLY_IOU > 0


def _arm_turned(body, pose, angle: float):
    """``pose`` with the right upper arm turned by ``angle`` (rad) about its local x axis."""
    R = pose.R_local.copy()
    j = body.names.index("upper_arm_r")
    R[j] = R[j] @ exp_so3(np.array([angle, 0.0, 0.0]))
    return Pose(R, pose.t_root.copy())


def test_the_views_see_the_surface_most_consistently_at_the_true_pose(body, cams, rng):
    """photo_inconsistency (the limb search's photo term): a limb placed wrongly pairs its pixels with
    the trunk's or the background's colours in the other views; not monotonic in the angle (an arm
    turned far pairs other pixels), but every wrong arm is clearly less consistent than the truth."""
    from mvtrack.fitinit import photo_inconsistency

    pose = walking_pose(body, rng)
    views, _ = render_views(body, cams, pose, rng)
    rend = Renderer(body, cams, backend="numba")
    images = [v.astype(np.float32) for v in views]
    at = {a: photo_inconsistency(cams, images, rend.render_all(forward_kinematics(body, _arm_turned(body, pose, a))))
          for a in (0.0, 0.15, 0.3, 0.6, -0.3)}
    assert all(n > 1000 for _, n in at.values())           # pairs of views that see the same surface point
    wrong = min(v for a, (v, _) in at.items() if a != 0.0)
    assert 0.0 < at[0.0][0] < wrong - 0.01 and wrong <= 1.0, at


def test_cli_fit_init_measures_a_hard_shadow(body, tmp_path):
    """A cast shadow at 0.40 of the floor's brightness beside the feet in every view (darker than the
    masks' shadow bound, so foreground against the clip): fit-init measures each view's bound at its fitted
    pose (the shadow's brightness less SHADOW_BOUND_MARGIN), fits again with it and reports it."""
    from mvtrack.foreground import SHADOW_BOUND_MARGIN
    from mvtrack.posefile import read_single_pose
    from mvtrack.rig import Layout, Rig, write_rig
    from mvtrack.video import VideoSink

    cams = ring_cameras()
    rig = Rig(fps=30.0, layout=Layout("quad", tuple(c.name for c in cams)), cameras=tuple(cams))
    write_rig(rig, tmp_path / "rig.yaml")
    rng = np.random.default_rng(12)
    truth = walking_pose(body, rng)
    views, _ = render_views(body, cams, truth, np.random.default_rng(100))
    rend = Renderer(body, cams, backend="numba")
    T = forward_kinematics(body, truth)
    ratio = 0.40
    for i, v in enumerate(views):
        ys, xs = np.nonzero(rend.render(T, i)[0])
        y0, x0 = min(ys.max() - 10, v.shape[0] - 20), min(xs.max() + 8, v.shape[1] - 45)
        v[y0:y0 + 16, x0:x0 + 40] = np.rint(v[y0:y0 + 16, x0:x0 + 40] * ratio).astype(np.uint8)
    with VideoSink(rig, str(tmp_path / "video.avi")) as sink:
        sink.write(views)
    with VideoSink(rig, str(tmp_path / "background.avi")) as sink:
        for k in range(3):
            sink.write(render_views(body, cams, truth, np.random.default_rng(200 + k))[1])
    (tmp_path / "guess.yaml").write_text(f"at: [{truth.t_root[0]:.2f}, {truth.t_root[1]:.2f}]\nheading: 30\n"
                                         "preset: walking\n")
    out = tmp_path / "init.jsonl"
    r = run_cli(["fit-init", tmp_path / "rig.yaml", tmp_path / "video.avi", "--body", "configs/body_default.yaml",
                 "--guess", tmp_path / "guess.yaml", "--background", tmp_path / "background.avi", "--json",
                 "-o", out])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    bounds = [rep["views"][c.name]["shadow_bound"] for c in cams]
    np.testing.assert_allclose(bounds, ratio - SHADOW_BOUND_MARGIN, atol=0.03)

    err = mean_joint_error(body, read_single_pose(out).T_array(body), T)
    assert err < MAX_MEAN_JOINT_ERROR, err


def test_fill_held_views_fills_only_a_view_whose_median_holds_the_subject():
    """A view whose mask has a fraction of the model's area near it is held: its mask becomes the mask
    or the model; a view whose foreground is the subject's (here 6 px off the model) is kept as it is."""
    from mvtrack.fitinit import HELD_MAX_FOREGROUND, fill_held_views

    H, W = 240, 320
    lab = np.zeros((H, W), np.uint8)
    lab[60:200, 140:180] = 3                          # the model at the start pose: 5600 px
    held = np.zeros((H, W), bool)
    held[60:100, 140:180] = True                      # 1600 px of it foreground (a part that moved on)
    held[100:120, 180:230] = True                     # ... and an arm beside it
    shifted = np.zeros((H, W), bool)
    shifted[66:206, 144:184] = True                   # the whole subject, a few pixels off
    out, flags = fill_held_views([lab, lab, np.zeros_like(lab)], [held, shifted, held])
    assert flags == [True, False, False]
    assert np.array_equal(out[0], held | (lab > 0))
    assert out[1] is shifted and out[2] is held
    # the threshold: just under it is held, just over it is not
    n = np.count_nonzero(lab)
    for frac, expect in ((HELD_MAX_FOREGROUND - 0.02, True), (HELD_MAX_FOREGROUND + 0.02, False)):
        m = np.zeros((H, W), bool)
        m.reshape(-1)[np.flatnonzero(lab.reshape(-1))[: int(frac * n)]] = True
        assert fill_held_views([lab], [m])[1] == [expect], frac


def test_cli_fit_init_without_a_clip_keeps_the_guess_where_the_median_holds_the_subject(body, tmp_path,
                                                                                     monkeypatch):
    """A subject that stays in place and moves only its right arm: without --background the temporal
    median holds the subject, and from the true pose as the guess the fit stays near it (every view
    reported held); without filling the held views (HELD_MAX_FOREGROUND 0) the fit follows the median's
    partial silhouettes away from the truth."""
    from mvtrack import fitinit
    from mvtrack.posefile import PoseFrame, read_single_pose, write_poses
    from mvtrack.rig import Layout, Rig, write_rig
    from mvtrack.video import VideoSink

    cams = ring_cameras()
    rig = Rig(fps=30.0, layout=Layout("quad", tuple(c.name for c in cams)), cameras=tuple(cams))
    write_rig(rig, tmp_path / "rig.yaml")
    truth = walking_pose(body, np.random.default_rng(13))
    j = list(body.names).index("upper_arm_r")
    with VideoSink(rig, str(tmp_path / "video.avi")) as sink:
        for k in range(9):
            R = truth.R_local.copy()
            R[j] = R[j] @ exp_so3(np.array([np.radians(15.0 * k), 0.0, 0.0]))
            sink.write(render_views(body, cams, Pose(R, truth.t_root), np.random.default_rng(100))[0])
    T = forward_kinematics(body, truth)
    write_poses([PoseFrame.from_T(0, 0.0, "ok", body, T)], tmp_path / "guess.jsonl")
    args = ["fit-init", tmp_path / "rig.yaml", tmp_path / "video.avi", "--body", "configs/body_default.yaml",
            "--guess", tmp_path / "guess.jsonl", "--json", "-o"]
    r = run_cli(args + [tmp_path / "a.jsonl"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert all(v["held"] for v in rep["views"].values()), rep["views"]
    warned = [ln for ln in r.stderr.splitlines() if "temporal median holds the subject" in ln]
    assert len(warned) == 1 and warned[0].startswith("mvtrack: cam1, cam2, cam3, cam4: ") \
        and "so can a guess" not in warned[0], warned
    err = mean_joint_error(body, read_single_pose(tmp_path / "a.jsonl").T_array(body), T)
    assert err < MAX_MEAN_JOINT_ERROR, err
    monkeypatch.setattr(fitinit, "HELD_MAX_FOREGROUND", 0.0)
    r = run_cli(args + [tmp_path / "b.jsonl"])
    assert r.exit_code == 0, r.output
    assert not any(v["held"] for v in json.loads(r.stdout)["views"].values())
    err_unfilled = mean_joint_error(body, read_single_pose(tmp_path / "b.jsonl").T_array(body), T)
    assert err_unfilled > 3 * err and err_unfilled > MAX_MEAN_JOINT_ERROR, (err, err_unfilled)
    # without a guess the start pose comes from the held silhouettes themselves: the warning asks for one
    monkeypatch.undo()
    r = run_cli(args[:5] + ["-o", tmp_path / "c.jsonl"])
    assert r.exit_code == 0, r.output
    assert "so can a guess (--guess POSE.jsonl, or --at and --heading)" in r.stderr, r.stderr
