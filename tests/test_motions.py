"""Built-in motions: the paper's two experiments, physical plausibility, fast motions."""

from __future__ import annotations

import numpy as np
import pytest

from mvtrack import motions as M
from mvtrack.errors import InputError
from mvtrack.kinematics import (apply_increment, forward_kinematics, increment_between,
                                markers_world, rest_pose)
from mvtrack.rotations import euler_to_matrix

#: (motion, fps) pairs checked for plausibility, at the rates issue 10 uses.
CASES = [("pitch", 30.0), ("walk", 30.0), ("punch", 60.0), ("kick", 60.0), ("spin", 120.0),
         ("cartwheel", 60.0)]


def _run(body, name, fps, seed=0, seconds=None):
    spec = M.MOTIONS[name]
    n = int(round((seconds or spec.duration) * fps))
    return spec.fn(body, n, fps, np.random.default_rng(seed))


def _markers(body, poses):
    R, t = M.poses_to_arrays(poses)
    T = M.fk_batch(body, R, t)
    names = markers_world(body, T[0])[0]
    return names, np.stack([markers_world(body, T[f])[1] for f in range(len(T))])


def test_euler_conventions_match_rotations_module():
    a = np.array([10.0, -25.0, 40.0])  # rx, ry, rz
    r = np.radians(a)
    root = M.angles_to_matrices(a, root=True)
    joint = M.angles_to_matrices(a)
    np.testing.assert_allclose(root, euler_to_matrix([r[2], r[1], r[0]], "zyx"), atol=1e-12)
    np.testing.assert_allclose(joint, euler_to_matrix([r[1], r[0], r[2]], "yxz"), atol=1e-12)
    np.testing.assert_allclose(M.matrices_to_angles(joint), a, atol=1e-9)
    np.testing.assert_allclose(M.matrices_to_angles(root, root=True), a, atol=1e-9)


def test_fk_batch_matches_forward_kinematics(body):
    poses = _run(body, "pitch", 30.0)[::15]
    R, t = M.poses_to_arrays(poses)
    T = M.fk_batch(body, R, t)
    for f, p in enumerate(poses):
        np.testing.assert_allclose(T[f], forward_kinematics(body, p), atol=1e-12)


def test_two_bone_ik_reaches_and_bends_the_right_way(rng):
    n = 200
    joint = rng.normal(size=(n, 3)) * 0.1
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    target = joint + d * rng.uniform(0.1, 0.8, (n, 1))
    pole = rng.normal(size=(n, 3))
    L1, L2 = 0.43, 0.39
    for bend in (1.0, -1.0):
        R, hinge = M.two_bone_ik(joint, target, pole, L1, L2, bend)
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.tile(np.eye(3), (n, 1, 1)), atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
        mid = joint + R @ np.array([0, 0, -L1])
        lower = R @ M.angles_to_matrices(np.stack([0 * hinge, np.degrees(hinge), 0 * hinge], 1))
        end = mid + lower @ np.array([0, 0, -L2])
        np.testing.assert_allclose(end, target, atol=1e-9)
        # the middle joint lies on the pole's side of the joint-target line
        u = (target - joint) / np.linalg.norm(target - joint, axis=1, keepdims=True)
        off = mid - joint - np.sum((mid - joint) * u, 1, keepdims=True) * u
        pole_perp = pole - np.sum(pole * u, 1, keepdims=True) * u
        assert np.all(np.sum(off * pole_perp, 1) > 0)
        assert np.all(bend * hinge >= 0)


def test_pitch_moves_every_one_of_the_39_parameters(body):
    """Paper 3.3: all 39 motion parameters move (> 5 degrees / 5 cm of range)."""
    assert body.layout.n == 39
    poses = _run(body, "pitch", 30.0)
    ang = M.joint_angles(body, poses)  # (F, P, 3) rx ry rz, the root as roll/pitch/heading
    rng_deg = np.ptp(ang, axis=0)
    t = np.stack([p.t_root for p in poses])
    assert np.all(np.ptp(t, axis=0) > 0.05), np.ptp(t, axis=0)
    weak = [(body.names[j], "xyz"[k], rng_deg[j, k]) for j in range(12) for k in range(3) if rng_deg[j, k] <= 5]
    assert not weak, weak
    # the same in the paper's own parameters: increments about the parts' axes, integrated
    inc = np.array([increment_between(body, a, b) for a, b in zip(poses[:-1], poses[1:])])
    phi = np.cumsum(inc, axis=0)
    lay = body.layout
    for k, (j, dof) in enumerate(lay.columns):
        limit = 0.05 if dof.startswith("t") else np.radians(5.0)
        assert np.ptp(phi[:, k]) > limit, (lay.labels[k], np.ptp(phi[:, k]))


def test_pitch_throws_towards_plus_x_with_a_fast_arm(body):
    poses = _run(body, "pitch", 60.0)
    names, mk = _markers(body, poses)
    hand = mk[:, names.index("hand_r")]
    speed = np.linalg.norm(np.diff(hand, axis=0), axis=1) * 60.0
    assert 14.0 < speed.max() < 22.0  # an amateur pitcher's hand, ~60 km/h ball
    f = int(speed.argmax())
    assert np.diff(hand, axis=0)[f, 0] > 0  # moving towards the target at the peak
    assert poses[-1].t_root[0] - poses[0].t_root[0] > 0.5  # the stride carries the body forward


@pytest.mark.parametrize("name,fps", CASES)
def test_feet_and_hands_stay_on_or_above_the_floor(body, name, fps):
    poses = _run(body, name, fps)
    c = M.clearance(body, poses)
    assert c.min() > -1e-6  # nothing passes through the floor
    assert c.max() < 0.015  # and the body never floats: always something on the floor


@pytest.mark.parametrize("name,fps", CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_joint_angles_stay_within_human_limits(body, name, fps, seed):
    poses = _run(body, name, fps, seed)
    assert M.limit_violations(body, poses) == []


@pytest.mark.parametrize("name,fps", CASES)
def test_rotations_stay_within_the_trackers_joint_limit_prior(body, name, fps):
    """No part turns further from rest than mvtrack.tracker.JOINT_MAX_ANGLE allows."""
    from mvtrack.tracker import JOINT_MAX_ANGLE

    R, _ = M.poses_to_arrays(_run(body, name, fps, seed=1))
    ang = np.arccos(np.clip((np.trace(R, axis1=2, axis2=3) - 1) / 2, -1, 1))
    for j, part in enumerate(body.parts):
        for prefix, lim in JOINT_MAX_ANGLE.items():
            if part.name.startswith(prefix):
                assert ang[:, j].max() <= lim, (part.name, np.degrees(ang[:, j].max()))


@pytest.mark.parametrize("name,fps,marker", [("punch", 60.0, ("hand_r", "hand_l")),
                                             ("kick", 60.0, ("foot_r",)), ("spin", 120.0, ("foot_r",))])
@pytest.mark.parametrize("seed", [0, 3])
def test_fast_motions_reach_10_to_12_metres_per_second(body, name, fps, marker, seed):
    poses = _run(body, name, fps, seed)
    names, mk = _markers(body, poses)
    for m in marker:
        v = np.linalg.norm(np.diff(mk[:, names.index(m)], axis=0), axis=1) * fps
        assert 9.0 < v.max() < 13.5, (m, v.max())


def test_walk_plants_feet_without_sliding(body):
    poses = _run(body, "walk", 60.0, seconds=5.0)
    names, mk = _markers(body, poses)
    R, t = M.poses_to_arrays(poses)
    T = M.fk_batch(body, R, t)
    moved = 0.0
    for side in "rl":
        low = M.world_vertices(body, T, [body.index[f"shin_{side}"]])[:, :, 2].min(axis=1)
        ankle = mk[:, names.index(f"ankle_{side}")]
        planted = (low[:-1] < 1e-3) & (low[1:] < 1e-3)
        step = np.linalg.norm(np.diff(ankle[:, :2], axis=0), axis=1)
        assert np.median(step[planted]) < 1e-9  # fixed while planted
        assert step[planted].max() < 5e-3, step[planted].max()  # touch-down at < 0.3 m/s
        moved = max(moved, step.max() * 60.0)
    assert moved > 2.0  # swinging feet do move
    # it walks (a circle of 1 m radius): the root covers ground
    assert np.linalg.norm(poses[-1].t_root[:2] - poses[0].t_root[:2]) > 0.5


def test_same_seed_same_motion_other_seed_other_motion(body):
    a = _run(body, "punch", 30.0, seed=7)
    b = _run(body, "punch", 30.0, seed=7)
    c = _run(body, "punch", 30.0, seed=8)
    Ra, ta = M.poses_to_arrays(a)
    Rb, tb = M.poses_to_arrays(b)
    Rc, _ = M.poses_to_arrays(c)
    assert np.array_equal(Ra, Rb) and np.array_equal(ta, tb)
    assert np.abs(Ra - Rc).max() > 0.01


def test_frame_rate_samples_the_same_performance(body):
    p30 = M.pitch(body, 90, 30.0, np.random.default_rng(2))
    p60 = M.pitch(body, 180, 60.0, np.random.default_rng(2))
    _, m30 = _markers(body, p30)
    _, m60 = _markers(body, p60[::2])
    # the same motion in time; the root-height filter differs slightly with the rate
    assert np.abs(m30 - m60).max() < 0.02


def test_speed_scales_time_and_frames_past_the_end_hold(body):
    slow = M.pitch(body, 60, 30.0, None, speed=0.5)
    fast = M.pitch(body, 60, 30.0, None, speed=1.0)
    _, ms = _markers(body, slow[::2])
    _, mf = _markers(body, fast[:30])
    assert np.abs(ms - mf).max() < 0.02  # (the root-height filter samples differently)
    np.testing.assert_allclose(M.pitch(body, 100, 30.0, None)[-1].R_local,
                               M.pitch(body, 200, 30.0, None)[-1].R_local, atol=1e-6)


def test_arm_lift_is_two_parameters_and_points_at_camera_1(body):
    """Paper 3.2: the right arm lifts to point at camera 1, one axis per joint."""
    target = np.array([4.0, 0.0, 1.5])
    poses = M.arm_lift(body, 90, 30.0, np.random.default_rng(0), target=target)
    frozen = M.arm_lift_body(body)
    assert frozen.layout.n == 2
    assert frozen.layout.labels == ["upper_arm_r.ry", "forearm_r.ry"]
    rest = rest_pose(body)
    moving = {body.index["upper_arm_r"], body.index["forearm_r"]}
    elbow = []
    for p in poses:
        for j in range(len(body.parts)):
            if j not in moving:
                np.testing.assert_allclose(p.R_local[j], rest.R_local[j], atol=1e-12)
        np.testing.assert_allclose(p.t_root, rest.t_root)
        # exactly representable by the frozen body's two parameters
        q = apply_increment(frozen, rest, increment_between(frozen, rest, p))
        np.testing.assert_allclose(q.R_local, p.R_local, atol=1e-9)
        elbow.append(M.matrices_to_angles(p.R_local[body.index["forearm_r"]])[1])
    assert min(elbow) < -20.0  # the elbow bends on the way up
    T = forward_kinematics(body, poses[-1])
    names, mk = markers_world(body, T)
    sh, hand = mk[names.index("shoulder_r")], mk[names.index("hand_r")]
    d = (hand - sh) / np.linalg.norm(hand - sh)
    to_cam = (target - sh)
    to_cam[1] = 0.0  # one axis: pointing within the sagittal plane
    np.testing.assert_allclose(d, to_cam / np.linalg.norm(to_cam), atol=1e-6)
    T0 = forward_kinematics(body, poses[0])
    assert markers_world(body, T0)[1][names.index("hand_r")][2] < 0.8  # starts hanging


def test_long_sequence_is_continuous_and_stays_in_the_volume(body):
    fps = 30.0
    seq = M.long_sequence(body, 1500, fps, np.random.default_rng(4))
    assert len(seq) == 1500
    t = np.stack([p.t_root for p in seq])
    assert np.linalg.norm(t[:, :2], axis=1).max() < 1.5
    c = M.clearance(body, seq)
    assert c.min() > -1e-6 and c.max() < 0.03
    # no jumps: every part's rotation changes smoothly from frame to frame
    R, _ = M.poses_to_arrays(seq)
    T = M.fk_batch(body, R, t)
    Rw = T[:, :, :3, :3]
    rel = np.einsum("fpji,fpjk->fpik", Rw[:-1], Rw[1:])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=2, axis2=3) - 1) / 2, -1, 1)))
    assert ang.max() < 90.0  # the pitching arm whips at ~2400 deg/s, nothing flips
    assert np.linalg.norm(np.diff(t, axis=0), axis=1).max() * fps < 3.5
    assert M.limit_violations(body, seq) == []


def test_concat_reanchors_the_next_clip(body):
    a = M.punch(body, 60, 30.0, np.random.default_rng(0))  # cut short: ends in the stance
    b = M.kick(body, 100, 30.0, np.random.default_rng(1))
    seq = M.concat(body, [a, b], 30.0)
    n_t = len(seq) - len(a) - len(b)
    assert n_t == round(M.TRANSITION_S * 30)
    first_b = seq[len(a) + n_t]
    np.testing.assert_allclose(first_b.t_root[:2], a[-1].t_root[:2], atol=1e-9)
    assert abs(M.root_heading(body, first_b) - M.root_heading(body, a[-1])) < 1e-9
    # a clip that would travel out of the volume is turned back towards the centre
    far = M.yaw_poses(body, a, 0.0, a[0].t_root[:2], (1.2, 0.0))
    w = M.walk(body, 75, 30.0, np.random.default_rng(2), radius=None)  # ~1 m straight
    seq = M.concat(body, [far, w], 30.0)
    assert np.linalg.norm(seq[-1].t_root[:2]) < 0.6


def test_bad_requests_raise_input_errors(body):
    with pytest.raises(InputError, match="unknown motion 'dance'"):
        M.builtin("dance")
    with pytest.raises(InputError, match="at least 1 frame"):
        M.pitch(body, 0, 30.0)
    small = body.with_dofs({})
    from dataclasses import replace
    partial = replace(small, parts=small.parts[:3])
    with pytest.raises(InputError, match="lacks part"):
        M.walk(partial, 10, 30.0)


def _lowest_parts(body, T):
    """(F,) index of the part owning each frame's lowest vertex, and that vertex's index."""
    V = M.world_vertices(body, T)
    low = np.argmin(V[:, :, 2], axis=1)
    offs = np.cumsum([0] + [len(p.vertices) for p in body.parts])
    return np.searchsorted(offs, low, side="right") - 1, low, V


@pytest.mark.parametrize("seed", [0, 1])
def test_cartwheel_rolls_over_the_hands_and_lands_on_the_other_side(body, seed):
    fps = 60.0
    poses = _run(body, "cartwheel", fps, seed)
    assert len(poses) == 90  # 1.5 s
    R, t = M.poses_to_arrays(poses)
    T = M.fk_batch(body, R, t)
    root = body.index["abdomen"]
    up = T[:, root, :3, 2]
    fwd = T[0, root, :3, 0]
    assert up[0, 2] > 0.98 and up[-1, 2] > 0.98  # upright at both ends
    assert up[:, 2].min() < -0.95  # through inverted
    # one full turn about the forward axis, which stays put
    assert np.abs(T[:, root, :3, 0] @ fwd).min() > 0.95
    left = np.cross([0.0, 0.0, 1.0], fwd)
    turn = np.unwrap(np.arctan2(up @ left, up[:, 2]))  # > 0: the head goes towards the left
    assert abs(np.degrees(turn[-1] - turn[0]) - 360.0) < 5.0
    # support passes left foot, left hand, right hand, right foot
    part, low, V = _lowest_parts(body, T)
    seq = [body.parts[p].name for k, p in enumerate(part) if k == 0 or p != part[k - 1]]
    order = [seq.index(n) for n in ("shin_l", "forearm_l", "forearm_r")]
    assert order == sorted(order) and "shin_r" in seq[order[-1]:], seq
    hands = np.isin(part, [body.index["forearm_l"], body.index["forearm_r"]])
    assert hands.sum() / fps > 0.3  # hands-down support for a good part of the roll
    # inverted: arms overhead (hands on the floor, the head between them), legs spread
    names, mk = _markers(body, poses)
    inv = up[:, 2] < -0.9
    hand_z = np.minimum(mk[:, names.index("hand_l"), 2], mk[:, names.index("hand_r"), 2])
    assert hand_z[inv].max() < 0.1
    assert np.all(mk[inv, names.index("head_top"), 2] < mk[inv, names.index("abdomen_origin"), 2])
    th_l = T[:, body.index["thigh_l"], :3, 2]
    th_r = T[:, body.index["thigh_r"], :3, 2]
    spread = np.degrees(np.arccos(np.clip(np.sum(th_l * th_r, axis=1), -1, 1)))
    assert spread[inv].min() > 60.0
    # travels 2.5-3.5 m towards the left, the path centred in the volume
    travel = (t[-1, :2] - t[0, :2]) @ left[:2]
    assert 2.5 < travel < 3.5
    assert np.linalg.norm(t[:, :2], axis=1).max() < 1.7
    assert np.ptp(t[:, 2]) > 0.08  # the root height varies
    # the support does not slide: the lowest vertex keeps still from frame to frame
    same = low[1:] == low[:-1]
    step = np.linalg.norm(V[np.arange(1, len(V)), low[1:], :2] - V[np.arange(len(V) - 1), low[1:], :2], axis=1)
    assert step.max() < 1e-9
    assert same.mean() > 0.5
    # continuous, and as fast as a quick gymnast's: hands and feet 10-15 m/s, the root under 8 m/s
    rel = np.einsum("fpji,fpjk->fpik", T[:-1, :, :3, :3], T[1:, :, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=2, axis2=3) - 1) / 2, -1, 1)))
    assert ang.max() < 20.0
    assert np.linalg.norm(np.diff(t, axis=0), axis=1).max() * fps < 8.0
    for m in ("hand_l", "hand_r", "foot_l", "foot_r"):
        v = np.linalg.norm(np.diff(mk[:, names.index(m)], axis=0), axis=1) * fps
        assert 10.0 < v.max() < 15.0, (m, v.max())


def test_cartwheel_cut_short_keeps_the_same_path(body):
    full = M.cartwheel(body, 90, 60.0, None)
    part = M.cartwheel(body, 40, 60.0, None)
    np.testing.assert_allclose(np.stack([p.t_root for p in part]), np.stack([p.t_root for p in full[:40]]),
                               atol=1e-9)
    assert M.MOTIONS["cartwheel"].fps == 60.0


def test_simulate_help_lists_every_builtin_motion():
    from click.testing import CliRunner

    from mvtrack.cli import main
    from mvtrack.motions import MOTIONS

    out = CliRunner().invoke(main, ["simulate", "--help"]).output
    text = " ".join(out.split())
    for name in MOTIONS:
        if name != "spin_kick":   # an alias of spin
            assert f" {name} " in text, name
