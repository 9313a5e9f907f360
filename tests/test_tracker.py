"""The tracker: exact pose arithmetic, single-frame recovery, sequences, statuses, the CLI."""

from __future__ import annotations

import io

import numpy as np
import pytest
from click.testing import CliRunner
from tracking_scenes import BoxRenderer, box_body, raycast, ring, textured_views, wave_motion

from mvtrack.cli import main
from mvtrack.evaluate import evaluate
from mvtrack.kinematics import apply_increment, forward_kinematics, increment_between, rest_pose
from mvtrack.posefile import PoseFrame, PoseReader, PoseWriter, write_poses
from mvtrack.render import Renderer
from mvtrack.rig import Layout, Rig, write_rig
from mvtrack.tracker import PoseMath, TrackOptions, Tracker
from mvtrack.trackrun import track


class ListSink:
    def __init__(self):
        self.frames = []

    def write(self, f):
        self.frames.append(f)


def test_pose_math_equals_kinematics(body, rng):
    pm = PoseMath(body)
    pose = apply_increment(body, rest_pose(body), rng.normal(0, 0.5, body.layout.n))
    for scale in (1e-10, 0.05, 1.0):
        d = rng.normal(0, scale, body.layout.n)
        a = pm.apply(pose, d)
        b = apply_increment(body, pose, d)
        np.testing.assert_allclose(a.R_local, b.R_local, atol=1e-12)
        np.testing.assert_allclose(a.t_root, b.t_root, atol=1e-12)
    o = PoseMath.orthonormalize(pm.apply(pose, d))
    np.testing.assert_allclose(np.einsum("pji,pjk->pik", o.R_local, o.R_local), np.tile(np.eye(3), (12, 1, 1)),
                               atol=1e-12)


@pytest.fixture(scope="module")
def box_scene():
    body = box_body(two_parts=True)
    cams = ring(n=3, radius=2.2)
    A = apply_increment(body, rest_pose(body), np.r_[0.0, 0, 0, 0.1, -0.1, 0.2, 0.1, 0.2, -0.3])
    return body, cams, A


def test_single_frame_known_increment_is_recovered(box_scene):
    """Render pose A and A + delta (textured boxes, 3 views), solve once: the increment is delta."""
    body, cams, A = box_scene
    delta = np.r_[0.02, -0.015, 0.01, 0.04, -0.03, 0.05, 0.08, -0.05, 0.06]
    B = apply_increment(body, A, delta)
    TA, TB = forward_kinematics(body, A), forward_kinematics(body, B)
    rend = BoxRenderer(body, cams)
    tr = Tracker(body, cams, TrackOptions(), rend)
    tr.load([raycast(body, TA, c, i, 2)[0] for i, c in enumerate(cams)])
    tr.advance()
    tr.load([raycast(body, TB, c, i, 2)[0] for i, c in enumerate(cams)])
    P, res = tr.solve_frame(A, rend.render_all(TA))
    err = increment_between(body, A, P) - delta
    assert np.abs(err[:3]).max() < 1e-3       # m
    assert np.abs(err[3:]).max() < 5e-3       # rad (the small arm's twist is the weakest)
    assert res.status == "ok" and res.residual < 0.3 * res.residual_start
    assert res.n_equations > 2000 and res.iterations >= 3
    # one plain Gauss-Newton step at full resolution (the paper's single solve) gets much less
    tr1 = Tracker(body, cams, TrackOptions(levels=1, iterations=1, robust="none"), rend)
    tr1.load([raycast(body, TA, c, i, 2)[0] for i, c in enumerate(cams)])
    tr1.advance()
    tr1.load([raycast(body, TB, c, i, 2)[0] for i, c in enumerate(cams)])
    P1, _ = tr1.solve_frame(A, rend.render_all(TA))
    assert np.abs(increment_between(body, A, P1) - delta).max() > 5 * np.abs(err).max()


def test_hidden_part_keeps_its_pose():
    """A part no camera sees (inside the base) gets zero increment: its local rotation is unchanged."""
    body = box_body(two_parts=True, hidden=True)
    cams = ring(n=2, radius=2.2)
    A = apply_increment(body, rest_pose(body), np.r_[0, 0, 0, 0.1, 0, 0.2, 0.1, 0.2, -0.3, 0.3, -0.2, 0.1])
    delta = np.r_[0.01, 0.0, 0.0, 0.0, 0.03, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 0.0]
    B = apply_increment(body, A, delta)
    TA, TB = forward_kinematics(body, A), forward_kinematics(body, B)
    rend = BoxRenderer(body, cams)
    assert not any((rend.render(TA, i)[0] == 3).any() for i in range(2))
    tr = Tracker(body, cams, TrackOptions(), rend)
    tr.load([raycast(body, TA, c, i)[0] for i, c in enumerate(cams)])
    tr.advance()
    tr.load([raycast(body, TB, c, i)[0] for i, c in enumerate(cams)])
    P, res = tr.solve_frame(A, rend.render_all(TA))
    np.testing.assert_allclose(P.R_local[2], A.R_local[2], atol=1e-12)
    assert np.abs(increment_between(body, A, P)[:9] - delta[:9]).max() < 3e-3


@pytest.fixture(scope="module")
def mesh_sequence():
    from mvtrack.body import load_default_body

    body = load_default_body()
    cams = ring(n=4, radius=3.5, height=1.4)
    rend = Renderer(body, cams, backend="numba")
    Ts = [forward_kinematics(body, p) for p in wave_motion(body, 40, speed=1.5)]
    video = [textured_views(rend, body, T, cams) for T in Ts]
    return body, cams, rend, Ts, video


def test_sequence_of_the_39_parameter_body(mesh_sequence):
    """4 views, all 39 parameters, 40 frames of whole-body motion: a few mm, every frame ok, streamed."""
    body, cams, rend, Ts, video = mesh_sequence
    rig = Rig(30.0, Layout("separate"), tuple(cams))
    buf = io.StringIO()
    summary = track(rig, body, video, Ts[0], TrackOptions(), PoseWriter(buf), first_frame=7, renderer=rend)
    assert summary.frames == 40 and summary.status_counts == {"ok": 40}
    frames = list(PoseReader(io.StringIO(buf.getvalue())))
    assert [f.frame for f in frames] == list(range(7, 47))
    assert frames[3].time == pytest.approx(10 / 30)
    for key in ("residual", "n_equations", "iterations", "timings", "flags"):
        assert key in frames[5].extra
    assert set(frames[5].extra["timings"]) >= {"render", "gradients", "build", "solve", "io"}
    truth = [PoseFrame.from_T(i + 7, 0.0, "ok", body, T) for i, T in enumerate(Ts)]
    s = evaluate(body, frames, truth).summary()
    assert s["joint_mean_mm"] < 10 and s["joint_max_mm"] < 60 and s["lost_frames"] == 0


def test_downscale_tracks_the_halved_views_on_their_cameras(mesh_sequence):
    """``downscale=1``: the tracker renders, pyramids and solves on the halved views (160x120 here) with
    the halved cameras, and the poses stay those of the full-size views within a few mm. (Without the
    template term: on views this small, its coarsest level 40x30, it measured worse, 10.3 against 4.3
    mm; docs/robustness.md, Session 15.)"""
    body, cams, rend, Ts, video = mesh_sequence
    rig = Rig(30.0, Layout("separate"), tuple(cams))
    sink = ListSink()
    summary = track(rig, body, video, Ts[0], TrackOptions(downscale=1, template=False), sink)
    assert summary.frames == 40 and summary.status_counts == {"ok": 40}
    truth = [PoseFrame.from_T(i, 0.0, "ok", body, T) for i, T in enumerate(Ts)]
    s = evaluate(body, sink.frames, truth).summary()
    assert s["joint_mean_mm"] < 10 and s["lost_frames"] == 0
    tr = Tracker(body, cams, TrackOptions(downscale=1))
    assert [c.size for c in tr.cameras] == [(160, 120)] * len(cams)
    np.testing.assert_allclose(tr.cameras[0].K[0, 0], cams[0].K[0, 0] / 2)
    from mvtrack.errors import InputError
    with pytest.raises(InputError, match="cannot be halved 4 times"):
        Tracker(body, cams, TrackOptions(downscale=4))
    with pytest.raises(InputError, match="downscale: expected a non-negative integer, got -1"):
        TrackOptions(downscale=-1)


@pytest.mark.parametrize("fps, given, on", [(30.0, None, False), (60.0, None, True), (50.0, None, True),
                                            (30.0, True, True), (120.0, False, False)])
def test_the_template_term_is_on_by_default_at_fast_frame_rates(mesh_sequence, fps, given, on):
    """TrackOptions.template None: the template term at TEMPLATE_MIN_FPS frames/s or more (where it
    measured better), off below (the 30 fps pitches measured worse); given, as given."""
    from mvtrack.tracker import TEMPLATE_MIN_FPS, resolve_template

    assert TrackOptions().template is None
    assert resolve_template(TrackOptions(template=given), fps).template is on
    body, cams, rend, Ts, video = mesh_sequence
    sink = ListSink()
    track(Rig(fps, Layout("separate"), tuple(cams)), body, video[:4], Ts[0], TrackOptions(template=given), sink,
          renderer=rend)
    assert all(("template" in f.extra.get("terms", {})) is on for f in sink.frames[1:])
    assert 30.0 < TEMPLATE_MIN_FPS <= 60.0


def test_unrelated_frame_is_not_ok(mesh_sequence):
    body, cams, rend, Ts, video = mesh_sequence
    rig = Rig(30.0, Layout("separate"), tuple(cams))
    rng = np.random.default_rng(3)
    bad = list(video[:12]) + [[rng.uniform(0, 255, v.shape).astype(np.float32) for v in video[12]]]
    sink = ListSink()
    track(rig, body, bad, Ts[0], TrackOptions(), sink, renderer=rend)
    assert all(f.status == "ok" for f in sink.frames[:12])
    assert sink.frames[12].status != "ok"


def test_blas_and_opencv_run_on_one_thread_while_tracking_and_are_restored_after(mesh_sequence):
    """BLAS threads split their sums by the threads free at the call, which the reader threads
    change (trackrun.TRACK_BLAS_THREADS); OpenCV's pool waits actively beside the tracker's own
    threads (trackrun.TRACK_CV_THREADS): the loop runs with one of each, the caller's settings
    come back."""
    import cv2
    from threadpoolctl import threadpool_info, threadpool_limits

    from mvtrack.trackrun import TRACK_BLAS_THREADS, TRACK_CV_THREADS

    body, cams, rend, Ts, video = mesh_sequence
    rig = Rig(30.0, Layout("separate"), tuple(cams))

    def blas_threads():
        return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})

    seen = []

    class Sink(ListSink):
        def write(self, f):
            seen.append((blas_threads(), cv2.getNumThreads()))
            super().write(f)

    cv_before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(3)
        with threadpool_limits(limits=2, user_api="blas"):
            before = blas_threads()
            track(rig, body, video[:4], Ts[0], TrackOptions(), Sink(), renderer=rend)
            assert blas_threads() == before
        assert cv2.getNumThreads() == 3
    finally:
        cv2.setNumThreads(cv_before)
    assert before and len(seen) == 4 and all(s == ([TRACK_BLAS_THREADS], TRACK_CV_THREADS) for s in seen), \
        (before, seen)


def test_body_out_of_view_is_lost(mesh_sequence):
    body, cams, rend, Ts, video = mesh_sequence
    rig = Rig(30.0, Layout("separate"), tuple(cams))
    far = Ts[0].copy()
    far[:, :3, 3] += [50.0, 0, 0]  # behind / far outside every view
    sink = ListSink()
    track(rig, body, video[:3], far, TrackOptions(), sink, renderer=rend)
    assert [f.status for f in sink.frames[1:]] == ["lost", "lost"]


def test_track_cli_quad_video_with_camera_subset(mesh_sequence, tmp_path):
    from mvtrack.body import default_body_path
    from mvtrack.video import VideoSink

    body, cams, rend, Ts, video = mesh_sequence
    rig = Rig(30.0, Layout("quad", tuple(c.name for c in cams)), tuple(cams))
    write_rig(rig, tmp_path / "rig.yaml")
    sink = VideoSink(rig, tmp_path / "video.avi")
    for views in video[:12]:
        sink.write([np.repeat(np.clip(v, 0, 255).astype(np.uint8)[:, :, None], 3, axis=2) for v in views])
    sink.close()
    write_poses([PoseFrame.from_T(2, 2 / 30, "ok", body, Ts[2])], tmp_path / "init.jsonl")
    runner = CliRunner()
    res = runner.invoke(main, ["-q", "track", str(tmp_path / "rig.yaml"), str(tmp_path / "video.avi"),
                               "--body", default_body_path(), "--init", str(tmp_path / "init.jsonl"),
                               "--start", "2", "--frames", "8", "--cameras", "cam1,cam3",
                               "-o", str(tmp_path / "poses.jsonl")])
    assert res.exit_code == 0, res.output
    frames = list(PoseReader(tmp_path / "poses.jsonl"))
    assert [f.frame for f in frames] == list(range(2, 10))
    truth = [PoseFrame.from_T(i, 0.0, "ok", body, T) for i, T in enumerate(Ts)]
    assert evaluate(body, frames, truth).summary()["joint_mean_mm"] < 25
    res = runner.invoke(main, ["-q", "track", str(tmp_path / "rig.yaml"), str(tmp_path / "video.avi"),
                               "--body", default_body_path(), "--init", str(tmp_path / "init.jsonl"),
                               "--cameras", "cam9", "-o", "-"])
    assert res.exit_code == 2 and "cam9" in res.output


def test_fast_forward_kinematics_equals_kinematics(body, rng):
    pose = apply_increment(body, rest_pose(body), rng.normal(0, 0.7, body.layout.n))
    np.testing.assert_allclose(PoseMath(body).fk(pose), forward_kinematics(body, pose), atol=1e-13)


# ---------------------------------------------------------------------------
# the paper's experiments on simulated recordings (slow)

def _cam(name, eye, target=(0.0, 0.0, 1.2), size=(320, 240), f=300.0):
    from mvtrack.camera import Camera, look_at

    eye = np.array(eye, float)
    w, h = size
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    return Camera(name, size, K=K, R_world_cam=look_at(eye, np.array(target)), t_world_cam=eye)


def _track_eval(body, cams, Ts, video, fps, options=TrackOptions()):
    rend = Renderer(body, cams, backend="numba")
    sink = ListSink()
    summary = track(Rig(fps, Layout("separate"), tuple(cams)), body, video, Ts[0], options, sink, renderer=rend)
    truth = [PoseFrame.from_T(i, 0.0, "ok", body, T) for i, T in enumerate(Ts)]
    return summary, evaluate(body, sink.frames, truth).summary()


@pytest.mark.slow
def test_paper_3_2_single_view_error_is_3x_the_two_view_error():
    """The right arm lifts towards camera 1 (2 parameters): camera 1 alone vs cameras 1 + 2 (side view)."""
    from mvtrack import motions
    from mvtrack.body import load_default_body

    full = load_default_body()
    body = motions.arm_lift_body(full)
    fps = 30.0
    poses = motions.arm_lift(full, int(motions.ARM_LIFT_TIMES[-1] * fps), fps)
    Ts = [forward_kinematics(body, p) for p in poses]
    cams = [_cam("cam1", (4.0, 0.0, 1.5)), _cam("cam2", (0.3, -4.0, 1.4))]
    video = [textured_views(Renderer(body, cams, backend="numba"), body, T, cams) for T in Ts]
    # the paper's flow equations: without the template term (on by default at 50 frames/s or more; this
    # motion is at 30), whose appearance registered
    # at the first frame anchors some of the depth a single view does not see (one view 0.67 mm at the
    # hand, two 0.26 mm with it)
    paper = TrackOptions(template=False)
    _, one = _track_eval(body, cams[:1], Ts, [v[:1] for v in video], fps, paper)
    _, two = _track_eval(body, cams, Ts, video, fps, paper)
    assert two["joint_mean_mm"] < 5 and two["lost_frames"] == 0
    assert one["joint_mean_mm"] >= 3 * two["joint_mean_mm"]
    assert one["marker_mean_mm"] >= 3 * two["marker_mean_mm"]


@pytest.mark.slow
def test_paper_3_3_pitch_from_four_views():
    """The simulated pitch, all 39 parameters, 4 views of 320x240 (a 640x480 quad): < 20 mm, no frame lost."""
    from mvtrack import motions
    from mvtrack.body import load_default_body

    body = load_default_body()
    fps = 30.0
    poses = motions.MOTIONS["pitch"].fn(body, int(motions.PITCH_DURATION * fps), fps, np.random.default_rng(0))
    Ts = [forward_kinematics(body, p) for p in poses]
    cams = ring(n=4, radius=3.5, height=1.4, target=(0.3, 0, 1.0))
    video = [textured_views(Renderer(body, cams, backend="numba"), body, T, cams) for T in Ts]
    summary, s = _track_eval(body, cams, Ts, video, fps)
    assert summary.frames == len(Ts)
    assert s["joint_mean_mm"] < 20 and s["lost_frames"] == 0, s


@pytest.mark.slow
def test_500_frame_walk_is_tracked_to_the_end():
    """The paper's longest sequence: 500 frames of walking, 4 views, every frame written and tracked."""
    from mvtrack import motions
    from mvtrack.body import load_default_body

    body = load_default_body()
    fps = 30.0
    poses = motions.MOTIONS["walk"].fn(body, 500, fps, np.random.default_rng(0))[:500]
    Ts = [forward_kinematics(body, p) for p in poses]
    cams = ring(n=4, radius=3.5, height=1.4, target=(0.3, 0, 1.0))
    video = [textured_views(Renderer(body, cams, backend="numba"), body, T, cams) for T in Ts]
    summary, s = _track_eval(body, cams, Ts, video, fps)
    assert summary.frames == 500 and summary.status_counts == {"ok": 500}
    assert s["joint_mean_mm"] < 15 and s["joint_max_mm"] < 60 and s["lost_frames"] == 0, s


# ---------------------------------------------------------------------------
# the same experiments through the whole pipeline: mvtrack simulate -> track -> evaluate (slow)

@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    made = {}

    def make(motion, *args):
        key = (motion,) + args
        if key not in made:
            out = tmp_path_factory.mktemp(f"sim_{motion}")
            res = CliRunner().invoke(main, ["-q", "simulate", "-o", str(out), "--motion", motion,
                                            "--calibration", "none", *args])
            assert res.exit_code == 0, res.output
            made[key] = out
        return made[key]

    return make


def _cli_track_eval(folder, out_name, *args):
    from mvtrack.body import load_body
    from mvtrack.posefile import read_poses

    out = folder / out_name
    res = CliRunner().invoke(main, ["-q", "track", str(folder / "rig.yaml"), str(folder / "video.avi"),
                                    "--body", str(folder / "body.yaml"), "--init", str(folder / "init.jsonl"),
                                    "-o", str(out), *args])
    assert res.exit_code == 0, res.output
    body = load_body(folder / "body.yaml")
    return evaluate(body, read_poses(out), read_poses(folder / "truth.jsonl")).summary()


@pytest.mark.slow
def test_simulated_arm_lift_single_view_vs_two_views(simulated):
    """Paper 3.2 on `mvtrack simulate --motion arm_lift`: camera 1 alone vs camera 1 + a side view.

    The simulator's ring puts cam2 on the subject's left, where the torso hides the
    lifting right arm (it gives no equation); cam4 is the right-side view of the paper.
    The hand's error (distal markers) is what the depth ambiguity of camera 1 spoils.

    The optional edge term (``--edges``) sees the arm's outline over the torso, inside the
    silhouette, in camera 1 too (measured: distal markers 118.8 mm from camera 1 alone without it,
    2.8 mm with it; two views 0.7 and 1.4 mm; docs/robustness.md, Session 23).
    """
    folder = simulated("arm_lift")
    one = _cli_track_eval(folder, "one.jsonl", "--cameras", "cam1")
    two = _cli_track_eval(folder, "two.jsonl", "--cameras", "cam1,cam4")
    assert two["lost_frames"] == 0 and two["marker_mean_mm"] < 5
    assert one["marker_mean_mm"] >= 3 * two["marker_mean_mm"], (one, two)
    one_edges = _cli_track_eval(folder, "one_edges.jsonl", "--cameras", "cam1", "--edges")
    assert one_edges["lost_frames"] == 0 and one_edges["marker_mean_mm"] < 0.2 * one["marker_mean_mm"], \
        (one, one_edges)


#: The simulated pitches the paper's experiment 3.3 is judged on. A whip at 30 frames/s decides a run
#: on a pixel: the seed-0 pitch without a clip measured 10.3 mm on one machine and 29.8 on another
#: with the same code (the forearm lost at frame 46 or not; docs/robustness.md, Session 16), so the
#: bounds hold for the mean over four recordings, and every frame of every one.
PITCH_SEEDS = (0, 1, 2, 3)


def _pitch_runs(simulated, name, clip):
    runs = []
    for seed in PITCH_SEEDS:
        folder = simulated("pitch", "--seed", str(seed))
        args = ["--background", str(folder / "background.avi")] if clip else []
        runs.append(_cli_track_eval(folder, name, *args))
    return runs


@pytest.mark.slow
def test_simulated_pitch_four_views_no_lost_frame(simulated):
    """Paper 3.3 on `mvtrack simulate --motion pitch` (4 views, 640x480 quad, 39 parameters), seeds 0-3."""
    runs = _pitch_runs(simulated, "poses.jsonl", clip=False)
    assert all(r["frames"] == 91 and r["lost_frames"] == 0 for r in runs), runs
    # without a clip of the empty scene: the temporal-median background holds the subject throwing in
    # place in two of the four views, which take the first frame as background (measured 9.6, 8.6, 6.5
    # and 7.6 mm)
    means = [r["joint_mean_mm"] for r in runs]
    assert np.mean(means) < 20, means


@pytest.mark.slow
def test_simulated_pitch_with_a_background_clip(simulated):
    """The same pitches with the simulator's clip of the empty scene: every view's silhouette checks the
    whip, whose flipped forearm key-frame re-fits put back (measured 5.7, 4.5, 5.1 and 7.2 mm, distal
    markers 6.4, 7.2, 7.1 and 15.7 mm)."""
    runs = _pitch_runs(simulated, "poses_bg.jsonl", clip=True)
    assert all(r["frames"] == 91 and r["lost_frames"] == 0 for r in runs), runs
    joints, markers = [r["joint_mean_mm"] for r in runs], [r["marker_mean_mm"] for r in runs]
    assert np.mean(joints) < 10 and np.mean(markers) < 15, (joints, markers)


def test_motion_prediction_continues_the_last_motion(body, rng):
    from dataclasses import replace

    from mvtrack.tracker import motion_prediction

    opts = TrackOptions()
    a = apply_increment(body, rest_pose(body), rng.normal(0, 0.3, body.layout.n))
    d = rng.normal(0, 0.02, body.layout.n)
    b = apply_increment(body, a, d)
    np.testing.assert_allclose(motion_prediction(body, a, b, opts), opts.predict_damping * d, atol=1e-9)
    assert motion_prediction(body, None, b, opts) is None
    assert motion_prediction(body, a, b, replace(opts, predict=False)) is None


def test_better_solve_ranks_ok_then_no_jump_then_residual(body):
    from mvtrack.tracker import SOLVE_BOTH_AFTER, FrameResult, better_solve

    # the frame after a re-fit or a jump is solved from both starts (the loop's rule)
    assert SOLVE_BOTH_AFTER == {"refit", "pose_jump"}
    fps = 60.0
    ref = rest_pose(body)
    near = apply_increment(body, ref, np.full(body.layout.n, 1e-3))
    d = np.zeros(body.layout.n)
    d[body.layout.part_slice(body.index["forearm_r"]).start] = 1.5   # 1.5 rad in 1/60 s: a jump
    jumped = apply_increment(body, ref, d)

    def res(status, residual):
        return FrameResult(status, residual, 20.0, 5000, 9, 10.0, [], {})

    assert better_solve(res("ok", 9.0), near, res("diverged", 5.0), near, ref, fps)
    assert not better_solve(res("diverged", 5.0), near, res("ok", 9.0), near, ref, fps)
    assert better_solve(res("ok", 9.0), near, res("ok", 5.0), jumped, ref, fps)
    assert better_solve(res("ok", 5.0), near, res("ok", 9.0), near, ref, fps)
    assert not better_solve(res("ok", 9.0), near, res("ok", 5.0), near, ref, fps)
    assert not better_solve(res("ok", 5.0), near, res("ok", 5.0), near, ref, fps)   # a tie keeps b


def _part_scales_numpy(r, part, P, k, mad, min_sigma):
    """The numpy formulation of the per-part robust scales (one sort of part-offset keys)."""
    out = np.full(P, k * min_sigma)
    a, p = np.abs(r), part
    ok = np.isfinite(a)
    a, p = a[ok], p[ok]
    if not a.size:
        return out
    key = np.sort(p * 1e4 + np.minimum(a, 9999.0))
    counts = np.bincount(p, minlength=P)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    med = key[(starts + counts // 2)[has]] - np.flatnonzero(has) * 1e4
    out[has] = k * np.maximum(mad * med, min_sigma)
    return out


def test_part_robust_scales_kernel_equals_the_numpy_formulation_bit_for_bit(rng):
    from mvtrack.tracker import MAD_TO_SIGMA, MIN_SIGMA, part_robust_scales

    P = 12
    for trial in range(200):
        n = int(rng.integers(0, 5000))
        r = rng.normal(size=n) * 10.0 ** rng.uniform(-1, 3.5)   # some beyond the keys' 9999 cap
        if trial % 3 == 0:
            r = np.round(r, 2)
        if trial % 4 == 0 and n:
            r[rng.integers(0, n, size=n // 6 + 1)] = np.nan
        part = rng.integers(0, P - 2, size=n).astype(np.int32)   # two parts without residuals
        got = part_robust_scales(r, part, P, 4.685, MAD_TO_SIGMA, MIN_SIGMA)
        want = _part_scales_numpy(r, part, P, 4.685, MAD_TO_SIGMA, MIN_SIGMA)
        assert np.array_equal(got, want), trial
    assert np.array_equal(part_robust_scales(np.full(3, np.nan), np.zeros(3, np.int32), P, 2.0, 1.5, 3.0),
                          np.full(P, 6.0))
