"""Anchoring the increments (issue 10) on a short simulated fast motion, end to end.

A simulated spinning kick at 120 frames/s (4 views of 320x240, textured subject in a
textured room, sensor noise), tracked from an initial pose a few centimetres and
degrees off, as fit-init gives one: the plain increments keep that error (they only
see frame-to-frame motion), the absolute terms remove it. A garbage frame loses the
track; without key frames it stays lost, with them a re-fit recovers it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mvtrack import harness as H
from mvtrack.kinematics import pose_from_world
from mvtrack.tracker import PoseMath, TrackOptions

FRAMES = 48
#: The tracker with the absolute terms (the defaults once measured).
ON = replace(TrackOptions(), template=True, refit=True)
OFF = replace(TrackOptions(), silhouette=False, template=False, refit=False)


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    root = tmp_path_factory.mktemp("drift")
    sc = H.Scenario("spin", "spin", 120.0, FRAMES + 40, seed=2, blur=1)
    folder = H.ensure_recording(sc, str(root))
    r = H.load_recording(folder)
    # frames 40.. (mid-spin, fast) and an initial pose off as a fit would leave it
    r.frames, r.truth, r.first_frame = r.frames[40:], r.truth[40:], 40
    body = r.body
    pm = PoseMath(body)
    rng = np.random.default_rng(7)
    d = np.zeros(body.layout.n)
    for part, ang in (("upper_arm_r", 0.2), ("forearm_l", 0.3), ("thigh_l", 0.12), ("chest", 0.06)):
        sl = body.layout.part_slice(body.names.index(part))
        d[sl] = rng.normal(0, ang, sl.stop - sl.start)
    d[:3] = [0.03, -0.02, 0.01]
    r.init_T = pm.fk(pm.apply(pose_from_world(body, r.truth[0].T_array(body)), d))
    return r


def test_absolute_terms_remove_an_initial_error_the_increments_keep(rec):
    plain = H.run(rec, OFF, "terms off")
    anchored = H.run(rec, ON, "defaults")
    e_off, e_on = plain.joint_mean_mm, anchored.joint_mean_mm
    assert e_off[0] > 30 and e_on[0] == e_off[0]          # the same start, some 4 cm off
    assert np.mean(e_off) > 25.0                           # the increments keep the error
    assert np.mean(e_on) < 20.0                            # the absolute terms remove it ...
    assert np.mean(e_on[-16:]) < 12.0                      # ... and keep it away
    assert np.mean(e_off) > 2.0 * np.mean(e_on), (np.mean(e_off), np.mean(e_on))
    assert all(s == "ok" for s in anchored.status)
    # the angles' split per frame and part, the first frame's from the given start
    from mvtrack.evaluate import swing_twist_deg

    sw0, tw0 = swing_twist_deg(rec.init_T[:, :3, :3], rec.truth[0].T_array(rec.body)[:, :3, :3])
    assert anchored.twist_deg.shape == (len(rec.frames), len(rec.body.names))
    assert anchored.twist_deg[0] == pytest.approx(tw0) and anchored.swing_deg[0] == pytest.approx(sw0)
    summ = anchored.summary()
    assert summ["twist_mean_deg"] == pytest.approx(anchored.twist_deg.mean())
    assert "twist_mean_deg" in H.format_table([("rec", "defaults", summ)]).splitlines()[0]
    # the distal markers' error per frame, the first frame's as mvtrack evaluate gives it for the given start
    from mvtrack.evaluate import evaluate
    from mvtrack.posefile import PoseFrame

    first = evaluate(rec.body, [PoseFrame.from_T(int(anchored.frames[0]), 0.0, "ok", rec.body, rec.init_T)],
                     rec.truth[:1]).frames[0]
    assert anchored.marker_mean_mm.shape == (len(rec.frames),)
    assert anchored.marker_mean_mm[0] == pytest.approx(first.marker_mean_mm) and first.marker_mean_mm > 20
    assert summ["marker_mean_mm"] == pytest.approx(anchored.marker_mean_mm.mean())
    assert "marker_mean_mm" in H.format_table([("rec", "defaults", summ)]).splitlines()[0]


def test_refit_recovers_a_lost_track(rec):
    """Frames 10-11 are noise: not ok; the plain tracker stays 'lost' to the end (a frame-to-frame
    residual cannot tell a re-acquired body), the key-frame re-fit brings the track back (ok,
    flagged refit)."""
    bad = replace(rec)
    rng = np.random.default_rng(3)
    frames = list(rec.frames)
    for k in (10, 11):
        frames[k] = [rng.integers(0, 256, v.shape, dtype=np.uint8) for v in frames[k]]
    bad.frames = frames
    bad.backgrounds = rec.backgrounds
    bad.init_T = rec.truth[0].T_array(rec.body)
    sink_off = _track(bad, OFF)
    sink_on = _track(bad, ON)
    st_off = [f.status for f in sink_off]
    st_on = [f.status for f in sink_on]
    assert st_off[10] != "ok" and st_on[10] != "ok" and st_on[11] != "ok"
    assert all(s != "ok" for s in st_off[10:])             # lost until recovered: never, here
    back = [k for k in range(12, len(st_on)) if st_on[k] == "ok"]
    assert back and back[0] <= 15, st_on[:20]
    assert {"refit", "recovered"} <= set(sink_on[back[0]].extra["flags"])
    assert all(s == "ok" for s in st_on[back[0]:])


def _track(rec, options):
    from mvtrack.trackrun import track

    sink = H._ListSink()
    track(rec.rig, rec.body, rec.frames, rec.init_T, options, sink, backgrounds=H.backgrounds(rec, "clip"),
          first_frame=rec.first_frame)
    return sink.frames


def test_harness_plot_and_table(tmp_path):
    runs = [H.Run(name, np.arange(50), 5 + k * np.linspace(0, 196, 50), 10 + k * np.linspace(0, 400, 50),
                  ["ok"] * 50, 1.0, 50.0, {}) for k, name in enumerate(["on", "off"])]
    out = tmp_path / "drift.png"
    H.plot([("a recording", runs)], str(out))
    assert out.stat().st_size > 10_000
    s = runs[1].summary(last=10)
    assert s["frames_to_loss"] == 24 and s["frames_over_100mm"] == 26 and s["mean_last10_mm"] > 150
    assert s["frames_joint_over_100mm"] == 38     # worst joint 10 + 400 k / 49 mm over 100 from k = 12
    table = H.format_table([("rec", r.name, r.summary()) for r in runs])
    assert table.count("\n") == 3 and "frames_to_loss" in table


def test_harness_curves_merge_by_recording(tmp_path):
    """--replot a,b: the panels of two runs joined by recording; b's configuration replaces a's."""
    def runs(names, level):
        return [H.Run(n, np.arange(20), np.full(20, level + k), np.full(20, 2.0 * (level + k)), ["ok"] * 20, 1.0, 30.0,
                      {}) for k, n in enumerate(names)]

    a = [("punch60: x", runs(["paper", "defaults"], 10.0)), ("kick60: y", runs(["paper"], 20.0))]
    b = [("punch60: x", runs(["defaults", H.NO_CLIP], 40.0))]
    merged = H.merge_panels(a, b)
    assert [lab for lab, _ in merged] == ["punch60: x", "kick60: y"]
    got = {r.name: float(r.joint_mean_mm[0]) for r in merged[0][1]}
    assert got == {"paper": 10.0, "defaults": 40.0, H.NO_CLIP: 41.0}
    pa, pb = tmp_path / "a.npz", tmp_path / "b.npz"
    H._save_curves(a, str(pa))
    H._save_curves(b, str(pb))
    out, js = tmp_path / "m.png", tmp_path / "m.json"
    assert H.main(["--replot", f"{pa},{pb}", "--out", str(out), "--json", str(js)]) == 0
    import json

    rows = json.loads(js.read_text())
    assert [(r["recording"], r["configuration"], r["mean_mm"]) for r in rows] == [
        ("punch60", "paper", 10.0), ("punch60", "defaults", 40.0), ("punch60", H.NO_CLIP, 41.0),
        ("kick60", "paper", 20.0)]
    assert H.background_of(H.NO_CLIP) == "median" and H.background_of("defaults") == "clip"


def test_harness_start_at_cuts_the_recording_at_its_true_pose(rec):
    """``--starts``: the same recording tracked from a later frame, from the truth's pose there."""
    cut = H.start_at(rec, 5)
    assert len(cut.frames) == len(rec.frames) - 5 and cut.frames[0] is rec.frames[5]
    assert cut.truth[0] is rec.truth[5] and cut.first_frame == rec.first_frame + 5
    np.testing.assert_array_equal(cut.init_T, rec.truth[5].T_array(rec.body))
    assert H.start_at(rec, 0) is rec
    with pytest.raises(ValueError, match=f"start frame {FRAMES} outside the recording's {FRAMES} frames"):
        H.start_at(rec, FRAMES)


def test_harness_scenario_selection_and_codec_variants():
    names = [s.name for s in H.select_scenarios("fast")]
    assert names == [s.name for s in H.FAST]
    long = H.select_scenarios("long", long_frames=500)
    assert [(s.name, s.frames) for s in long] == [("long3000", 500)]
    lossy = H.select_scenarios("punch60,kick60", codec="mjpg")
    assert [(s.name, s.motion, s.fps, s.codec) for s in lossy] == [("punch60_mjpg", "punch", 60.0, "mjpg"),
                                                                  ("kick60_mjpg", "kick", 60.0, "mjpg")]
    assert lossy[0].sim_options().codec == "mjpg"
    with pytest.raises(SystemExit, match="unknown scenario 'punch'"):
        H.select_scenarios("punch")


def test_an_unexplained_silhouette_is_written_degraded(rec, monkeypatch):
    """From frame 32 a box the background model does not know stands beside the subject in every view:
    the silhouettes no longer fit and no re-fit can mend them, so those frames are written
    ``degraded`` (flag silhouette_mismatch; the reference needs 30 ok frames); the frames before stay
    ok, and the tracking itself is that of an ok frame: the poses equal a run that writes them ok."""
    import mvtrack.keyframes as kf

    boxed = replace(rec)
    frames = [list(v) for v in rec.frames]
    for k in range(32, len(frames)):
        for i, v in enumerate(frames[k]):
            v = v.copy()
            v[190:215, 40:60] = (40, 200, 230)   # a box on the floor, left of the subject
            frames[k][i] = v
    boxed.frames = frames
    boxed.init_T = rec.truth[0].T_array(rec.body)
    out = _track(boxed, ON)
    st = [f.status for f in out]
    assert all(s == "ok" for s in st[:32]), st[:32]
    assert st[33:].count("degraded") >= 0.8 * len(st[33:]), st
    assert all("silhouette_mismatch" in f.extra["flags"] for f in out if f.status == "degraded")
    monkeypatch.setattr(kf, "MISMATCH_STATUS", False)
    plain = _track(boxed, ON)
    assert all(f.status == "ok" for f in plain[32:] if "silhouette_low" not in f.extra["flags"])
    for a, b in zip(out, plain):
        for name in a.parts:
            np.testing.assert_array_equal(a.parts[name], b.parts[name])


def test_a_camera_exposure_change_keeps_the_track(rec, monkeypatch):
    """Every camera's automatic exposure brightens the picture by 15 % over frames 20-24: the
    background model is compared at the frames' gain, so the silhouettes and the track stay as
    they were; without the gain the brightened room is foreground everywhere and the track is lost."""
    import mvtrack.silhouette as S

    bright = replace(rec)
    frames = []
    for k, views in enumerate(rec.frames):
        g = 1.0 + 0.15 * min(1.0, max(0.0, (k - 19) / 5.0))
        frames.append([np.clip(v.astype(np.float32) * g, 0, 255).astype(np.uint8) for v in views])
    bright.frames = frames
    bright.init_T = rec.truth[0].T_array(rec.body)
    clean = replace(rec)
    clean.init_T = bright.init_T
    e_clean = H.run(clean, ON, "clean").joint_mean_mm
    run = H.run(bright, ON, "exposure")
    assert all(s == "ok" for s in run.status), run.status
    assert np.mean(run.joint_mean_mm) < 1.5 * np.mean(e_clean) + 3.0, (np.mean(run.joint_mean_mm), np.mean(e_clean))
    monkeypatch.setattr(S, "global_gain", lambda *a, **k: None)
    off = H.run(bright, ON, "no gain")
    assert sum(s != "ok" for s in off.status) > 10 or np.mean(off.joint_mean_mm) > 3 * np.mean(e_clean)


def test_h264_recordings_need_an_ffmpeg_and_say_so(tmp_path, monkeypatch):
    """OpenCV's wheels write no H.264: the harness transcodes with an external ffmpeg; without one the
    error says how to get one. The transcoded files are what the recording reads."""
    import builtins
    import shutil

    real_import = builtins.__import__

    def no_imageio(name, *a, **k):
        if name == "imageio_ffmpeg":
            raise ImportError(name)
        return real_import(name, *a, **k)

    monkeypatch.setenv(H.ENV_FFMPEG, "")
    monkeypatch.setattr(builtins, "__import__", no_imageio)
    monkeypatch.setattr(shutil, "which", lambda _: None)
    with pytest.raises(H.InputError, match="an H.264 recording needs an ffmpeg with libx264: set MVTRACK_FFMPEG="):
        H._ffmpeg()
    monkeypatch.setenv(H.ENV_FFMPEG, "/opt/my/ffmpeg")
    assert H._ffmpeg() == "/opt/my/ffmpeg"
    sc = H.select_scenarios("kick60", codec="h264")[0]
    assert sc.name == "kick60_h264" and sc.sim_options().codec == "ffv1"   # simulated lossless, then transcoded
    (tmp_path / "video.avi").write_bytes(b"")
    assert H.recording_video(str(tmp_path)) == str(tmp_path / "video.avi")
    (tmp_path / "video.mp4").write_bytes(b"")
    assert H.recording_video(str(tmp_path)) == str(tmp_path / "video.mp4")
