"""Exports read back by independent libraries: BVH (bvhio), TRC (trc-data-reader), C3D (ezc3d)."""

from __future__ import annotations

import csv
import io
import warnings

import ezc3d  # independent C3D reader (the writer is the c3d package)
import numpy as np
import pytest
import trc  # trc-data-reader: independent TRC reader
from click.testing import CliRunner

from mvtrack.cli import main
from mvtrack.errors import InputError
from mvtrack.export import (EulerUnwrapper, axis_matrix, bvh_joint_order, csv_header, end_site,
                            euler_angles, joint_angles, marker_names, write_bvh, write_c3d,
                            write_csv, write_trc)
from mvtrack.kinematics import apply_increment, forward_kinematics, markers_world, rest_pose
from mvtrack.posefile import PoseFrame, write_poses
from mvtrack.rotations import euler_to_matrix, exp_so3

with warnings.catch_warnings():
    warnings.simplefilter("ignore", PendingDeprecationWarning)  # bvhio's "import glm"
    import bvhio  # independent BVH reader

FPS = 25.0


def random_motion(body, n, seed, step=0.25):
    """n poses of the default body, random increments (rad, m) from rest; seeded."""
    rng = np.random.default_rng(seed)
    pose = rest_pose(body)
    out = []
    for _ in range(n):
        pose = apply_increment(body, pose, rng.normal(0.0, step, body.layout.n))
        out.append(forward_kinematics(body, pose))
    return out


def frames_of(body, Ts, status=None, first=0):
    status = status or {}
    return [PoseFrame.from_T(first + i, (first + i) / FPS, status.get(first + i, "ok"), body, T)
            for i, T in enumerate(Ts)]


# ---- BVH -------------------------------------------------------------------------------------
@pytest.mark.parametrize("up,units,order", [("y", "cm", "zxy"), ("z", "m", "xyz"), ("y", "mm", "yzx")])
def test_bvh_roundtrip_bvhio(tmp_path, body, up, units, order):
    Ts = random_motion(body, 40, seed=7)
    path = tmp_path / "motion.bvh"
    assert write_bvh(path, body, frames_of(body, Ts), FPS, up=up, units=units, order=order) == 40
    scale = {"m": 1.0, "cm": 100.0, "mm": 1000.0}[units]
    C = axis_matrix(up)

    raw = bvhio.readAsBvh(str(path))
    assert raw.FrameCount == 40
    assert raw.FrameTime == pytest.approx(1.0 / FPS)
    # End Sites at the distal markers (head top, hands, feet)
    ends = {j.Name: np.array(j.EndSite) for j, _, _ in raw.Root.layout() if not j.Children}
    assert sorted(ends) == sorted(["head", "forearm_r", "forearm_l", "shin_r", "shin_l"])
    for name, e in ends.items():
        np.testing.assert_allclose(e, C @ end_site(body, body.index[name]) * scale, atol=1e-5)
    np.testing.assert_allclose(end_site(body, body.index["head"]), body.parts[body.index["head"]].markers["head_top"])

    h = bvhio.readAsHierarchy(str(path))
    names = [j.Name for j, _, _ in h.layout()]
    assert sorted(names) == sorted(body.names)
    worst = 0.0
    for i, T in enumerate(Ts):
        h.loadPose(i)
        for j, _, _ in h.layout():
            p_bvh = np.array(j.PositionWorld, float) / scale
            p_fk = C @ T[body.index[j.Name], :3, 3]
            worst = max(worst, float(np.abs(p_bvh - p_fk).max()))
    assert worst < 1e-3, f"joint positions differ by {worst * 1000:.3f} mm"


def test_bvh_channels_and_rest(tmp_path, body):
    path = tmp_path / "rest.bvh"
    write_bvh(path, body, frames_of(body, [forward_kinematics(body, rest_pose(body))]), 30.0)
    text = path.read_text()
    lines = text.splitlines()
    assert lines[:5] == ["HIERARCHY", "ROOT abdomen", "{", "  OFFSET 0.000000 0.000000 0.000000",
                         "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    assert "Frames: 1" in lines and "Frame Time: 0.03333333" in lines
    # rest pose: root at its rest height (y up, cm), every angle zero
    vals = [float(v) for v in lines[-1].split()]
    assert len(vals) == 6 + 3 * (len(body.parts) - 1)
    np.testing.assert_allclose(vals[:3], [0.0, body.parts[0].joint[2] * 100, 0.0], atol=1e-9)
    np.testing.assert_allclose(vals[3:], 0.0, atol=1e-9)
    # chest offset: 0.13 m up -> +y in cm
    assert "    OFFSET 0.000000 13.000000 0.000000" in lines
    assert text.count("CHANNELS 3 Zrotation Xrotation Yrotation") == len(body.parts) - 1
    # the channel order of the motion lines is the hierarchy's depth-first order
    joint_lines = [ln.split()[1] for ln in lines if ln.strip().startswith(("ROOT", "JOINT"))]
    assert joint_lines == [body.names[j] for j in bvh_joint_order(body)]


def test_bvh_missing_frames_repeat_previous(tmp_path, body):
    Ts = random_motion(body, 3, seed=1)
    frames = frames_of(body, Ts)
    frames[2].frame = 5  # frames 0, 1, 5: frames 2..4 are missing
    path = tmp_path / "gap.bvh"
    assert write_bvh(path, body, frames, FPS) == 6
    motion = path.read_text().split("Frame Time:")[1].splitlines()[1:]
    assert len(motion) == 6
    assert motion[2] == motion[1] == motion[3] == motion[4] != motion[5]


def test_euler_unwrapper_continuous():
    # a rotation about z turning through 3 full turns, tilted a little
    unwrap = EulerUnwrapper()
    prev = None
    for t in np.linspace(0, 6 * np.pi, 400):
        R = exp_so3([0, 0, t]) @ exp_so3([0.3, 0.2, 0])
        a = unwrap(euler_angles(R, "zxy"))
        np.testing.assert_allclose(euler_to_matrix(a, "zxy"), R, atol=1e-9)
        if prev is not None:
            assert np.abs(a - prev).max() < 0.1
        prev = a
    assert prev[0] > 5 * np.pi  # kept turning instead of wrapping to [-pi, pi]


def test_wrong_body_is_an_error(tmp_path, body):
    Ts = random_motion(body, 2, seed=2)
    Ts[1][body.index["head"], 2, 3] += 0.05  # head 5 cm off its joint
    with pytest.raises(InputError) as e:
        write_bvh(tmp_path / "x.bvh", body, frames_of(body, Ts), FPS, source="p.jsonl")
    assert str(e.value) == ("p.jsonl: frame 1: the part positions do not fit the joints of body "
                            "'default-12' (off by 50.0 mm): wrong --body?")
    assert not (tmp_path / "x.bvh").exists()


def test_frames_must_increase(tmp_path, body):
    frames = frames_of(body, random_motion(body, 2, seed=3))
    frames[1].frame = 0
    with pytest.raises(InputError, match=r"^p: frame 0 after frame 0: frame numbers must increase$"):
        write_trc(tmp_path / "x.trc", body, frames, FPS, source="p")


def test_no_frames(tmp_path, body):
    with pytest.raises(InputError, match=r"^p: no frames to export$"):
        write_c3d(tmp_path / "x.c3d", body, [], FPS, source="p")


# ---- TRC -------------------------------------------------------------------------------------
def marker_truth(body, Ts, C=np.eye(3)):
    return [markers_world(body, T)[1] @ C.T * 1000.0 for T in Ts]


@pytest.mark.parametrize("up", ["z", "y"])
def test_trc_roundtrip(tmp_path, body, up):
    Ts = random_motion(body, 8, seed=11)
    frames = frames_of(body, Ts, status={12: "lost"}, first=10)
    del frames[5]  # frame 15 missing from the pose file
    path = tmp_path / "markers.trc"
    assert write_trc(path, body, frames, FPS, up=up) == 8
    data = trc.TRCData()
    data.load(str(path))
    names = marker_names(body)
    assert data["Markers"] == names
    assert data["NumFrames"] == 8 and data["NumMarkers"] == len(names)
    assert data["Units"] == "mm" and data["DataRate"] == FPS
    assert data["Frame#"] == list(range(11, 19))           # TRC counts frames from 1
    np.testing.assert_allclose(data["Time"], np.arange(10, 18) / FPS, atol=1e-6)
    truth = marker_truth(body, Ts, axis_matrix(up))
    for i, fno in enumerate(range(11, 19)):
        time, rows = data[fno]
        got = np.array(rows, float)
        if fno - 1 in (12, 15):
            assert np.isnan(got).all()
        else:
            np.testing.assert_allclose(got, truth[i], atol=1e-3)
    # gaps are empty fields, not zeros or NaN text
    lines = path.read_text().splitlines()
    gap = lines[6 + 2].split("\t")
    assert gap[:2] == ["13", f"{12 / FPS:.6f}"] and gap[2:] == [""] * (3 * len(names))


# ---- C3D ------------------------------------------------------------------------------------------
def test_c3d_roundtrip_ezc3d(tmp_path, body):
    Ts = random_motion(body, 6, seed=5)
    frames = frames_of(body, Ts, status={3: "diverged"}, first=2)
    path = tmp_path / "markers.c3d"
    assert write_c3d(path, body, frames, FPS) == 6
    c = ezc3d.c3d(str(path))
    names = marker_names(body)
    assert c["parameters"]["POINT"]["LABELS"]["value"] == names
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(FPS)
    assert c["parameters"]["POINT"]["UNITS"]["value"][0].strip() == "mm"
    assert c["header"]["points"]["first_frame"] == 2        # ezc3d: 0-based
    pts = c["data"]["points"]                               # (4, M, frames)
    res = c["data"]["meta_points"]["residuals"]             # (1, M, frames)
    assert pts.shape == (4, len(names), 6)
    truth = marker_truth(body, Ts)
    for i in range(6):
        if i + 2 == 3:
            assert np.isnan(pts[:3, :, i]).all() and (res[0, :, i] == -1).all()
        else:
            np.testing.assert_allclose(pts[:3, :, i].T, truth[i], atol=1e-3 * 2)  # float32 in mm
            assert (res[0, :, i] >= 0).all()


# ---- CSV --------------------------------------------------------------------------------------------
def test_csv_header_and_values(tmp_path, body):
    Ts = random_motion(body, 5, seed=9, step=0.6)
    path = tmp_path / "poses.csv"
    write_csv(path, body, frames_of(body, Ts, status={2: "lost"}), FPS)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header == csv_header(body)
    assert header[:9] == ["frame", "time", "status", "abdomen_x_m", "abdomen_y_m", "abdomen_z_m",
                          "abdomen_rx_deg", "abdomen_ry_deg", "abdomen_rz_deg"]
    assert len(rows) == 6 and [r[2] for r in rows[1:]] == ["ok", "ok", "lost", "ok", "ok"]
    for i, row in enumerate(rows[1:]):
        assert int(row[0]) == i and float(row[1]) == pytest.approx(i / FPS)
        vals = np.array(row[3:], float).reshape(len(body.parts), 6)
        T = Ts[i]
        np.testing.assert_allclose(vals[:, :3], T[:, :3, 3], atol=1e-6)
        for j in range(len(body.parts)):
            R_local = T[j, :3, :3] if body.parent_index[j] < 0 else \
                T[body.parent_index[j], :3, :3].T @ T[j, :3, :3]
            np.testing.assert_allclose(euler_to_matrix(np.radians(vals[j, 3:]), "xyz"), R_local, atol=1e-5)


def test_joint_angles_rest_zero(body):
    np.testing.assert_allclose(joint_angles(body, forward_kinematics(body, rest_pose(body))), 0.0, atol=1e-12)


# ---- CLI -----------------------------------------------------------------------------------------
def test_cli_export_from_stdin(tmp_path, body):
    Ts = random_motion(body, 4, seed=4)
    buf = io.StringIO()
    for f in frames_of(body, Ts):
        buf.write(f.to_json() + "\n")
    out = tmp_path / "m.bvh"
    from mvtrack.body import default_body_path

    r = CliRunner().invoke(main, ["-q", "export", "bvh", "-", "--body", default_body_path(), "-o", str(out)],
                           input=buf.getvalue())
    assert r.exit_code == 0, r.output
    text = out.read_text()
    assert "Frames: 4" in text and f"Frame Time: {1 / FPS:.8f}" in text  # fps from the pose times
    # to stdout, TRC
    r = CliRunner().invoke(main, ["-q", "export", "trc", "-", "--body", default_body_path(), "--fps", "50",
                                  "-o", "-"], input=buf.getvalue())
    assert r.exit_code == 0
    assert r.output.splitlines()[2].split("\t")[:3] == ["50", "50", "4"]


def test_cli_export_errors(tmp_path, body):
    from mvtrack.body import default_body_path

    one = tmp_path / "one.jsonl"
    write_poses(frames_of(body, random_motion(body, 1, seed=0)), one)
    r = CliRunner().invoke(main, ["export", "bvh", str(one), "--body", default_body_path(), "-o",
                                  str(tmp_path / "x.bvh")])
    assert r.exit_code == 2 and "cannot tell the frame rate from the poses: give --fps or --rig" in r.output
    r = CliRunner().invoke(main, ["export", "csv", str(one), "--body", default_body_path(), "--up", "y",
                                  "-o", str(tmp_path / "x.csv")])
    assert r.exit_code == 2
    missing = tmp_path / "missing.jsonl"
    r = CliRunner().invoke(main, ["export", "c3d", str(missing), "--body", default_body_path(), "--fps", "30",
                                  "-o", str(tmp_path / "x.c3d")])
    assert r.exit_code == 3
    assert r.output.strip().splitlines()[-1] == f"mvtrack export: error: {missing}: file not found"
    assert not (tmp_path / "x.c3d").exists()
