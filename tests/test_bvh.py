"""BVH parsing and import: a hand-written file against hand-computed joint positions."""

from __future__ import annotations

import numpy as np
import pytest

from mvtrack import bvh as B
from mvtrack import motions as M
from mvtrack.errors import InputError
from mvtrack.kinematics import forward_kinematics, markers_world

# A CMU-style skeleton (y up, facing +z, centimetres, T-pose arm) with the
# body's own leg lengths (43 + 39 cm), so the import scale is exactly 0.01.
HIERARCHY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT LeftUpLeg
  {
    OFFSET 9 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT LeftLeg
    {
      OFFSET 0 -43 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT LeftFoot
      {
        OFFSET 0 -39 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        End Site
        {
          OFFSET 0 -5 15
        }
      }
    }
  }
  JOINT RightUpLeg
  {
    OFFSET -9 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT RightLeg
    {
      OFFSET 0 -43 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT RightFoot
      {
        OFFSET 0 -39 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        End Site
        {
          OFFSET 0 -5 15
        }
      }
    }
  }
  JOINT Spine
  {
    OFFSET 0 14 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT RightArm
    {
      OFFSET -19.5 40 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT RightForeArm
      {
        OFFSET -29 0 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        End Site
        {
          OFFSET -38 0 0
        }
      }
    }
  }
}
"""
N_CH = 6 + 9 * 3


def _frame(hips=(0, 88, 0), hips_rot=(0, 0, 0), **joints):
    """One motion line; joints given as name=(Zrot, Xrot, Yrot)."""
    order = ["LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot", "Spine",
             "RightArm", "RightForeArm"]
    vals = list(hips) + list(hips_rot)
    for n in order:
        vals += list(joints.get(n, (0, 0, 0)))
    return " ".join(str(float(v)) for v in vals)


FRAMES = [
    _frame(),                                   # 0: rest, T-pose arm
    _frame(hips=(10, 88, 20), RightArm=(-90, 0, 0)),  # 1: moved; arm straight up
    _frame(LeftLeg=(0, 90, 0), RightForeArm=(0, 0, 90)),  # 2: left knee 90; forearm forward
    _frame(hips_rot=(0, 0, 90)),                # 3: turned left 90 degrees
]


def _text(frames=FRAMES, dt=0.1):
    return HIERARCHY + f"MOTION\nFrames: {len(frames)}\nFrame Time: {dt}\n" + "\n".join(frames) + "\n"


@pytest.fixture
def clip():
    return B.parse_bvh(_text(), "test.bvh")


def _marker(body, pose, name):
    names, pts = markers_world(body, forward_kinematics(body, pose))
    return pts[names.index(name)]


def test_parser_reads_the_hierarchy_and_hand_computed_positions(clip):
    assert clip.names == ["Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg",
                          "RightFoot", "Spine", "RightArm", "RightForeArm"]
    assert clip.n_frames == 4 and clip.motion.shape == (4, N_CH)
    assert clip.fps == pytest.approx(10.0)
    np.testing.assert_allclose(clip.joints[3].end, [0, -5, 15])
    G = B.global_transforms(clip)
    P = G[:, :, :3, 3]
    ix = clip.names.index
    # frame 0: offsets only
    np.testing.assert_allclose(P[0, ix("LeftFoot")], [9, 88 - 82, 0])
    np.testing.assert_allclose(P[0, ix("RightForeArm")], [-19.5 - 29, 88 + 14 + 40, 0])
    # frame 1: translated root; the arm turned up by Zrotation -90 about the shoulder
    np.testing.assert_allclose(P[1, ix("RightArm")], [10 - 19.5, 88 + 54, 20])
    np.testing.assert_allclose(P[1, ix("RightForeArm")], [10 - 19.5, 88 + 54 + 29, 20], atol=1e-9)
    # frame 2: knee bent 90 about x: the foot goes backwards (-z)
    np.testing.assert_allclose(P[2, ix("LeftFoot")], [9, 88 - 43, -39], atol=1e-9)
    # frame 3: the root yawed 90 about y: the left hip (+x) swings to -z
    np.testing.assert_allclose(P[3, ix("LeftUpLeg")], [0, 88, -9], atol=1e-9)
    np.testing.assert_allclose(B.rest_positions(clip) + [0, 88, 0], P[0], atol=1e-12)


def test_import_matches_hand_computed_joint_positions(body, clip):
    poses = B.bvh_to_poses(clip, body, ground=False, centre=False)
    assert len(poses) == 4
    sh = np.array([0.0, -0.195, 1.42])  # right shoulder of the body at rest
    # frame 0: the file's T-pose arm is horizontal to the right (world -y)
    np.testing.assert_allclose(poses[0].t_root, [0, 0, 1.02], atol=1e-9)
    np.testing.assert_allclose(_marker(body, poses[0], "hand_r"), sh + [0, -0.67, 0], atol=1e-9)
    np.testing.assert_allclose(_marker(body, poses[0], "ankle_l"), [0, 0.09, 0.06], atol=1e-9)
    # frame 1: root moved by (20, 10) cm in world (file z -> x, x -> y); arm up
    shift = np.array([0.20, 0.10, 0.0])
    np.testing.assert_allclose(_marker(body, poses[1], "hand_r"), sh + shift + [0, 0, 0.67], atol=1e-9)
    # frame 2: the forearm points forward (+x), the left shin backwards
    np.testing.assert_allclose(_marker(body, poses[2], "elbow_r"), sh + [0, -0.29, 0], atol=1e-9)
    np.testing.assert_allclose(_marker(body, poses[2], "hand_r"), sh + [0.38, -0.29, 0], atol=1e-9)
    np.testing.assert_allclose(_marker(body, poses[2], "ankle_l"), [-0.39, 0.09, 0.45], atol=1e-9)
    # frame 3: the subject turned left: facing +y
    assert np.degrees(M.root_heading(body, poses[3])) == pytest.approx(90.0)
    np.testing.assert_allclose(_marker(body, poses[3], "hip_l"), [-0.09, 0, 0.88], atol=1e-9)
    # unmapped parts (chest, head, left arm) keep their rest pose relative to their parent
    for name in ("chest", "head", "upper_arm_l", "forearm_l"):
        np.testing.assert_allclose(poses[2].R_local[body.index[name]], np.eye(3), atol=1e-12)


def test_resampling_slerps_to_the_video_rate(body, clip):
    poses = B.bvh_to_poses(clip, body, fps=20.0, ground=False, centre=False)
    assert len(poses) == 7  # 0 .. 0.3 s every 0.05 s
    sh = np.array([0.10, 0.05 - 0.195, 1.42])  # root half-way
    d = np.array([0.0, -np.sqrt(0.5), np.sqrt(0.5)])  # arm half-way from horizontal to up
    np.testing.assert_allclose(_marker(body, poses[1], "hand_r"), sh + 0.67 * d, atol=1e-9)
    np.testing.assert_allclose(poses[2].R_local, B.bvh_to_poses(clip, body, ground=False,
                                                                 centre=False)[1].R_local, atol=1e-9)


def test_import_grounds_and_centres_by_default(body, clip):
    poses = B.bvh_to_poses(clip, body)
    np.testing.assert_allclose(poses[0].t_root[:2], 0.0, atol=1e-12)
    assert M.clearance(body, poses).min() == pytest.approx(0.0, abs=1e-9)


def test_z_up_file_gives_the_same_motion(body, clip):
    # the same skeleton with z up and the subject facing -y (Blender's convention):
    # file (x, y, z) = (x, -z_yup, y_yup)
    def conv(v):
        return np.array([v[0], -v[2], v[1]])

    text = _text()
    zup = B.parse_bvh(text, "zup.bvh")
    for j in zup.joints:
        j.offset = conv(j.offset)
        if j.end is not None:
            j.end = conv(j.end)
    m = zup.motion.copy()
    m[:, 0:3] = np.stack([m[:, 0], -m[:, 2], m[:, 1]], 1)
    zup.motion = m
    # rotations: conjugating by the axis change maps Zrot -> -Yrot, Yrot -> Zrot
    for j, sl in zip(zup.joints, zup.channel_slices()):
        rot = [c for c in j.channels if c.endswith("rotation")]
        new = {"Zrotation": "Yrotation", "Xrotation": "Xrotation", "Yrotation": "Zrotation"}
        j.channels = tuple(new.get(c, c) for c in j.channels)
        for k, c in enumerate(rot):
            if c == "Zrotation":
                zup.motion[:, sl.start + len(j.channels) - len(rot) + k] *= -1
    a = B.bvh_to_poses(clip, body, ground=False, centre=False)
    b = B.bvh_to_poses(zup, body, B.BvhMap(up="z", forward="-y"), ground=False, centre=False)
    for p, q in zip(a, b):
        np.testing.assert_allclose(forward_kinematics(body, p), forward_kinematics(body, q), atol=1e-9)


def test_round_trip_through_the_bvh_export(body, tmp_path):
    from mvtrack.export import write_bvh
    from mvtrack.posefile import PoseFrame

    poses = M.pitch(body, 45, 15.0, np.random.default_rng(0))
    frames = [PoseFrame.from_T(i, i / 15.0, "ok", body, forward_kinematics(body, p)) for i, p in enumerate(poses)]
    path = tmp_path / "pitch.bvh"
    write_bvh(path, body, frames, 15.0)
    back = B.bvh_motion(path)(body, 45, 15.0, None)
    # the import re-centres and re-grounds: compare relative to the first frame
    T0 = forward_kinematics(body, poses[0])
    B0 = forward_kinematics(body, back[0])
    for p, q in zip(poses, back):
        Tp, Tq = forward_kinematics(body, p), forward_kinematics(body, q)
        np.testing.assert_allclose(Tp[:, :3, :3], Tq[:, :3, :3], atol=1e-6)
        np.testing.assert_allclose(Tp[:, :3, 3] - T0[0, :3, 3], Tq[:, :3, 3] - B0[0, :3, 3], atol=1e-5)


def test_name_map_yaml_renames_unmaps_and_scales(body, tmp_path):
    text = _text().replace("RightArm", "Bip01_R_UpperArm").replace("RightForeArm", "Bip01_R_Forearm")
    clip = B.parse_bvh(text, "bip.bvh")
    poses = B.bvh_to_poses(clip, body, ground=False, centre=False)
    assert np.allclose(poses[1].R_local[body.index["upper_arm_r"]], np.eye(3))  # not found: rest
    mp = tmp_path / "map.yaml"
    mp.write_text("scale: 0.01\nparts:\n  upper_arm_r: Bip01_R_UpperArm\n"
                  "  forearm_r: {joint: Bip01_R_Forearm}\n  thigh_l: null\n")
    m = B.load_bvh_map(mp)
    poses = B.bvh_to_poses(clip, body, m, ground=False, centre=False)
    sh = np.array([0.20, -0.095, 1.42])
    np.testing.assert_allclose(_marker(body, poses[1], "hand_r"), sh + [0, 0, 0.67], atol=1e-9)
    np.testing.assert_allclose(poses[2].R_local[body.index["thigh_l"]], np.eye(3), atol=1e-12)


@pytest.mark.parametrize("yaml_text,match", [
    ("parts:\n  elbow: X\n", "unknown part 'elbow'"),
    ("up: w\n", "up"),
    ("up: y\nforward: -y\n", "must be different axes"),
    ("scale: -1\n", "scale"),
])
def test_bad_name_maps_are_config_errors(tmp_path, yaml_text, match):
    p = tmp_path / "map.yaml"
    p.write_text(yaml_text)
    with pytest.raises(InputError, match=match):
        B.load_bvh_map(p)


@pytest.mark.parametrize("mutate,match", [
    (lambda t: t.replace("HIERARCHY", "HIERARCH"), "line 1: expected 'HIERARCHY'"),
    (lambda t: t.replace("Zposition", "Wposition"), "unknown channel 'Wposition'"),
    (lambda t: t.replace("Frames: 4", "Frames: 5"), "5 frames of 33 channels announced, only 4"),
    (lambda t: t.replace("Frame Time: 0.1", "Frame Time: 0"), "Frame Time: expected a positive"),
    (lambda t: t.replace("OFFSET 9 0 0", "OFFSET 9 zero 0"), "expected a number, got 'zero'"),
    (lambda t: t + " 1.0\n", "more values than"),
    (lambda t: t.replace("JOINT LeftLeg", "JOINT LeftUpLeg"), "appears twice"),
])
def test_malformed_files_raise_one_line_input_errors(mutate, match):
    with pytest.raises(InputError, match=match) as exc:
        B.parse_bvh(mutate(_text()), "bad.bvh")
    assert "\n" not in str(exc.value) and str(exc.value).startswith("bad.bvh")


def test_missing_file_and_unscalable_file(body, tmp_path):
    with pytest.raises(InputError, match="file not found"):
        B.load_bvh(tmp_path / "none.bvh")
    text = _text().replace("RightUpLeg", "RUL")
    with pytest.raises(InputError, match="cannot scale"):
        B.bvh_to_poses(B.parse_bvh(text, "x.bvh"), body)
