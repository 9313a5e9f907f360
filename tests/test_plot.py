"""Plots: a PNG of the requested size, with and without truth; the errors it reports."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mvtrack.body import default_body_path
from mvtrack.cli import main
from mvtrack.errors import InputError
from mvtrack.kinematics import apply_increment, forward_kinematics, rest_pose
from mvtrack.plot import plot_poses, pose_errors, pose_series
from mvtrack.posefile import PoseFrame, write_poses


def motion(body, n, seed):
    rng = np.random.default_rng(seed)
    pose = rest_pose(body)
    out = []
    for i in range(n):
        pose = apply_increment(body, pose, rng.normal(0.0, 0.05, body.layout.n))
        out.append(PoseFrame.from_T(i, i / 30.0, "lost" if 10 <= i < 14 else "ok", body,
                                    forward_kinematics(body, pose)))
    return out


def shifted(body, frames, dz):
    out = []
    for f in frames:
        T = f.T_array(body).copy()
        T[:, 2, 3] += dz
        out.append(PoseFrame.from_T(f.frame, f.time, "ok", body, T))
    return out


def test_plot_png_size(tmp_path, body):
    path = tmp_path / "angles.png"
    summary = plot_poses(body, motion(body, 30, 1), path, size=(900, 700))
    img = cv2.imread(str(path))
    assert img.shape == (700, 900, 3)
    assert summary == {"frames": 30}
    assert img.std() > 10  # something was drawn


def test_plot_with_truth(tmp_path, body):
    est = motion(body, 25, 2)
    truth = shifted(body, est, -0.02)  # every part 20 mm lower, same orientations
    path = tmp_path / "err.png"
    summary = plot_poses(body, est, path, truth=truth, size=(1200, 1000))
    assert cv2.imread(str(path)).shape == (1000, 1200, 3)
    assert summary["mean_position_mm"] == pytest.approx(20.0, abs=1e-6)
    assert summary["mean_rotation_deg"] == pytest.approx(0.0, abs=1e-4)


def test_pose_errors_by_frame(body):
    est = pose_series(body, motion(body, 6, 3))
    tru = pose_series(body, shifted(body, motion(body, 6, 3)[2:], 0.005))
    err = pose_errors(est, tru)
    assert list(err["frames"]) == [2, 3, 4, 5]
    np.testing.assert_allclose(err["position_mm"], 5.0, atol=1e-6)


def test_plot_no_frames(tmp_path, body):
    with pytest.raises(InputError, match=r"^p: no frames to plot$"):
        plot_poses(body, [], tmp_path / "x.png", source="p")
    assert not (tmp_path / "x.png").exists()


def test_plot_command(tmp_path, body):
    est = motion(body, 12, 4)
    write_poses(est, tmp_path / "p.jsonl")
    write_poses(shifted(body, est, 0.01), tmp_path / "t.jsonl")
    out = tmp_path / "plot.png"
    text = (tmp_path / "p.jsonl").read_text()
    r = CliRunner().invoke(main, ["-q", "plot", "-", "--truth", str(tmp_path / "t.jsonl"), "--body",
                                  default_body_path(), "--size", "800x600", "-o", str(out)], input=text)
    assert r.exit_code == 0, r.output
    assert cv2.imread(str(out)).shape == (600, 800, 3)
    r = CliRunner().invoke(main, ["plot", str(tmp_path / "p.jsonl"), "--body", default_body_path(),
                                  "--size", "80x60", "-o", str(out)])
    assert r.exit_code == 2 and "expected WIDTHxHEIGHT in pixels" in r.output
