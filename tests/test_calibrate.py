"""Calibration on simulated recordings with known cameras (calibsim), end to end and piece by piece.

Accuracy targets (issue 5): boards recover every camera centre within 5 mm at
4 m, focal lengths within 0.5 %, RMS reprojection error under 0.2 px with
lossless video; the object method, in one frame, the centre within 2 cm and
fx, fy within 1 %.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from mvtrack import boards, bundle, calibreport
from mvtrack import calibrate as cal
from mvtrack import calibsim
from mvtrack.camera import Camera, distort_normalized, look_at, project_cam
from mvtrack.cli import main
from mvtrack.errors import CalibrationError
from mvtrack.rig import Layout, Rig, load_rig, write_rig
from mvtrack.rotations import exp_so3, inv_T, make_T
from mvtrack.targets import (DEFAULT_BOX_COLORS_RGB, CharucoTarget, ChessboardTarget, box_object,
                             target_to_dict)
from mvtrack.video import VideoSink

#: Acceptance tolerances of the issue.
CENTRE_TOL_M = 0.005
FOCAL_TOL = 0.005
RMS_TOL_PX = 0.2
OBJECT_CENTRE_TOL_M = 0.02
#: Camera orientations (not an issue target; about 1 px of principal point).
ROTATION_TOL_DEG = 0.25
OBJECT_FOCAL_TOL = 0.01
#: Corner positions in the synthetic images agree with the projection of the true corners to this (px RMS).
RENDER_CORNER_TOL_PX = 0.06
#: Mild lens distortion of the simulated cameras [k1, k2, p1, p2, k3].
MILD_DIST = np.array([-0.06, 0.015, 0.0005, -0.0003, 0.0])
CHESS = ChessboardTarget((9, 6), 0.1)
CHARUCO = CharucoTarget((7, 5), 0.15, 0.105, "DICT_4X4_50")


def ring(n=4, radius=4.0, height=1.5, size=(640, 480), f=520.0, look=(0.0, 0.0, 0.9), dist=MILD_DIST,
         centred=False, kind="quad") -> Rig:
    """Cameras on a ring, each a little different (focal length, principal point, distortion)."""
    w, h = size
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        fi = f * (1 + 0.015 * i)
        dc = (0.0, 0.0) if centred else (3.0 * i - 4.0, 1.0 - 2.0 * i)
        K = np.array([[fi, 0, (w - 1) / 2 + dc[0]], [0, fi * 1.003, (h - 1) / 2 + dc[1]], [0, 0, 1]])
        cams.append(Camera(f"cam{i + 1}", size, K, np.asarray(dist) * (1 + 0.2 * i),
                           look_at(eye, np.asarray(look, float)), eye))
    tiles = tuple(c.name for c in cams) + (None,) * (4 - n)
    layout = Layout("quad", tiles) if kind == "quad" else Layout("separate")
    return Rig(30.0, layout, tuple(cams))


def bare(rig: Rig) -> Rig:
    """The rig as a user starts: names, sizes and tiles only."""
    return rig.with_cameras([Camera(c.name, c.size, calibrated=False) for c in rig.cameras])


def errors_vs_truth(calibrated: Rig, truth: Rig, T_truth_world: np.ndarray):
    """Per camera (centre error m, fx rel. error, fy rel. error); ``T_truth_world`` maps the
    calibrated world into the true world."""
    out = []
    for cc, ct in zip(calibrated.cameras, truth.cameras):
        T = T_truth_world @ cc.T_world_cam
        out.append((float(np.linalg.norm(T[:3, 3] - ct.t_world_cam)), cc.fx / ct.fx - 1, cc.fy / ct.fy - 1))
    return out


def assert_accurate(errs, reports, centre_tol=CENTRE_TOL_M, focal_tol=FOCAL_TOL, rms_tol=RMS_TOL_PX):
    for (dc, dfx, dfy), rep in zip(errs, reports):
        name = rep["camera"] if isinstance(rep, dict) else rep.name
        rms = rep["rms_px"] if isinstance(rep, dict) else rep.rms_px
        assert dc < centre_tol, f"{name}: centre off by {dc * 1000:.2f} mm"
        assert abs(dfx) < focal_tol and abs(dfy) < focal_tol, f"{name}: fx {dfx:+.4%} fy {dfy:+.4%}"
        assert rms < rms_tol, f"{name}: RMS {rms:.3f} px"


def write_recording(folder, rig, target, frames, kind="quad"):
    """Lossless video(s) + bare rig + target file; returns (rig path, video paths, target path)."""
    folder.mkdir(parents=True, exist_ok=True)
    if kind == "quad":
        videos = [str(folder / "calib.avi")]
    else:
        videos = [str(folder / f"{c.name}.avi") for c in rig.cameras]
    with VideoSink(rig, videos if kind != "quad" else videos[0], codec="ffv1") as sink:
        for views in frames:
            sink.write(views)
    write_rig(bare(rig), folder / "rig.yaml")
    (folder / "target.yaml").write_text(yaml.safe_dump(target_to_dict(target)))
    return str(folder / "rig.yaml"), videos, str(folder / "target.yaml")


def run_cli(args):
    res = CliRunner().invoke(main, ["-q"] + [str(a) for a in args])
    return res


# ---- pure pieces ------------------------------------------------------------------
def test_undistort_inverts_distortion():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.7, 0.7, (2000, 2))
    dist = np.array([-0.25, 0.08, 0.002, -0.001, -0.01])
    back = calibsim.undistort_normalized(distort_normalized(xy, dist), dist)
    assert np.abs(back - xy).max() < 1e-11


def test_rays_at_pixel_positions_project_back():
    cam = ring().cameras[2]
    rng = np.random.default_rng(1)
    u = rng.uniform(-0.5, cam.width - 0.5, 500)
    v = rng.uniform(-0.5, cam.height - 0.5, 500)
    rays = calibsim.rays_at(cam, u, v)
    uv = project_cam(cam.K, cam.dist, rays)
    assert np.abs(uv - np.stack([u, v], 1)).max() < 2e-4


def test_bundle_adjustment_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    prob = bundle._Problem(rng.integers(0, 2, 40), rng.integers(-1, 2, 40), rng.normal(size=(40, 3)) * 0.3,
                        rng.normal(size=(40, 2)), (0, 1, 2, 3), 8, 2, [3, 5], make_T(exp_so3([0.1, 0.2, 0.3]),
                                                                                     [0.1, 0, 0]), [], [])
    x = []
    for c in range(2):
        x += [500, 510, 320, 240, -0.1, 0.02, 0.001, -0.002] + list(rng.normal(size=3)) + [0.1, 0.2, 4.0]
    for f in range(2):
        x += list(rng.normal(size=3)) + list(rng.normal(size=3) * 0.1)
    x = np.array(x, float)
    J = bundle._jacobian(x, prob).toarray()
    Jn = np.zeros_like(J)
    for k in range(len(x)):
        h = 1e-6 * max(1.0, abs(x[k]))
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        Jn[:, k] = (bundle._residuals(xp, prob) - bundle._residuals(xm, prob)) / (2 * h)
    assert np.abs(J - Jn).max() < 1e-5 * np.abs(Jn).max()


def test_rotvec_to_matrix_matches_exp():
    rng = np.random.default_rng(2)
    r = np.vstack([rng.normal(size=(20, 3)), [[0, 0, 0], [1e-14, 0, 0]]])
    R = bundle.rotvec_to_matrix(r)
    for ri, Ri in zip(r, R):
        np.testing.assert_allclose(Ri, exp_so3(ri), atol=1e-12)


def _det(cam, frame, uv, sharp=1.0):
    return boards.Detection(cam, frame, np.arange(len(uv)), np.asarray(uv, float), sharp)


def test_select_views_rejects_blur_and_repeats_and_keeps_shared_frames():
    base = np.array([[100.0 + 10 * i, 100.0 + 7 * (i % 3)] for i in range(12)])
    dets = [_det(0, f, base + [40 * f, 0]) for f in range(6)]       # distinct views
    dets += [_det(0, 10 + k, base + [40 * 5 + 0.3 * k, 0]) for k in range(1, 4)]  # the last one, held still
    dets += [_det(0, 20, base + [0, 60], sharp=0.2)]                 # blurred
    # camera 1 sees frames 2 and 11; frame 11 repeats frame 5 in camera 0 but is shared
    dets += [_det(1, 2, base), _det(1, 11, base + [0, 40])]
    kept, rejected = cal.select_views(dets, 2)
    kept0 = sorted(d.frame for d in kept if d.camera == 0)
    assert rejected["blurred"] == 1 and rejected["duplicate"] == 3
    assert 20 not in kept0 and len(kept0) == 6
    # the still board keeps the frame the other camera sees too (11), not 5, 12 or 13
    assert 11 in kept0 and 5 not in kept0
    kept, rejected = cal.select_views(dets, 2, max_views=3)
    assert sum(d.camera == 0 for d in kept) == 3 and rejected["over_cap"] > 0


def test_chain_resolves_flips_of_symmetric_views():
    """Two cameras, three frames; camera 1's views of frames 1 and 2 are labelled turned by 180°."""
    target = ChessboardTarget((8, 6), 0.1)
    F = cal.board_flip(target)
    T_wc = {0: make_T(look_at(np.array([0, -3.0, 1.0]), np.zeros(3)), [0, -3.0, 1.0]),
            1: make_T(look_at(np.array([2.5, -2.0, 1.2]), np.zeros(3)), [2.5, -2.0, 1.2])}
    T_wb = {f: make_T(exp_so3([0.3 * f, 0.1, -0.2 * f]), [0.1 * f, 0.05, 0.2]) for f in range(3)}
    obs = {(c, f): inv_T(T_wc[c]) @ T_wb[f] for c in range(2) for f in range(3)}
    for f in (1, 2):
        obs[(1, f)] = obs[(1, f)] @ F  # what a turned labelling gives
    amb = set(obs)
    chain = cal.chain_extrinsics(obs, amb, 2, 0, 0, np.eye(4), F, 0.7, ["a", "b"])
    assert chain.flipped[(1, 1)] and chain.flipped[(1, 2)]
    assert not chain.flipped[(0, 1)] and not chain.flipped.get((1, 0), False)
    T_ref = T_wb[0]
    for c in range(2):
        np.testing.assert_allclose(chain.T_world_cam[c], inv_T(T_ref) @ T_wc[c], atol=1e-9)


def test_chain_names_a_camera_without_shared_frames():
    T = make_T(np.eye(3), [0, 0, 3.0])
    obs = {(0, 0): T, (0, 1): T, (1, 2): T}
    with pytest.raises(CalibrationError, match="camera b shares no frame with the other cameras"):
        cal.chain_extrinsics(obs, set(), 2, 0, 0, np.eye(4), np.eye(4), 1.0, ["a", "b"])


# ---- the simulator's images -----------------------------------------------------
@pytest.mark.parametrize("target", [CHESS, CHARUCO], ids=["chessboard", "charuco"])
def test_rendered_corners_are_where_the_cameras_project_them(target):
    rig = ring()
    rng = np.random.default_rng(5)
    poses = calibsim.board_poses(rig, target, 6, rng)
    errs = []
    for k, T in enumerate(poses):
        for i, cam in enumerate(rig.cameras):
            if not calibsim.board_sees_whole(cam, target, T):
                continue
            img = calibsim.render_board(cam, target, T, rng=rng)
            det = boards.detect_board(img, target, i, k)
            assert det is not None, f"board not found in frame {k}, {cam.name}"
            Tc = cam.T_cam_world @ T
            uv = project_cam(cam.K, cam.dist, target.points()[det.ids] @ Tc[:3, :3].T + Tc[:3, 3])
            errs.append(det.uv - uv)
    e = np.concatenate(errs)
    assert len(errs) >= 6
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < RENDER_CORNER_TOL_PX
    assert np.abs(e.mean(axis=0)).max() < 0.01, "no bias"


def test_small_charuco_views_are_searched_upscaled(monkeypatch):
    """320x240 views of the 150 mm ChArUco board: its markers are a few pixels wide; the upscaled
    search finds boards the search at the views' size misses, its corners where the cameras
    project them (in the views' own pixels, unbiased)."""
    rig = ring(size=(320, 240), f=260.0)
    rng = np.random.default_rng(8)
    poses = calibsim.board_poses(rig, CHARUCO, 16, rng)
    views = [(k, i, cam, calibsim.render_board(cam, CHARUCO, T, rng=rng)) for k, T in enumerate(poses)
             for i, cam in enumerate(rig.cameras) if calibsim.board_sees_whole(cam, CHARUCO, T)]

    def detections():
        return [(k, cam, boards.detect_board(img, CHARUCO, i, k)) for k, i, cam, img in views]

    found = [(k, cam, d) for k, cam, d in detections() if d is not None]
    errs = []
    for k, cam, det in found:
        Tc = cam.T_cam_world @ poses[k]
        uv = project_cam(cam.K, cam.dist, CHARUCO.points()[det.ids] @ Tc[:3, :3].T + Tc[:3, 3])
        errs.append(det.uv - uv)
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < 2 * RENDER_CORNER_TOL_PX
    assert np.abs(e.mean(axis=0)).max() < 0.02, "no bias"
    monkeypatch.setattr(boards, "BOARD_UPSCALE_WIDTH", 0)
    native = sum(d is not None for _, _, d in detections())
    assert len(found) >= 6 and native <= len(found) // 3, (len(found), native)


def test_consistent_corners_drops_what_the_neighbours_contradict():
    """A distorted, foreshortened 9x6 grid: two neighbouring corners 2 and 5 px off are dropped, the
    worst first, and no other (a homography of the neighbours follows the bend of the lens)."""
    board = ChessboardTarget((9, 6), 0.1)
    cam = Camera("c", (320, 240), np.array([[300.0, 0, 159.5], [0, 300, 119.5], [0, 0, 1]]),
                 np.array([-0.3, 0.1, 0.0, 0.0, 0.0]), look_at(np.array([0.0, -1.2, 1.0]), np.zeros(3)),
                 np.array([0.0, -1.2, 1.0]))
    pts = board.points() - np.array([0.4, 0.25, 0.0])
    uv = project_cam(cam.K, cam.dist, pts @ cam.T_cam_world[:3, :3].T + cam.T_cam_world[:3, 3])
    rng = np.random.default_rng(2)
    uv = uv + rng.normal(0, 0.05, uv.shape)
    assert boards.consistent_corners(board.points()[:, :2], uv, board.square).all()
    bad = uv.copy()
    bad[27] += [2.0, 0.0]
    bad[36] += [0.0, -5.0]
    keep = boards.consistent_corners(board.points()[:, :2], bad, board.square)
    assert sorted(np.flatnonzero(~keep)) == [27, 36]
    # a detection with most corners astray is not to be trusted at all
    garbage = uv + rng.normal(0, 4.0, uv.shape)
    assert not boards.consistent_corners(board.points()[:, :2], garbage, board.square).any()


def test_small_oblique_chessboards_are_found_upscaled(monkeypatch):
    """A 9x6 board of 120 mm squares on the floor, seen from 2.2 m high at 4-5 m in 320x240 views
    (squares 3-8 px, foreshortened): missed at the views' size, found in the upscaled views, and
    its corners, refined there, are where the cameras project them."""
    rig = ring(n=5, radius=4.5, height=2.2, size=(320, 240), f=300.0, look=(0.0, 0.0, 1.0), dist=np.zeros(5))
    board = ChessboardTarget((9, 6), 0.12)
    T = calibsim.floor_board_pose(board, origin=(-0.5, 0.3, 0.0))
    rng = np.random.default_rng(4)
    views = [(cam, calibsim.render_board(cam, board, T, rng=rng)) for cam in rig.cameras]
    assert all(calibsim.board_sees_whole(cam, board, T) for cam, _ in views)
    dets = [(cam, boards.detect_board(img, board, i, 0)) for i, (cam, img) in enumerate(views)]
    found = [(cam, d) for cam, d in dets if d is not None]
    assert len(found) >= 4, len(found)
    errs = []
    for cam, d in found:
        Tc = cam.T_cam_world @ T
        uv = project_cam(cam.K, cam.dist, board.points()[d.ids] @ Tc[:3, :3].T + Tc[:3, 3])
        e = np.linalg.norm(d.uv - uv, axis=1)
        # squares of 3.4 px across: about 0.3 px of noise, no corner that its neighbours contradict
        assert np.sqrt(np.mean(e**2)) < 0.4 and e.max() < 1.2, (cam.name, e.max())
        assert len(d.ids) >= 0.9 * board.n_points
        errs.append(d.uv - uv)
    assert np.abs(np.concatenate(errs).mean(axis=0)).max() < 0.1, "no bias"
    diag = boards._BoardDiagnostics()
    native = [boards.detect_board(img, board, i, 0, diagnostics=diag, upscaled=False) for i, (_, img) in enumerate(views)]
    assert sum(d is not None for d in native) <= len(found) // 2
    assert diag.up_tries == 0


def test_large_views_are_searched_in_a_reduced_copy(monkeypatch):
    """A 2560x1440 view: both detectors search a half-size copy (DETECT_MAX_WIDTH; OpenCV's classic one
    can take minutes on a large textured photo), and the corners, refined at full size, are where
    the camera projects them."""
    rig = ring(n=1, radius=3.0, size=(2560, 1440), f=2000.0, dist=np.zeros(5))
    cam = rig.cameras[0]
    rng = np.random.default_rng(9)
    T = calibsim.board_poses(rig, CHESS, 1, rng)[0]
    img = calibsim.render_board(cam, CHESS, T, rng=rng)
    sizes = []
    for name in ("findChessboardCorners", "findChessboardCornersSB"):
        real = getattr(cv2, name)

        def spy(grey, *a, _real=real, _name=name, **k):
            sizes.append((_name, grey.shape))
            return (False, None) if _name == "findChessboardCorners" else _real(grey, *a, **k)

        monkeypatch.setattr(cv2, name, spy)
    det = boards.detect_board(img, CHESS, 0, 0)
    assert sizes == [("findChessboardCorners", (720, 1280)), ("findChessboardCornersSB", (720, 1280))]
    Tc = cam.T_cam_world @ T
    uv = project_cam(cam.K, cam.dist, CHESS.points()[det.ids] @ Tc[:3, :3].T + Tc[:3, 3])
    e = np.linalg.norm(det.uv - uv, axis=1)
    assert len(det.ids) == CHESS.n_points and np.sqrt(np.mean(e**2)) < RENDER_CORNER_TOL_PX


def test_board_poses_face_their_viewers():
    rig = ring()
    poses = calibsim.board_poses(rig, CHESS, 8, np.random.default_rng(0))
    assert poses.shape == (8, 4, 4)
    for T in poses:
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9) and np.linalg.det(T[:3, :3]) > 0
        assert sum(calibsim.board_sees_whole(c, CHESS, T) for c in rig.cameras) >= 1
    # frames alternate single cameras and neighbouring pairs: some poses are seen whole by two
    assert any(sum(calibsim.board_sees_whole(c, CHESS, T) for c in rig.cameras) >= 2 for T in poses)


def test_turned_boards_get_the_target_order():
    """An odd x even board turned by up to 180° in its plane: every view is labelled as the target."""
    rig = ring()
    rng = np.random.default_rng(7)
    poses = calibsim.board_poses(rig, CHESS, 6, rng, roll=np.pi)
    n = 0
    for k, T in enumerate(poses):
        for i, cam in enumerate(rig.cameras):
            if not calibsim.board_sees_whole(cam, CHESS, T):
                continue
            det = boards.detect_board(calibsim.render_board(cam, CHESS, T, rng=rng), CHESS, i, k)
            if det is None:
                continue
            Tc = cam.T_cam_world @ T
            uv = project_cam(cam.K, cam.dist, CHESS.points() @ Tc[:3, :3].T + Tc[:3, 3])
            assert np.abs(det.uv - uv[det.ids]).max() < 0.5 and not det.ambiguous
            n += 1
    assert n >= 8


def test_canonical_order_undoes_mirror_and_turn():
    target = ChessboardTarget((5, 4), 0.1)
    cam = Camera("c", (320, 240), np.array([[300.0, 0, 159.5], [0, 300, 119.5], [0, 0, 1]]))
    T = make_T(np.eye(3), [-0.2, -0.15, 1.5])
    img = calibsim.render_board(cam, target, inv_T(cam.T_cam_world) @ T, noise=0.0)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    truth = project_points_grid(cam, target, T)
    for variant in (truth, truth[::-1, ::-1], truth[:, ::-1], truth[::-1, :]):
        g, amb = boards.canonical_chessboard_order(variant, grey, target)
        assert not amb
        np.testing.assert_allclose(g, truth)


def project_points_grid(cam, target, T_cam_board):
    uv = project_cam(cam.K, cam.dist, target.points() @ T_cam_board[:3, :3].T + T_cam_board[:3, 3])
    return uv.reshape(target.rows, target.cols, 2)


# ---- end to end: chessboard through a lossless quad video and the CLI -----------
@pytest.fixture(scope="module")
def chess_recording(tmp_path_factory):
    """4 cameras at 2.5 m height on a 4 m ring; the board first lies on the floor at the origin."""
    rig = ring(height=2.5, look=(0, 0, 0.5))
    rng = np.random.default_rng(11)
    poses = calibsim.board_poses(rig, CHESS, 22, rng, floor_first=True)
    frames = list(calibsim.synthesize_calibration(rig, CHESS, len(poses), rng, poses=poses))
    paths = write_recording(tmp_path_factory.mktemp("chess"), rig, CHESS, frames)
    return rig, poses, frames, paths


@pytest.mark.slow
def test_chessboard_cli_floor_world(chess_recording, tmp_path):
    rig, poses, _, (rig_in, videos, target) = chess_recording
    out = tmp_path / "rig.yaml"
    res = run_cli(["calibrate", rig_in, *videos, "--target", target, "-o", out, "--floor", "--json",
                   "--overlays", tmp_path / "ov"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert report["world"] == {"kind": "floor", "frame": 0, "camera": report["world"]["camera"], "floor": True}
    got = load_rig(out)
    # --floor against a board lying at the origin: the calibrated world is the true world
    errs = errors_vs_truth(got, rig, np.eye(4))
    assert_accurate(errs, report["cameras"])
    for c, ct in zip(got.cameras, rig.cameras):
        # (an orientation error trades off against the principal point: ~1 px = 2 mrad)
        angle = np.arccos(np.clip((np.trace(c.R_world_cam.T @ ct.R_world_cam) - 1) / 2, -1, 1))
        assert np.degrees(angle) < ROTATION_TOL_DEG
    assert all(r["frames_used"] >= cal.MIN_VIEWS for r in report["cameras"])
    # every camera sees the origin (the board lay there)
    assert all(r["origin_px"] is not None for r in report["cameras"])
    for c in rig.cameras:
        img = cv2.imread(str(tmp_path / "ov" / f"{c.name}.png"))
        assert img is not None and img.shape == (c.height, 2 * c.width, 3)


@pytest.fixture(scope="module")
def chess_detections(chess_recording):
    rig, poses, frames, _ = chess_recording
    col = boards.BoardCollector(rig, CHESS)
    for k, views in enumerate(frames):
        col.add(k, views)
    return col


@pytest.mark.slow
def test_auto_distortion_estimates_the_terms_the_lenses_have(chess_recording, chess_detections):
    """The ring's lenses have k1 -0.06..-0.11 (k2 0.015..0.027, which the boards' corners barely
    reach): auto estimates k1 and the calibration is accurate; the same board poses through
    distortion-free lenses: auto estimates none."""
    rig, poses, frames, _ = chess_recording
    dets = chess_detections.detections
    model = cal.select_distortion(rig, dets, CHESS)
    assert model in ("k1", "k1k2", "k1k2p1p2")
    res = cal.calibrate_boards(rig, dets, CHESS, cal.CalibrationOptions(reference_frame=3))
    assert res.distortion == model and res.to_dict()["distortion"] == model
    assert calibreport.report_table(res).splitlines()[0].endswith(f"; lens distortion estimated: {model}")
    assert_accurate(errors_vs_truth(res.rig, rig, poses[3]), res.reports)
    for cam, true in zip(res.rig.cameras, rig.cameras):
        assert cam.dist[0] == pytest.approx(true.dist[0], abs=0.02)
    # the same board poses seen through distortion-free lenses
    flat = ring(height=2.5, look=(0, 0, 0.5), dist=np.zeros(5))
    rng = np.random.default_rng(11)
    col = boards.BoardCollector(flat, CHESS)
    for k, views in enumerate(calibsim.synthesize_calibration(flat, CHESS, len(poses), rng, poses=poses)):
        col.add(k, views)
    assert cal.select_distortion(flat, col.detections, CHESS) == "none"


@pytest.mark.slow
def test_chessboard_board_world_and_table(chess_recording, chess_detections):
    """Without --floor the world is the board frame of the reference frame."""
    rig, poses, _, _ = chess_recording
    res = cal.calibrate_boards(rig, chess_detections.detections, CHESS,
                               cal.CalibrationOptions(reference_frame=3))
    assert res.world == {"kind": "board", "frame": 3, "camera": res.world["camera"], "floor": False}
    assert_accurate(errors_vs_truth(res.rig, rig, poses[3]), res.reports)
    lines = calibreport.report_table(res).splitlines()
    assert lines[0].startswith("world: board frame in frame 3")
    assert lines[1].split()[:5] == ["camera", "frames", "points", "rms", "px"]
    assert [ln.split()[0] for ln in lines[2:6]] == rig.names
    # the world origin (the board's first corner in frame 3) is where the true cameras see it
    for rep, cam in zip(res.reports, rig.cameras):
        if rep.origin_px is not None:
            uv, _ = cam.project(poses[3][:3, 3][None])
            assert np.abs(np.array(rep.origin_px) - uv[0]).max() < 0.5
    d = res.to_dict()
    assert json.loads(json.dumps(d)) == d
    ov = calibreport.overlays(res, chess_detections.images)
    assert set(ov) == set(rig.names)


@pytest.mark.slow
def test_chessboard_fixed_intrinsics(chess_recording, chess_detections):
    """Known intrinsics (e.g. imported): only the extrinsics are solved, the intrinsics stay."""
    rig, poses, _, _ = chess_recording
    known = rig.with_cameras([c.replace(R_world_cam=np.eye(3), t_world_cam=np.zeros(3)) for c in rig.cameras])
    res = cal.calibrate_boards(known, chess_detections.detections, CHESS,
                               cal.CalibrationOptions(fix_intrinsics=True, floor=True))
    for c, ct in zip(res.rig.cameras, rig.cameras):
        np.testing.assert_array_equal(c.K, ct.K)
        np.testing.assert_array_equal(c.dist, ct.dist)
    assert_accurate(errors_vs_truth(res.rig, rig, np.eye(4)), res.reports)
    with pytest.raises(CalibrationError, match="camera cam1: --fix-intrinsics needs K and dist"):
        cal.calibrate_boards(bare(rig), chess_detections.detections, CHESS,
                             cal.CalibrationOptions(fix_intrinsics=True))


# ---- ChArUco: separate videos, partial views -----------------------------------
@pytest.mark.slow
def test_charuco_separate_videos_partial_views(tmp_path):
    rig = ring(kind="separate")
    rng = np.random.default_rng(21)
    poses = calibsim.board_poses(rig, CHARUCO, 30, rng, partial=0.2)
    frames = list(calibsim.synthesize_calibration(rig, CHARUCO, len(poses), rng, poses=poses))
    rig_in, videos, target = write_recording(tmp_path, rig, CHARUCO, frames, kind="separate")
    res = run_cli(["calibrate", rig_in, *videos, "--target", target, "-o", tmp_path / "out.yaml", "--json",
                   "--reference", "cam2"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert report["world"]["camera"] == "cam2"
    ref = report["world"]["frame"]
    errs = errors_vs_truth(load_rig(tmp_path / "out.yaml"), rig, poses[ref])
    assert_accurate(errs, report["cameras"])
    # partial views were used: fewer points than views x corners
    assert any(r["points"] < r["frames_used"] * CHARUCO.n_points for r in report["cameras"])
    # the same frames as folders of JPEG photos, one per camera (names in natural order, not zero-padded)
    folders = []
    for k, cam in enumerate(rig.cameras):
        folder = tmp_path / f"photos {cam.name}"
        folder.mkdir()
        for i, views in enumerate(frames):
            cv2.imwrite(str(folder / f"IMG_{i}.JPG"), views[k], [cv2.IMWRITE_JPEG_QUALITY, 95])
        folders.append(folder)
    res = run_cli(["calibrate", rig_in, *folders, "--target", target, "-o", tmp_path / "photos.yaml", "--json",
                   "--reference", "cam2", "--reference-frame", str(ref)])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert_accurate(errors_vs_truth(load_rig(tmp_path / "photos.yaml"), rig, poses[ref]), report["cameras"])


# ---- symmetric chessboard turned every way -------------------------------------
@pytest.mark.slow
def test_symmetric_board_flips_are_resolved():
    rig = ring()
    target = ChessboardTarget((8, 6), 0.1)
    rng = np.random.default_rng(31)
    poses = calibsim.board_poses(rig, target, 22, rng, roll=np.pi)
    col = boards.BoardCollector(rig, target)
    for k, views in enumerate(calibsim.synthesize_calibration(rig, target, len(poses), rng, poses=poses)):
        col.add(k, views)
    assert all(d.ambiguous for d in col.detections)
    res = cal.calibrate_boards(rig, col.detections, target)
    # the world's labelling of a symmetric board: x points right in the reference camera's image
    ref, rc = res.world["frame"], rig.names.index(res.world["camera"])
    T_ref = poses[ref]
    x_img = rig.cameras[rc].R_world_cam.T @ T_ref[:3, 0]
    if x_img[0] < 0:
        T_ref = T_ref @ cal.board_flip(target)
    assert_accurate(errors_vs_truth(res.rig, rig, T_ref), res.reports)
    # no view was lost to a wrong flip
    n_used = sum(len(d.ids) for d in res.detections)
    assert sum(r.points for r in res.reports) == n_used


# ---- the object method (the paper's section 2.3) -------------------------------
@pytest.mark.slow
def test_object_method_single_frame(tmp_path):
    # the paper's camera model has fx, fy only: principal points at the image centre; the mild
    # lens distortion is not modelled by the fit (none is known) and costs little
    rig = ring(height=2.0, look=(0, 0, 0.6), centred=True)
    colors = np.array(DEFAULT_BOX_COLORS_RGB, np.uint8)[:, ::-1]
    target = box_object(1.0, 0.8, 0.6, colors_bgr=colors)
    T_world_obj = calibsim.object_pose(yaw=0.5)
    frames = list(calibsim.synthesize_calibration(rig, target, 1, np.random.default_rng(41), poses=T_world_obj))
    rig_in, videos, target_path = write_recording(tmp_path, rig, target, frames)
    res = run_cli(["calibrate", rig_in, *videos, "--target", target_path, "-o", tmp_path / "out.yaml",
                   "--json", "--overlays", tmp_path / "ov"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert report["world"]["kind"] == "object"
    errs = errors_vs_truth(load_rig(tmp_path / "out.yaml"), rig, T_world_obj)
    assert_accurate(errs, report["cameras"], OBJECT_CENTRE_TOL_M, OBJECT_FOCAL_TOL, RMS_TOL_PX)
    for r in report["cameras"]:
        assert r["frames_used"] == 1 and r["points"] > 100
        assert r["rms_before_px"] is not None and r["rms_before_px"] > r["rms_px"]
    assert (tmp_path / "ov" / "cam1.png").exists()


def test_object_fit_from_a_given_guess_keeps_distortion():
    """A camera the input rig already gives starts there (and keeps its distortion)."""
    rig = ring(n=1, height=2.0, look=(0, 0, 0.6), centred=True)
    cam = rig.cameras[0]
    target = box_object(1.0, 0.8, 0.6, colors_bgr=np.array(DEFAULT_BOX_COLORS_RGB, np.uint8)[:, ::-1])
    T_world_obj = calibsim.object_pose(yaw=0.3)
    img = calibsim.render_object(cam, target, T_world_obj, rng=np.random.default_rng(3))
    T0 = cam.T_world_cam.copy()
    T0[:3, 3] += [0.1, -0.08, 0.05]
    K0 = np.array(cam.K)
    K0[0, 0] *= 1.04
    K0[1, 1] *= 1.03
    guess = rig.with_cameras([cam.replace(K=K0, t_world_cam=T0[:3, 3])])
    res = cal.calibrate_object(guess, [img], target)
    (dc, dfx, dfy), = errors_vs_truth(res.rig, rig, T_world_obj)
    assert dc < OBJECT_CENTRE_TOL_M and abs(dfx) < OBJECT_FOCAL_TOL and abs(dfy) < OBJECT_FOCAL_TOL
    np.testing.assert_allclose(res.rig.cameras[0].dist, cam.dist)


def test_object_without_colours_needs_a_guess():
    rig = ring(n=1, height=2.0, look=(0, 0, 0.6), centred=True)
    target = box_object(1.0, 0.8, 0.6)
    img = calibsim.render_object(rig.cameras[0], target, np.eye(4))
    with pytest.raises(CalibrationError, match="camera cam1: the object target gives no face colours"):
        cal.calibrate_object(bare(rig), [img], target)


# ---- errors: one line, naming the camera / file ---------------------------------
@pytest.fixture(scope="module")
def small_rig():
    return ring(n=2, radius=3.0, size=(320, 240), f=300.0)


def facing_pose(cam: Camera, target, distance: float) -> np.ndarray:
    """T_world_board of a board upright in front of ``cam``, printed side towards it, centred."""
    centre = cam.t_world_cam + distance * cam.R_world_cam[:, 2]
    R = cam.R_world_cam  # board axes = the camera's: x right, y down, z away from it
    x0, y0, x1, y1 = target.squares_extent()
    return make_T(R, centre - R @ [(x0 + x1) / 2, (y0 + y1) / 2, 0.0])


def _cli_error(tmp_path, rig, target, frames, extra=()):
    rig_in, videos, target_path = write_recording(tmp_path, rig, target, frames)
    res = run_cli(["calibrate", rig_in, *videos, "--target", target_path, "-o", tmp_path / "o.yaml", *extra])
    assert res.exit_code != 0
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("mvtrack calibrate: error: "), err
    assert "Traceback" not in res.output
    return res.exit_code, err


def test_error_target_never_found(tmp_path, small_rig):
    blank = [[np.full((c.height, c.width, 3), 120, np.uint8) for c in small_rig.cameras] for _ in range(3)]
    code, err = _cli_error(tmp_path, small_rig, CHESS, blank)
    assert code == 6 and "calib.avi: target (chessboard 9x6" in err and "never found in any camera (3 frames)" in err


def test_error_inconsistent_board_size(tmp_path, small_rig):
    """The video shows a 9x6 board, the target file says 8x6: the message says what the views show."""
    near = ChessboardTarget((9, 6), 0.05)
    T = facing_pose(small_rig.cameras[0], near, 1.6)
    frames = [[calibsim.render_board(c, near, T) for c in small_rig.cameras] for _ in range(2)]
    code, err = _cli_error(tmp_path, small_rig, ChessboardTarget((8, 6), 0.05), frames)
    assert "the views show a board of 9x6 inner corners" in err


def test_error_camera_never_sees_it(tmp_path, small_rig):
    rng = np.random.default_rng(3)
    poses = calibsim.board_poses(small_rig.subset(["cam1"]), CHESS, 3, rng)
    frames = []
    for T in poses:
        views = list(next(calibsim.synthesize_calibration(small_rig, CHESS, 1, rng, poses=T[None])))
        views[1] = np.full_like(views[1], 100)
        frames.append(views)
    code, err = _cli_error(tmp_path, small_rig, CHESS, frames)
    assert code == 6 and "camera cam2 never sees the target" in err


def test_error_too_few_frames():
    rig = ring(n=1)
    rng = np.random.default_rng(4)
    poses = calibsim.board_poses(rig, CHESS, 2, rng)
    col = boards.BoardCollector(rig, CHESS)
    for k, views in enumerate(calibsim.synthesize_calibration(rig, CHESS, 2, rng, poses=poses)):
        col.add(k, views)
    with pytest.raises(CalibrationError, match=r"rec.avi: camera cam1: target found in 2 usable frames .* "
                                               r"need at least 4"):
        cal.calibrate_boards(rig, col.detections, CHESS, source="rec.avi")


def test_error_charuco_wrong_layout_hint():
    rig = ring(n=1)
    cam = rig.cameras[0]
    img = calibsim.render_board(cam, CHARUCO, facing_pose(cam, CHARUCO, 3.0))
    small = CharucoTarget((5, 4), 0.15, 0.105, "DICT_4X4_50")  # holds markers 0..9 only
    col = boards.BoardCollector(rig, small)
    col.add(0, [img])
    msg = col.never_found_message("v.avi")
    assert "ids up to 16" in msg and "holds ids 0..9" in msg


def test_blurred_views_are_rejected():
    rig = ring(n=1)
    cam = rig.cameras[0]
    rng = np.random.default_rng(6)
    poses = calibsim.board_poses(rig, CHESS, 6, rng)
    col = boards.BoardCollector(rig, CHESS)
    for k, T in enumerate(poses):
        img = calibsim.render_board(cam, CHESS, T, rng=rng)
        if k >= 4:
            img = cv2.GaussianBlur(img, (0, 0), 2.5)
        col.add(k, [img])
    assert len(col.detections) >= 5
    kept, rejected = cal.select_views(col.detections, 1)
    assert rejected["blurred"] >= 1 and all(d.frame < 4 for d in kept)
