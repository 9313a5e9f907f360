"""Background holes and first-frame backgrounds of the key-frame checks
(mvtrack.keyframes.KeyFrames.find_holes).

A temporal-median background of a subject that never leaves its place holds the
subject itself: those pixels say 'background' while the model covers them. Such a
view gets the first frame outside the subject as its background (a static
background is exact there) and the subject's place as a hole the checks ignore.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ring_cameras

from mvtrack.keyframes import FIRST_FRAME_MAX_COVERAGE, KeyFrames
from mvtrack.kinematics import Pose, forward_kinematics, rest_pose
from mvtrack.silhouette import Background
from mvtrack.tracker import Tracker, TrackOptions

SIZE = (320, 240)


def _paint(renders, room):
    """Views of the subject (a colour per part) in front of the room."""
    views = []
    for (labels, _), bg in zip(renders, room):
        v = bg.copy()
        v[labels > 0] = (30 + 15 * labels[labels > 0, None]).astype(np.uint8)
        views.append(v)
    return views


def _raised_arm(body, pose, deg=100.0):
    R = pose.R_local.copy()
    j = list(body.names).index("upper_arm_r")
    a = np.deg2rad(deg)
    R[j] = R[j] @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return Pose(R, pose.t_root.copy())


def _base(body, rng):
    """4 ring cameras, the rest pose, its renders, random rooms and the painted views."""
    cams = ring_cameras(size=SIZE, f=300.0)
    pose = rest_pose(body)
    T = forward_kinematics(body, pose)
    renders = Tracker(body, cams, TrackOptions(refit=False)).renderer.render_all(T)
    room = [rng.integers(0, 255, (SIZE[1], SIZE[0], 3)).astype(np.uint8) for _ in cams]
    return cams, pose, T, renders, room, _paint(renders, room)


def _scene(body, rng, subject_in_background: bool, fill_holes: bool = False):
    cams, pose, T, renders, room, views = _base(body, rng)
    bgs = [Background((v if subject_in_background else r).astype(np.float32), np.full(r.shape[:2], 2, np.float32))
           for v, r in zip(views, room)]
    tr = Tracker(body, cams, TrackOptions(fill_holes=fill_holes), backgrounds=bgs)
    kf = KeyFrames(tr, 30.0)
    return tr, kf, T, pose, views, room, renders


def test_a_background_holding_the_subject_becomes_the_first_frame(body, rng):
    tr, kf, T, pose, views, room, renders = _scene(body, rng, subject_in_background=True)
    before = [d.mask for d in tr.anchors.prepare(views)]
    # the mask says background on the whole subject
    assert all(np.count_nonzero(m & (lab > 0)) < 0.05 * np.count_nonzero(lab > 0) for m, (lab, _) in zip(before, renders))
    old = list(tr.anchors.foreground)
    kf.find_holes(views, T)
    assert all(a is not b for a, b in zip(old, tr.anchors.foreground))   # every view replaced
    assert kf.holes is not None and tr.anchors.holes is kf.holes
    for h, (labels, _) in zip(kf.holes, renders):
        model = labels > 0
        assert np.count_nonzero(h & model) == np.count_nonzero(model)   # the subject's place is a hole
        assert np.count_nonzero(h) < 2.5 * np.count_nonzero(model)     # ... grown by a few pixels only
    data = tr.anchors.prepare(views)
    masks = [d.mask for d in data]
    assert np.all(kf.ious(pose, masks) > 0.99)
    # the first-frame check now keeps every view
    tr.anchors.frames[0] = data
    kf._validate(pose)
    assert kf.bad_views == set() and kf.holes is not None
    # outside the holes the masks are untouched by the filling
    for m, f, h in zip(masks, kf._filled(masks, renders), kf.holes):
        assert np.array_equal(m[~h], f[~h])


def test_the_first_frame_background_sees_a_limb_leave_the_subjects_place(body, rng):
    """After the replacement a raised arm outside the first frame's place is foreground: the pose
    with the arm raised fits the next frame better than the rest pose."""
    tr, kf, T, pose, views, room, renders = _scene(body, rng, subject_in_background=True)
    kf.find_holes(views, T)
    moved = _raised_arm(body, pose)
    views1 = _paint(tr.renderer.render_all(forward_kinematics(body, moved)), room)
    masks1 = [d.mask for d in tr.anchors.prepare(views1)]
    iou_moved, iou_rest = np.nanmean(kf.ious(moved, masks1)), np.nanmean(kf.ious(pose, masks1))
    # (the arm is a small part of the silhouettes: compared as what each pose leaves unexplained)
    assert iou_moved > 0.95 and 1.0 - iou_rest > 10.0 * (1.0 - iou_moved), (iou_moved, iou_rest)


def test_no_holes_with_a_clean_background(body, rng):
    tr, kf, T, pose, views, room, renders = _scene(body, rng, subject_in_background=False)
    old = list(tr.anchors.foreground)
    kf.find_holes(views, T)
    assert kf.holes is None
    assert all(a is b for a, b in zip(old, tr.anchors.foreground))
    iou = kf.ious(pose, [d.mask for d in tr.anchors.prepare(views)])
    assert np.all(iou > 0.9), iou   # (the mask cleaning at 160x120 costs a few percent)
    assert 0.5 <= FIRST_FRAME_MAX_COVERAGE < 0.9


def test_a_background_holding_a_part_is_a_partial_hole(body, rng):
    """A median that holds the chest only (a subject that moved all but its trunk): the view keeps its
    median and the chest becomes a hole; the rest of the subject does not."""
    from mvtrack.keyframes import HOLE_MIN_FRAC

    cams, pose, T, renders, room, views = _base(body, rng)
    chest = [lab == body.index["chest"] + 1 for lab, _ in renders]
    bgs = []
    for v, r, c in zip(views, room, chest):
        m = r.astype(np.float32)
        m[c] = v[c]
        bgs.append(Background(m, np.full(r.shape[:2], 2, np.float32)))
    tr = Tracker(body, cams, TrackOptions(), backgrounds=bgs)
    kf = KeyFrames(tr, 30.0)
    old = list(tr.anchors.foreground)
    kf.find_holes(views, T)
    assert all(a is b for a, b in zip(old, tr.anchors.foreground))   # medians kept
    assert kf.holes is not None
    checked = 0
    for h, c, (lab, _) in zip(kf.holes, chest, renders):
        rest = (lab > 0) & ~c
        if np.count_nonzero(c) >= 3 * HOLE_MIN_FRAC * np.count_nonzero(lab > 0):   # front and back (side: too thin)
            checked += 1
            assert h is not None and np.count_nonzero(h & c) >= 0.8 * np.count_nonzero(c)
            assert np.count_nonzero(h & rest) < 0.3 * np.count_nonzero(rest)
    assert checked >= 2


def test_an_initial_pose_off_by_centimetres_makes_no_hole(body, rng):
    """fit-init's pose is never exact: where the model overhangs the subject the background model is
    right, and no pixel of the overhang may become a hole (it would freeze the error in place)."""
    cams, pose, T, renders, room, views = _base(body, rng)
    bgs = [Background(r.astype(np.float32), np.full(r.shape[:2], 2, np.float32)) for r in room]
    tr = Tracker(body, cams, TrackOptions(), backgrounds=bgs)
    kf = KeyFrames(tr, 30.0)
    off = Pose(pose.R_local.copy(), pose.t_root + np.array([0.04, -0.03, 0.0]))
    T_off = forward_kinematics(body, off)
    model = [lab > 0 for lab, _ in tr.renderer.render_all(T_off)]
    masks = [d.mask for d in tr.anchors.prepare(views)]
    overhang = [np.count_nonzero(m & ~f) / np.count_nonzero(m) for m, f in zip(model, masks)]
    assert max(overhang) > 0.1, overhang   # the model is visibly off the subject
    kf.find_holes(views, T_off)
    assert kf.holes is None


@pytest.mark.parametrize("lossy", [True, False])
def test_a_first_frame_background_of_lossy_colour_video_ignores_smaller_differences(body, rng, lossy):
    """One compressed frame as the background: its artefacts and the next frames' add up, so on lossy
    colour video the replaced views need FIRST_FRAME_LOSSY_MIN_DIFF grey levels (lossless: the usual)."""
    from mvtrack import keyframes as K
    from mvtrack.silhouette import SilhouetteOptions

    cams, pose, T, renders, room, views = _base(body, rng)
    bgs = [Background(v.astype(np.float32), np.full(v.shape[:2], 2, np.float32)) for v in views]
    tr = Tracker(body, cams, TrackOptions(lossy_video=lossy), backgrounds=bgs)
    kf = KeyFrames(tr, 30.0)
    kf.find_holes(views, T)
    want = K.FIRST_FRAME_LOSSY_MIN_DIFF if lossy else SilhouetteOptions().min_difference
    assert [f.options.min_difference for f in tr.anchors.foreground] == [want] * len(cams)
    # a patch 16 grey levels brighter (along each pixel's colour) away from the subject: foreground
    # only on lossless video
    fracs = []
    for f, v, (lab, _) in zip(tr.anchors.foreground, views, renders):
        patch = np.zeros(lab.shape, bool)
        patch[10:50, 10:50] = True
        assert not np.any(lab[patch])
        w = v.copy()
        c = v[patch].astype(np.float64)
        norm = np.linalg.norm(c, axis=1, keepdims=True)
        ok = (norm[:, 0] > 40) & (c.max(axis=1) * (1 + 16 / np.maximum(norm[:, 0], 1)) < 254)
        c = np.where(ok[:, None], c * (1 + 16 / np.maximum(norm, 1)), c)
        w[patch] = np.round(c).astype(np.uint8)
        sel = np.zeros(lab.shape, bool)
        sel[patch] = ok
        fracs.append(f.raw(w).astype(bool)[sel].mean())
    frac = float(np.mean(fracs))
    assert (frac < 0.05) if lossy else (frac > 0.5), frac


def test_a_first_frame_background_lifts_the_shadows_it_holds_over_the_median(rng):
    """lit_first_frame: where the first frame is a shadow over the temporal median (darker, down to the
    shadow brightness, with the median's chromaticity) the background is the median's; a darker
    object of another colour, a darkening past the shadow bound or below the threshold, and the
    subject's hole keep the first frame, and so do scattered pixels and thin lines of such a darkening
    (a lossy codec's, FIRST_FRAME_LIT_OPEN_PX)."""
    from mvtrack.foreground import ForegroundModel
    from mvtrack.keyframes import lit_first_frame
    from mvtrack.silhouette import SilhouetteOptions

    H, W = 60, 80
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    med = np.stack([100 + 30 * np.sin(uu / 5.0), 120 + 20 * np.cos(vv / 4.0), 90 + 0 * uu], 2).astype(np.float32)
    fg = ForegroundModel(Background(med, np.full((H, W), 2.0, np.float32)), SilhouetteOptions())
    first = med.copy()
    boxes = {"shadow": (slice(5, 15), slice(5, 25)), "other": (slice(20, 30), slice(5, 25)),
             "black": (slice(35, 45), slice(5, 25)), "faint": (slice(50, 58), slice(5, 25)),
             "hole": (slice(5, 25), slice(50, 70))}
    first[boxes["shadow"]] *= 0.65
    first[boxes["other"]] = (20, 140, 40)
    first[boxes["black"]] *= 0.4                     # darker than a shadow (0.55)
    first[boxes["faint"]] *= 0.97                    # 3 %: below the threshold (12 levels)
    first[boxes["hole"]] *= 0.65
    speckle = np.zeros((H, W), bool)                 # lone pixels and a two-pixel line, as a codec leaves
    speckle[rng.integers(0, 18, 12) * 2 + 20, rng.integers(0, 6, 12) * 3 + 30] = True
    speckle[2:4, 30:75] = True
    first[speckle] *= 0.65
    hole = np.zeros((H, W), bool)
    hole[boxes["hole"]] = True
    out, n = lit_first_frame(first, fg, hole)
    np.testing.assert_array_equal(out[boxes["shadow"]], med[boxes["shadow"]])
    for k in ("other", "black", "faint", "hole"):
        np.testing.assert_array_equal(out[boxes[k]], first[boxes[k]])
    np.testing.assert_array_equal(out[speckle], first[speckle])
    assert n == 10 * 20
    rest = np.ones((H, W), bool)
    for b in boxes.values():
        rest[b] = False
    rest[speckle] = False
    np.testing.assert_array_equal(out[rest], first[rest])
    same, n0 = lit_first_frame(med.copy(), fg, hole)
    assert n0 == 0 and np.array_equal(same, med)


def test_a_first_frame_background_holding_a_shadow_is_a_warning(body, rng, caplog):
    """A view whose first frame becomes its background and holds a shadow over the temporal median
    (a patch darkened to 0.65 with the same colour, outside the subject) is named in a warning that
    points to a background clip; the tracker's background is the first frame as recorded
    (FIRST_FRAME_LIT off); the same scene without the patch warns of nothing."""
    import logging

    from mvtrack import keyframes

    assert not keyframes.FIRST_FRAME_LIT
    for shadowed in (False, True):
        tr, kf, T, pose, views, room, renders = _scene(body, rng, subject_in_background=True)
        first = [v.copy() for v in views]
        if shadowed:
            first[1][200:230, 20:80] = (first[1][200:230, 20:80] * 0.65).astype(np.uint8)
        assert not np.any(renders[1][0][200:230, 20:80] > 0)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="mvtrack.keyframes"):
            kf.find_holes(first, T)
        warned = [r.getMessage() for r in caplog.records if "shadow" in r.getMessage()]
        if not shadowed:
            assert warned == []
            continue
        assert len(warned) == 1 and warned[0].startswith(f"track: {tr.cameras[1].name}: the first frame"), warned
        assert "--background" in warned[0]
        np.testing.assert_array_equal(tr.anchors.foreground[1].mean[200:230, 20:80],
                                      first[1][200:230, 20:80].astype(np.float32))


@pytest.mark.parametrize("ratio", [0.40, 0.65])
def test_a_hard_shadow_at_the_first_frame_lowers_that_views_shadow_bound(body, rng, ratio, caplog):
    """A patch of the first frame outside the subject darkened to ``ratio`` with the background's colour
    (a lamp's cast shadow): at 0.40, past the default bound of 0.55, it reads as foreground; the view's
    bound becomes the patch's brightness less SHADOW_BOUND_MARGIN, and the patch is then background while
    the subject stays foreground. At 0.65 the default already calls it shadow: nothing changes."""
    import logging

    from mvtrack import foreground

    tr, kf, T, pose, views, room, renders = _scene(body, rng, subject_in_background=False)
    first = [v.copy() for v in views]
    patch = (slice(200, 230), slice(20, 80))
    assert not np.any(renders[1][0][patch] > 0)
    first[1][patch] = np.rint(first[1][patch] * ratio).astype(np.uint8)
    default = tr.anchors.foreground[1].options.shadow_min_brightness
    before = tr.anchors.prepare(first)[1].mask
    assert (np.mean(before[patch]) > 0.9) == (ratio < default)
    with caplog.at_level(logging.INFO, logger="mvtrack.keyframes"):
        kf.find_holes(first, T)
    bounds = [fg.options.shadow_min_brightness for fg in tr.anchors.foreground]
    said = [r.getMessage() for r in caplog.records if "shadow bound" in r.getMessage()]
    if ratio > default:
        assert bounds == [default] * len(bounds) and said == []
        return
    assert bounds[0] == bounds[2] == bounds[3] == default
    assert abs(bounds[1] - (ratio - foreground.SHADOW_BOUND_MARGIN)) < 0.02, bounds
    assert len(said) == 1 and said[0].startswith(f"track: {tr.cameras[1].name}: the subject's shadow"), said
    after = tr.anchors.prepare(first)[1]
    model = renders[1][0] > 0
    assert np.mean(after.mask[patch]) < 0.05
    assert np.count_nonzero(after.mask & model) >= 0.95 * np.count_nonzero(model)


def test_the_measured_shadow_bound_of_a_synthetic_view(rng):
    """measured_shadow_bound on a flat grey floor: a subject blob (another colour) and a shadow patch
    darkened to 0.45 beside it give 0.40; the patch inside the grown model, or smaller than
    SHADOW_BOUND_MIN_FRAC of the subject, or a background without one, leave the default."""
    from dataclasses import replace

    from mvtrack import foreground as FG
    from mvtrack.foreground import ForegroundModel

    H, W = 120, 160
    floor = np.full((H, W, 3), (150.0, 140.0, 130.0), np.float32)
    fg = ForegroundModel(Background(floor, np.full((H, W), 2.0, np.float32)))
    default = fg.options.shadow_min_brightness

    def frame(shadow_box, ratio=0.45):
        f = floor + rng.normal(0.0, 2.0, floor.shape).astype(np.float32)
        f[30:90, 60:80] = (40.0, 90.0, 200.0)           # the subject
        if shadow_box is not None:
            f[shadow_box] *= ratio
        return np.clip(np.rint(f), 0, 255).astype(np.uint8)

    model = np.zeros((H, W), bool)
    model[30:90, 60:80] = True
    b, n = FG.measured_shadow_bound(frame((slice(90, 110), slice(80, 130))), fg, model)
    assert abs(b - (0.45 - FG.SHADOW_BOUND_MARGIN)) < 0.02 and n > 500, (b, n)
    assert FG.measured_shadow_bound(frame(None), fg, model) == (default, 0)
    # within the model grown by SHADOW_BOUND_MODEL_PX: the subject's own (dark) pixels, not a shadow
    assert FG.measured_shadow_bound(frame((slice(40, 80), slice(62, 78))), fg, model) == (default, 0)
    # 2x2 px: under SHADOW_BOUND_MIN_FRAC of the 1200 subject pixels
    assert FG.measured_shadow_bound(frame((slice(100, 102), slice(20, 22))), fg, model) == (default, 0)
    # never below SHADOW_BOUND_FLOOR: a shadow at 0.28 gives the floor, not 0.23
    b, n = FG.measured_shadow_bound(frame((slice(90, 110), slice(80, 130)), 0.28), fg, model)
    assert b == FG.SHADOW_BOUND_FLOOR and n > 500, (b, n)
    # a view whose bound is lower already keeps it
    low = fg.with_options(replace(fg.options, shadow_min_brightness=0.3))
    assert FG.measured_shadow_bound(frame((slice(90, 110), slice(80, 130))), low, model) == (0.3, 0)
