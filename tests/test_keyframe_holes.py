"""Background holes of the key-frame checks (mvtrack.keyframes.KeyFrames.find_holes).

A temporal-median background of a subject that never leaves its place holds the
subject itself: those pixels say 'background' while the model covers them. The
checks ignore them instead of pulling the model off them; a view whose background
fails the first-frame check is still dropped (its median is wrong elsewhere too).
"""

from __future__ import annotations

import numpy as np
from conftest import ring_cameras

from mvtrack.keyframes import HOLE_MIN_FRAC, KeyFrames
from mvtrack.kinematics import forward_kinematics, pose_from_world, rest_pose
from mvtrack.silhouette import Background
from mvtrack.tracker import Tracker, TrackOptions


def _scene(body, rng, subject_in_background: bool):
    cams = ring_cameras(size=(160, 120), f=150.0)
    tr0 = Tracker(body, cams, TrackOptions(refit=False))
    pose = rest_pose(body)
    T = forward_kinematics(body, pose)
    renders = tr0.renderer.render_all(T)
    room = [rng.integers(0, 255, (120, 160, 3)).astype(np.uint8) for _ in cams]
    views = []
    for (labels, _), bg in zip(renders, room):
        v = bg.copy()
        v[labels > 0] = (30 + 15 * labels[labels > 0, None]).astype(np.uint8)  # the subject's colours
        views.append(v)
    bgs = [Background((v if subject_in_background else r).astype(np.float32), np.full(r.shape[:2], 2, np.float32))
           for v, r in zip(views, room)]
    tr = Tracker(body, cams, TrackOptions(), backgrounds=bgs)
    kf = KeyFrames(tr, 30.0)
    data = tr.prepare_frame(views)[1]
    return tr, kf, T, pose, views, data, renders


def test_holes_cover_a_subject_held_by_the_background(body, rng):
    tr, kf, T, pose, views, data, renders = _scene(body, rng, subject_in_background=True)
    masks = [d.mask for d in data]
    # the mask says background on the whole subject: without holes the overlap is nothing
    assert all(np.count_nonzero(m & (lab > 0)) < 0.05 * np.count_nonzero(lab > 0) for m, (lab, _) in zip(masks, renders))
    kf.find_holes(data, T)
    assert kf.holes is not None and len(kf.holes) == len(views)
    for h, (labels, _) in zip(kf.holes, renders):
        model = labels > 0
        assert np.count_nonzero(h & model) == np.count_nonzero(model)   # the whole subject is a hole
    iou = kf.ious(pose, masks)
    assert np.all(iou > 0.99), iou   # ignored, not counted as a miss
    # outside the holes the masks are untouched
    for m, f, h in zip(masks, kf._filled(masks, renders), kf.holes):
        assert np.array_equal(m[~h], f[~h])
    # but the first-frame check still rejects such a background: a hole does not rescue a view
    tr.anchors.frames[0] = data
    kf._validate(pose)
    assert kf.bad_views == set(range(len(views))) and kf.holes is None


def test_no_holes_with_a_clean_background(body, rng):
    tr, kf, T, pose, views, data, renders = _scene(body, rng, subject_in_background=False)
    kf.find_holes(data, T)
    assert kf.holes is None   # below HOLE_MIN_FRAC everywhere
    iou = kf.ious(pose, [d.mask for d in data])
    assert np.all(iou > 0.9), iou   # (the mask cleaning at 160x120 costs a few percent)
    assert 0 < HOLE_MIN_FRAC < 0.5


def test_a_moved_limb_outside_the_hole_still_counts(body, rng):
    """The hole is the subject's place at the first frame: a pose whose arm leaves it is compared
    with the mask there (a miss), so the checks still see a limb that went astray."""
    tr, kf, T, pose, views, data, renders = _scene(body, rng, subject_in_background=True)
    kf.find_holes(data, T)
    names = list(body.names)
    R = pose.R_local.copy()
    j = names.index("upper_arm_r")
    a = np.deg2rad(100)
    R[j] = R[j] @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    moved = type(pose)(R, pose.t_root.copy())
    masks = [d.mask for d in data]
    assert np.nanmean(kf.ious(moved, masks)) < np.nanmean(kf.ious(pose, masks)) - 0.02
    assert pose_from_world(body, T).t_root.shape == (3,)
