"""mvtrack evaluate: errors against known offsets, loss detection, CLI outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from mvtrack.body import default_body_path
from mvtrack.cli import main
from mvtrack.errors import InputError
from mvtrack.evaluate import distal_markers, evaluate
from mvtrack.kinematics import apply_increment, forward_kinematics, rest_pose
from mvtrack.posefile import PoseFrame, write_poses
from mvtrack.rotations import rot_x


def frames_of(body, Ts, status="ok"):
    return [PoseFrame.from_T(i, i / 30, status, body, T) for i, T in enumerate(Ts)]


def test_identical_poses_have_zero_error(body):
    T = forward_kinematics(body, rest_pose(body))
    ev = evaluate(body, frames_of(body, [T] * 3), frames_of(body, [T] * 3))
    s = ev.summary()
    assert s["joint_mean_mm"] == 0 and s["marker_max_mm"] == 0
    assert s["frames_until_loss"] == 3 and s["first_lost_frame"] is None
    assert all(d["angle_max_deg"] < 1e-4 for d in s["parts"].values())


def test_known_offsets(body):
    T = forward_kinematics(body, rest_pose(body))
    shifted = T.copy()
    shifted[:, :3, 3] += [0.0, 0.03, 0.04]        # 50 mm everywhere
    rotated = T.copy()
    j = body.index["head"]
    rotated[j, :3, :3] = rot_x(np.deg2rad(10)) @ T[j, :3, :3]
    far = T.copy()
    far[:, :3, 3] += [0.2, 0, 0]
    est = frames_of(body, [shifted, rotated, far, T])
    ev = evaluate(body, est, frames_of(body, [T] * 4), threshold=0.1)
    f0, f1, f2, f3 = ev.frames
    assert f0.joint_mean_mm == pytest.approx(50.0) and f0.marker_max_mm == pytest.approx(50.0)
    assert f1.joint_mean_mm == pytest.approx(0.0, abs=1e-9)
    assert f1.angle_deg[j] == pytest.approx(10.0, abs=1e-6)
    assert np.delete(f1.angle_deg, j).max() < 1e-5
    assert f1.marker_max_mm == pytest.approx(2e3 * np.hypot(0.29, 0.0) * np.sin(np.deg2rad(5)), rel=1e-6)
    assert ev.first_lost == 2 and ev.frames_until_loss == 2
    s = ev.summary()
    assert s["lost_frames"] == 1
    assert s["joint_max_mm"] == pytest.approx(200.0)


def test_swing_and_twist_split_the_angle_about_the_part_axis(body):
    """A turn about the part's own z axis is all twist, one about x all swing; composed, each keeps
    its own angle (swing then twist in the part's frame), and the split agrees with scipy's."""
    from scipy.spatial.transform import Rotation

    from mvtrack.evaluate import swing_twist_deg
    from mvtrack.rotations import rot_z

    rng = np.random.default_rng(3)
    T = forward_kinematics(body, apply_increment(body, rest_pose(body), rng.normal(0, 0.4, body.layout.n)))
    R_true = T[:, :3, :3]
    P = len(R_true)
    cases = {"twist": (rot_z(np.deg2rad(70.0)), 0.0, 70.0), "swing": (rot_x(np.deg2rad(25.0)), 25.0, 0.0),
             "both": (rot_x(np.deg2rad(25.0)) @ rot_z(np.deg2rad(-130.0)), 25.0, 130.0),
             "half turn": (rot_z(np.pi), 0.0, 180.0)}
    for name, (E, swing_want, twist_want) in cases.items():
        R_est = R_true @ E                       # the error in each part's own frame
        swing, twist = swing_twist_deg(R_est, R_true)
        assert swing == pytest.approx(np.full(P, swing_want), abs=1e-6), name
        assert twist == pytest.approx(np.full(P, twist_want), abs=1e-6), name
    # random errors: the twist is the angle of scipy's twist factor (quaternion's w and z, renormalised)
    E = Rotation.random(P, random_state=5).as_matrix()
    swing, twist = swing_twist_deg(R_true @ E, R_true)
    q = Rotation.from_matrix(E).as_quat()        # x, y, z, w
    want = np.degrees(2 * np.arctan2(np.abs(q[:, 2]), np.abs(q[:, 3])))
    assert twist == pytest.approx(want, abs=1e-6)
    assert swing == pytest.approx(np.degrees(np.arccos(E[:, 2, 2])), abs=1e-6)
    # through evaluate: the summary's and the CSV rows' columns
    est = T.copy()
    j = body.index["forearm_l"]
    est[j, :3, :3] = R_true[j] @ rot_z(np.deg2rad(40.0))
    ev = evaluate(body, frames_of(body, [est]), frames_of(body, [T]))
    part = ev.summary()["parts"]["forearm_l"]
    assert part["twist_mean_deg"] == pytest.approx(40.0, abs=1e-6) and part["swing_mean_deg"] < 1e-5
    assert part["angle_mean_deg"] == pytest.approx(40.0, abs=1e-5)
    assert ev.rows()[0]["twist_forearm_l_deg"] == pytest.approx(40.0, abs=1e-6)
    assert ev.frames[0].joint_max_mm < 1e-9      # a twist moves no joint centre


def test_distal_markers_exclude_joint_markers(body):
    names = [m for m, _, _ in distal_markers(body)]
    assert "hand_r" in names and "foot_l" in names and "head_top" in names
    assert "shoulder_r" not in names and "knee_l" not in names


def test_no_common_frame_is_an_input_error(body):
    T = forward_kinematics(body, rest_pose(body))
    a = frames_of(body, [T])
    b = [PoseFrame.from_T(5, 0.1, "ok", body, T)]
    with pytest.raises(InputError, match="no frame in common"):
        evaluate(body, a, b)


def test_cli_table_json_csv_plot(body, tmp_path):
    rng = np.random.default_rng(0)
    Ts = [forward_kinematics(body, apply_increment(body, rest_pose(body), rng.normal(0, 0.1, body.layout.n)))
          for _ in range(5)]
    est = [T.copy() for T in Ts]
    for k, T in enumerate(est):
        T[:, :3, 3] += [0.01 * k, 0, 0]
    write_poses(frames_of(body, Ts), tmp_path / "truth.jsonl")
    write_poses(frames_of(body, est), tmp_path / "poses.jsonl")
    runner = CliRunner()
    args = ["evaluate", str(tmp_path / "poses.jsonl"), str(tmp_path / "truth.jsonl"), "--body", default_body_path()]
    res = runner.invoke(main, args + ["--csv", str(tmp_path / "e.csv"), "--plot", str(tmp_path / "e.png")])
    assert res.exit_code == 0, res.output
    assert "joint error (mm)      mean 20.0" in res.output
    assert "forearm_r" in res.output
    lines = (tmp_path / "e.csv").read_text().splitlines()
    assert len(lines) == 6 and lines[0].startswith("frame,status,joint_mean_mm")
    assert (tmp_path / "e.png").read_bytes()[:4] == b"\x89PNG"
    res = runner.invoke(main, args + ["--json", "--threshold", "0.025"])
    s = json.loads(res.output)
    assert s["joint_mean_mm"] == pytest.approx(20.0) and s["first_lost_frame"] == 3
    res = runner.invoke(main, args[:2] + [str(tmp_path / "missing.jsonl"), "--body", default_body_path()])
    assert res.exit_code == 3 and "missing.jsonl" in res.output
