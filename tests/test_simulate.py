"""mvtrack simulate: files, truth round trip, silhouettes against the region renderer."""

from __future__ import annotations

import filecmp
import os

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mvtrack import motions as M
from mvtrack import simulate as S
from mvtrack import textures as T
from mvtrack.body import load_body
from mvtrack.cli import main
from mvtrack.kinematics import forward_kinematics
from mvtrack.posefile import read_poses, write_poses
from mvtrack.render import Renderer
from mvtrack.rig import load_rig
from mvtrack.video import open_video

SMALL = (96, 72)


def _opts(**kw):
    base = dict(motion="punch", n_frames=4, fps=30.0, size=SMALL, calibration="none", noise=0.0,
                codec="ffv1", appearance=S.Appearance(background="plain"), save_labels=True)
    base.update(kw)
    return S.SimOptions(**base)


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("plain")
    res = S.simulate(out, _opts())
    return out, res


def _frames(rig, out, stem="video"):
    paths = S._video_paths(str(out), rig, stem)
    with open_video(rig, paths if len(paths) > 1 else paths[0]) as src:
        return [views for views in src]


def test_writes_the_recording_and_truth(plain_run):
    out, res = plain_run
    for name in ("rig.yaml", "rig_uncalibrated.yaml", "body.yaml", "video.avi", "truth.jsonl", "init.jsonl",
                 "guess.yaml", "simulation.yaml", "meshes/abdomen.ply", "background.avi"):
        assert os.path.isfile(out / name), name
    rig = load_rig(out / "rig.yaml")
    assert rig.layout.kind == "quad" and len(rig.cameras) == 4 and rig.cameras[0].size == SMALL
    assert not load_rig(out / "rig_uncalibrated.yaml", require_calibration=False).calibrated
    assert len(_frames(rig, out)) == res.n_frames == 4
    empty = _frames(rig, out, "background")
    assert len(empty) == S.DEFAULT_BACKGROUND_FRAMES
    assert all(np.all(v == [0, 255, 0]) for v in empty[0])  # plain background, no subject, no noise


def test_truth_round_trips_and_init_is_frame_0(plain_run, tmp_path):
    out, res = plain_run
    body = load_body(out / "body.yaml")
    truth = read_poses(out / "truth.jsonl")
    assert [f.frame for f in truth] == [0, 1, 2, 3]
    assert truth[1].time == pytest.approx(1 / 30.0)
    # the same poses as the motion itself (same seed stream)
    rng = np.random.default_rng(np.random.SeedSequence(0).spawn(4)[0])
    poses = M.punch(body, 4, 30.0, rng)
    centre = np.mean([c.t_world_cam[:2] for c in res.rig.cameras], axis=0)  # the ring's centre
    poses = M.yaw_poses(body, poses, 0.0, (0, 0), centre)
    for f, p in zip(truth, poses):
        np.testing.assert_allclose(f.T_array(body), forward_kinematics(body, p), atol=1e-9)
    write_poses(truth, tmp_path / "again.jsonl")
    again = read_poses(tmp_path / "again.jsonl")
    for a, b in zip(truth, again):
        np.testing.assert_allclose(a.T_array(body), b.T_array(body), atol=1e-10)
    init = read_poses(out / "init.jsonl")
    assert len(init) == 1
    np.testing.assert_array_equal(init[0].T_array(body), truth[0].T_array(body))


def test_simulated_silhouette_is_the_region_renderers_foreground(plain_run):
    """The simulator and the tracker see the same geometry."""
    out, res = plain_run
    rig = load_rig(out / "rig.yaml")
    body = load_body(out / "body.yaml")
    truth = read_poses(out / "truth.jsonl")
    renderer = Renderer(body, rig.cameras)
    green = np.array([0, 255, 0], np.uint8)
    for f, views in zip(truth, _frames(rig, out)):
        T_ = f.T_array(body)
        for i, (cam, img) in enumerate(zip(rig.cameras, views)):
            labels, _ = renderer.render(T_, i)
            fg_video = np.any(img != green, axis=2)
            assert labels.any()
            np.testing.assert_array_equal(fg_video, labels > 0)
            stored = cv2.imread(str(out / "labels" / cam.name / f"{f.frame:06d}.png"), cv2.IMREAD_UNCHANGED)
            np.testing.assert_array_equal(stored, labels)


def test_same_seed_same_files_other_seed_other_video(plain_run, tmp_path):
    out, _ = plain_run
    again = tmp_path / "again"
    S.simulate(again, _opts())
    for name in ("rig.yaml", "body.yaml", "truth.jsonl", "init.jsonl", "video.avi", "labels/cam2/000003.png"):
        assert filecmp.cmp(out / name, again / name, shallow=False), name
    other = tmp_path / "other"
    S.simulate(other, _opts(seed=1))
    rig = load_rig(out / "rig.yaml")
    a, b = _frames(rig, out), _frames(rig, other)
    assert any(np.any(x != y) for x, y in zip(a[0], b[0]))


def test_room_and_textures_give_gradients_for_optical_flow(tmp_path):
    res = S.simulate(tmp_path, _opts(motion="walk", n_frames=1, size=(160, 120),
                                     appearance=S.Appearance(), noise=0.0))
    rig = res.rig
    views = _frames(rig, tmp_path)[0]
    labels = cv2.imread(str(tmp_path / "labels" / "cam1" / "000000.png"), cv2.IMREAD_UNCHANGED)
    grey = cv2.cvtColor(views[0], cv2.COLOR_BGR2GRAY).astype(float)
    gx = cv2.Sobel(grey, cv2.CV_64F, 1, 0, ksize=3) / 8
    gy = cv2.Sobel(grey, cv2.CV_64F, 0, 1, ksize=3) / 8
    g = np.hypot(gx, gy)
    inner = cv2.erode((labels > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert inner.sum() > 200
    assert np.mean(g[inner] > 4.0) > 0.3  # textured clothing: strong gradients on most of the body
    bg = labels == 0
    assert grey[bg].std() > 8.0  # a textured room, not a flat backdrop


def test_distorted_cameras_show_what_the_lens_model_projects(tmp_path):
    dist = (-0.25, 0.08, 0.0, 0.0, 0.0)
    res = S.simulate(tmp_path, _opts(n_frames=1, size=(160, 120), dist=dist, fov=70.0))
    body = load_body(tmp_path / "body.yaml")
    T_ = read_poses(tmp_path / "truth.jsonl")[0].T_array(body)
    verts = M.world_vertices(body, T_[None])[0]
    for cam in res.rig.cameras:
        labels = cv2.imread(str(tmp_path / "labels" / cam.name / "000000.png"), cv2.IMREAD_UNCHANGED)
        v, u = np.nonzero(labels)
        uv, z = cam.project(verts)
        assert np.all(z > 0)
        # the silhouette's extent matches the distorted projection of the mesh
        np.testing.assert_allclose([u.min(), u.max(), v.min(), v.max()],
                                   [uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()], atol=1.5)


def test_motion_blur_smears_moving_edges_only(body):
    rig = S.ring_rig(4, size=SMALL)
    scene = S.Scene(body, rig.cameras, S.Appearance(background="plain"), np.random.default_rng(0))
    poses = M.kick(body, 70, 60.0, np.random.default_rng(0))
    f = 66  # the front kick's snap: the foot at ~10 m/s
    sharp, lab = scene.view(0, S.subframe_poses(body, poses, f, 1))
    blurred, lab_b = scene.view(0, S.subframe_poses(body, poses, f, 5))
    np.testing.assert_array_equal(lab, lab_b)  # labels: the pose at the frame time
    diff = np.abs(sharp - blurred).sum(axis=2)
    green = np.all(sharp == S.PLAIN_BACKGROUND, axis=2) & np.all(blurred == S.PLAIN_BACKGROUND, axis=2)
    assert diff.max() > 0.3  # the kicking leg is smeared
    assert green.any() and np.all(diff[green] == 0)  # the static background is not


def test_cameras_from_a_rig_file_and_separate_videos(plain_run, tmp_path):
    out, _ = plain_run
    res = S.simulate(tmp_path, _opts(rig=str(out / "rig.yaml"), layout="separate", save_labels=False))
    rig = load_rig(tmp_path / "rig.yaml")
    src = load_rig(out / "rig.yaml")
    assert rig.layout.kind == "separate"
    for a, b in zip(rig.cameras, src.cameras):
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.t_world_cam, b.t_world_cam)
    assert all(os.path.isfile(tmp_path / f"video_{c.name}.avi") for c in rig.cameras)
    assert len(_frames(rig, tmp_path)) == res.n_frames


def test_calibration_recording_and_target(tmp_path):
    from mvtrack.targets import load_target

    res = S.simulate(tmp_path, _opts(n_frames=1, calibration="chessboard", calib_frames=3, save_labels=False))
    tgt = load_target(tmp_path / "target.yaml")
    assert tgt.kind == "chessboard"
    assert res.calib_frames == 3
    assert len(_frames(res.rig, tmp_path, "calib")) == 3


def test_ring_rig_geometry():
    rig = S.ring_rig(4, radius=4.0, height=1.5, size=(320, 240), fov_deg=56.0)
    assert rig.layout.tiles == ("cam1", "cam2", "cam3", "cam4")
    c1 = rig.cameras[0]
    np.testing.assert_allclose(c1.t_world_cam, [4.0, 0.0, 1.5])
    uv, z = c1.project(np.array([S.LOOK_AT]))
    np.testing.assert_allclose(uv[0], [159.5, 119.5], atol=1e-9)  # looks at the volume centre
    assert 2 * np.degrees(np.arctan(160 / c1.fx)) == pytest.approx(56.0)
    with pytest.raises(Exception, match="quad needs 4"):
        S.ring_rig(3, layout="quad")


def test_image_texture_wraps_the_image_round_the_part(tmp_path):
    img = np.zeros((20, 40, 3), np.uint8)
    img[:, :20] = (255, 0, 0)  # left half blue (BGR), right half red
    img[:, 20:] = (0, 0, 255)
    cv2.imwrite(str(tmp_path / "t.png"), img)
    tx = T.image_texture(tmp_path / "t.png", scale=0.5)
    # angle -pi/2 (the -y side) -> u = 1/4 of the width (blue); +pi/2 -> 3/4 (red)
    col = tx(np.array([[0.0, -0.1, 0.05], [0.0, 0.1, 0.05]]))
    np.testing.assert_allclose(col, [[1, 0, 0], [0, 0, 1]])
    with pytest.raises(Exception, match="cannot read the texture image"):
        T.image_texture(tmp_path / "missing.png")


def test_textures_are_seeded_and_live_in_the_part_frame(body):
    a = T.outfit(body, np.random.default_rng(5))
    b = T.outfit(body, np.random.default_rng(5))
    c = T.outfit(body, np.random.default_rng(6))
    p = np.random.default_rng(0).normal(scale=0.1, size=(500, 3))
    for ta, tb in zip(a, b):
        np.testing.assert_array_equal(ta(p), tb(p))
    assert any(np.abs(ta(p) - tc(p)).max() > 0.1 for ta, tc in zip(a, c))
    col = a[body.index["chest"]](p)
    assert col.shape == (500, 3) and col.min() >= 0 and col.max() <= 1
    # detail finer than a pixel fades out instead of aliasing
    far = a[body.index["chest"]](p, footprint=np.full(500, 1.0))
    assert far.std(axis=0).max() < col.std(axis=0).max()


def test_cli_simulate_arm_lift_and_errors(tmp_path):
    runner = CliRunner()
    out = tmp_path / "arm"
    r = runner.invoke(main, ["-q", "simulate", "-o", str(out), "--motion", "arm_lift", "--frames", "3",
                             "--size", "64x48", "--calibration", "none", "--noise", "0"])
    assert r.exit_code == 0, r.output
    assert "arm_lift, 3 frames at 30 fps" in r.output and "video.avi" in r.output
    body = load_body(out / "body.yaml")
    assert body.layout.labels == ["upper_arm_r.ry", "forearm_r.ry"]  # the paper's 3.2 model
    r = runner.invoke(main, ["simulate", "-o", str(tmp_path / "x"), "--motion", "dance"])
    assert r.exit_code == 3
    assert "unknown motion 'dance'" in r.output and "Traceback" not in r.output
    r = runner.invoke(main, ["simulate", "-o", str(tmp_path / "x"), "--size", "big"])
    assert r.exit_code == 2


#: A minimal BVH: hips, legs with the body's lengths (cm), 4 frames at 10 frames/s.
CLIP_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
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
}
MOTION
Frames: 4
Frame Time: 0.1
0 88 0 0 0 0 0 0 0 0 0 0 0 0 0
0 88 5 0 0 10 0 -20 0 0 30 0 0 0 0
0 88 10 0 0 20 0 -40 0 0 60 0 0 0 0
0 88 15 0 0 30 0 -20 0 0 30 0 0 0 0
"""


def test_cli_simulates_a_bvh_file(tmp_path):
    path = tmp_path / "clip.bvh"
    path.write_text(CLIP_BVH)
    runner = CliRunner()
    r = runner.invoke(main, ["-q", "simulate", "-o", str(tmp_path / "b"), "--motion", str(path),
                             "--fps", "20", "--size", "64x48", "--calibration", "none"])
    assert r.exit_code == 0, r.output
    assert len(read_poses(tmp_path / "b" / "truth.jsonl")) == 7  # 0.3 s at 20 frames/s


@pytest.mark.slow
@pytest.mark.parametrize("board", ["chessboard", "charuco"])
def test_calibrate_recovers_the_simulated_world(tmp_path, board):
    """The calibration recording is what mvtrack calibrate reads; its floor board is the world
    (the ChArUco board too: in 320x240 views its markers are found only upscaled, and the board
    the simulator shows is one they are found on)."""
    S.simulate(tmp_path, _opts(n_frames=1, size=(320, 240), calibration=board, calib_frames=24,
                               noise=1.0, seed=3, save_labels=False))
    r = CliRunner().invoke(main, ["-q", "calibrate", str(tmp_path / "rig_uncalibrated.yaml"),
                                  str(tmp_path / "calib.avi"), "--target", str(tmp_path / "target.yaml"),
                                  "-o", str(tmp_path / "calibrated.yaml"), "--floor", "--reference-frame", "0"])
    assert r.exit_code == 0, r.output
    truth = load_rig(tmp_path / "rig.yaml")
    got = load_rig(tmp_path / "calibrated.yaml")
    for a, b in zip(truth.cameras, got.cameras):
        assert np.linalg.norm(a.t_world_cam - b.t_world_cam) < 0.03, a.name
        cos = (np.trace(a.R_world_cam.T @ b.R_world_cam) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.5, a.name
        assert b.fx == pytest.approx(a.fx, rel=0.01)
