"""Pose guesses: presets, per-joint angles, floor placement, strict YAML, pose files."""

from __future__ import annotations

import numpy as np
import pytest

from mvtrack.errors import ConfigError, InputError
from mvtrack.guess import (PRESET_NAMES, GuessSpec, euler_xyz_deg, load_guess, lowest_point_z, parse_at,
                           parse_spec, place_pose, pose_from_spec)
from mvtrack.kinematics import forward_kinematics, markers_world, rest_pose
from mvtrack.posefile import PoseFrame, write_poses
from mvtrack.rotations import rot_x, rot_y, rot_z


def marker(body, pose, name):
    names, pts = markers_world(body, forward_kinematics(body, pose))
    return pts[names.index(name)]


def test_standing_preset_is_rest_pose_on_the_floor(body):
    pose = pose_from_spec(body, GuessSpec())
    rest = rest_pose(body)
    np.testing.assert_allclose(pose.R_local, rest.R_local)
    assert abs(lowest_point_z(body, pose)) < 1e-9
    np.testing.assert_allclose(pose.t_root[:2], rest.t_root[:2])


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_every_preset_stands_on_the_floor_at_the_given_place(body, preset):
    pose = pose_from_spec(body, GuessSpec(at=(1.5, -0.5), heading_deg=30.0, preset=preset))
    assert abs(lowest_point_z(body, pose)) < 1e-9
    np.testing.assert_allclose(pose.t_root[:2], [1.5, -0.5])


def test_t_pose_hands_at_shoulder_height_to_the_sides(body):
    pose = pose_from_spec(body, GuessSpec(preset="t-pose"))
    for side, sign in (("l", 1.0), ("r", -1.0)):
        hand, shoulder = marker(body, pose, f"hand_{side}"), marker(body, pose, f"shoulder_{side}")
        assert abs(hand[2] - shoulder[2]) < 1e-6
        assert sign * (hand[1] - shoulder[1]) == pytest.approx(0.29 + 0.38)


def test_heading_turns_the_body_about_z(body):
    # facing +y after a 90 degree heading: the left hand moves to -x of the root
    pose = pose_from_spec(body, GuessSpec(heading_deg=90.0, preset="t-pose"))
    hand = marker(body, pose, "hand_l")
    assert hand[0] < pose.t_root[0] - 0.5
    np.testing.assert_allclose(pose.R_local[0], rot_z(np.pi / 2), atol=1e-12)


def test_joint_angles_replace_the_preset_and_follow_xyz_order(body):
    spec = GuessSpec(preset="walking", joints={"upper_arm_l": (90.0, 0.0, 0.0), "thigh_r": (10.0, -30.0, 5.0)})
    pose = pose_from_spec(body, spec)
    j = body.index["thigh_r"]
    np.testing.assert_allclose(pose.R_local[j], rot_x(np.deg2rad(10)) @ rot_y(np.deg2rad(-30)) @ rot_z(np.deg2rad(5)),
                               atol=1e-12)
    elbow = marker(body, pose, "elbow_l")
    shoulder = marker(body, pose, "shoulder_l")
    assert elbow[1] - shoulder[1] == pytest.approx(0.29)        # raised sideways (+y is the left)
    assert abs(elbow[2] - shoulder[2]) < 1e-9
    # the walking preset's other joints are kept
    assert not np.allclose(pose.R_local[body.index["thigh_l"]], np.eye(3))


def test_sign_conventions_of_the_docstring(body):
    fwd = marker(body, pose_from_spec(body, GuessSpec(joints={"thigh_r": (0, -30, 0)})), "ankle_r")
    assert fwd[0] > 0.3                                          # leg swung forwards (+x)
    knee = marker(body, pose_from_spec(body, GuessSpec(joints={"shin_r": (0, 30, 0)})), "ankle_r")
    assert knee[0] < -0.1                                        # knee bent, foot behind
    elbow = marker(body, pose_from_spec(body, GuessSpec(joints={"forearm_l": (0, -90, 0)})), "hand_l")
    assert elbow[0] > 0.3                                        # forearm forwards


def test_root_height_overrides_the_floor(body):
    pose = pose_from_spec(body, GuessSpec(root_height=1.3))
    assert pose.t_root[2] == pytest.approx(1.3)


def test_euler_helper():
    np.testing.assert_allclose(euler_xyz_deg((0, 0, 90)), rot_z(np.pi / 2), atol=1e-12)


def test_yaml_description_round_trip(body):
    spec = parse_spec("at: [0.4, -0.2]\nheading: 30\npreset: arms-out\nroot_height: 1.1\n"
                      "joints:\n  upper_arm_r: {ry: -30}\n")
    assert spec.at == (0.4, -0.2) and spec.heading_deg == 30.0 and spec.preset == "arms-out"
    assert spec.joints == {"upper_arm_r": (0.0, -30.0, 0.0)} and spec.root_height == 1.1
    assert parse_spec("") == GuessSpec()


@pytest.mark.parametrize("text, message", [
    ("headin: 3\n", "guess.yaml: headin: unknown key"),
    ("at: [1, 2, 3]\n", "guess.yaml: at: expected 2, got 3"),
    ("heading: north\n", "guess.yaml: heading: expected a number, got str"),
    ("preset: sitting\n", "guess.yaml: preset: expected one of standing, arms-out, t-pose, walking"),
    ("joints:\n  upper_arm_r: {rq: 3}\n", "guess.yaml: joints.upper_arm_r.rq: unknown key"),
    ("joints:\n  upper_arm_r: {rx: 400}\n", "guess.yaml: joints.upper_arm_r.rx: expected <= 360"),
    ("root_height: -1\n", "guess.yaml: root_height: expected a positive number"),
    ("- 1\n", "guess.yaml: (top level): expected a mapping"),
])
def test_yaml_errors_name_the_key(text, message):
    with pytest.raises(ConfigError) as exc:
        parse_spec(text)
    assert str(exc.value).startswith(message)
    assert "\n" not in str(exc.value)


def test_unknown_part_in_yaml_names_the_key(body, tmp_path):
    p = tmp_path / "g.yaml"
    p.write_text("joints:\n  tail: {rx: 3}\n")
    with pytest.raises(ConfigError, match=r"g.yaml: joints.tail: unknown part"):
        load_guess(body, p)


def test_parse_at():
    assert parse_at("1.5, -2") == (1.5, -2.0)
    for bad in ("1", "a,b", "1,2,3", "nan,1"):
        with pytest.raises(ConfigError, match="--at: expected x,y"):
            parse_at(bad)


def test_command_line_overrides_the_yaml(body, tmp_path):
    p = tmp_path / "g.yaml"
    p.write_text("at: [1, 1]\nheading: 10\npreset: t-pose\n")
    pose = load_guess(body, p, overrides={"at": (2.0, 3.0), "heading_deg": None})
    np.testing.assert_allclose(pose.t_root[:2], [2.0, 3.0])
    np.testing.assert_allclose(pose.R_local[0], rot_z(np.deg2rad(10)), atol=1e-12)
    assert load_guess(body, None).t_root[2] == pytest.approx(body.parts[0].joint[2])


def test_pose_file_guess_picks_the_frame_and_can_be_moved(body, tmp_path):
    a = pose_from_spec(body, GuessSpec(preset="walking", at=(0.5, 0.5)))
    b = pose_from_spec(body, GuessSpec(preset="t-pose", at=(-1.0, 0.0)))
    path = tmp_path / "p.jsonl"
    write_poses([PoseFrame.from_T(0, 0.0, "ok", body, forward_kinematics(body, a)),
                 PoseFrame.from_T(7, 0.2, "ok", body, forward_kinematics(body, b))], path)
    got = load_guess(body, path, frame=7)
    np.testing.assert_allclose(forward_kinematics(body, got), forward_kinematics(body, b), atol=1e-9)
    first = load_guess(body, path, frame=3)                    # no such frame: the first line
    np.testing.assert_allclose(first.t_root, a.t_root, atol=1e-9)
    moved = load_guess(body, path, frame=0, overrides={"at": (2.0, 2.0), "heading_deg": 90.0})
    np.testing.assert_allclose(moved.t_root, [2.0, 2.0, a.t_root[2]], atol=1e-9)
    np.testing.assert_allclose(moved.R_local[0], rot_z(np.pi / 2) @ a.R_local[0], atol=1e-9)
    with pytest.raises(InputError, match="--preset"):
        load_guess(body, path, overrides={"preset": "standing"})


def test_place_pose_identity(body):
    p = pose_from_spec(body, GuessSpec(preset="walking"))
    q = place_pose(body, p)
    np.testing.assert_allclose(q.R_local, p.R_local)
    np.testing.assert_allclose(q.t_root, p.t_root)


def test_unknown_preset_and_part_in_spec(body):
    with pytest.raises(InputError, match="unknown preset"):
        pose_from_spec(body, GuessSpec(preset="sitting"))
    with pytest.raises(InputError, match="unknown part 'tail'"):
        pose_from_spec(body, GuessSpec(joints={"tail": (0, 0, 0)}))
