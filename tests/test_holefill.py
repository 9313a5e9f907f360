"""The background behind the subject, learned while tracking (mvtrack.holefill).

The scene of tests/test_keyframe_holes.py: a background that holds the subject becomes the
first frame with the subject's place a hole. When the right arm is raised, the room shows
where it hung: after FILL_OBSERVATIONS trusted observations, FILL_LAG frames later, those
pixels take the room's colour and leave the hole.
"""

from __future__ import annotations

import re
import threading

import cv2
import numpy as np
import pytest
from test_keyframe_holes import _paint, _raised_arm, _scene
from test_resume import N_FRAMES, cap, lines_of, track_args  # noqa: F401  (cap: the fixture)

from mvtrack import holefill
from mvtrack.holefill import FILL_EVERY, FILL_LAG, FILL_OBSERVATIONS, HoleFiller
from mvtrack.silhouette import disc
from mvtrack.kinematics import forward_kinematics


def _filled_scene(body, rng):
    tr, kf, T, pose, views, room, renders = _scene(body, rng, subject_in_background=True, fill_holes=True)
    kf.find_holes(views, T)
    kf.start_filler()
    moved = _raised_arm(body, pose)
    renders1 = tr.renderer.render_all(forward_kinematics(body, moved))
    views1 = _paint(renders1, room)
    return tr, kf, renders, renders1, views1, room


def _observe(f, frames, renders, views, trusted=True, views_at=None):
    for k in frames:
        v = views if views_at is None else views_at(k)
        f.learn(k, trusted, renders, [f.colours(vi, x) for vi, x in enumerate(v)])


def test_the_place_the_arm_left_takes_the_rooms_colour_after_the_lag(body, rng):
    tr, kf, renders0, renders1, views1, room = _filled_scene(body, rng)
    f = tr.anchors.filler
    assert f is not None and f.active
    last = (FILL_OBSERVATIONS - 1) * FILL_EVERY      # the observation that completes the count
    _observe(f, range(last + 1), renders1, views1)
    before, after = f.models(last + FILL_LAG - 1), f.models(last + FILL_LAG)
    holes_before, holes_after = f.holes(last + FILL_LAG - 1), f.holes(last + FILL_LAG)
    assert all(a is b for a, b in zip(before, f.base))
    left = 0
    for vi, ((lab0, _), (lab1, _)) in enumerate(zip(renders0, renders1)):
        hole0 = kf_hole = holes_before[vi]
        assert kf_hole is not None
        filled = hole0 & ~(holes_after[vi] if holes_after[vi] is not None else np.zeros_like(hole0))
        grown = cv2.dilate((lab1 > 0).astype(np.uint8), disc(holefill.FILL_MARGIN_PX)) > 0
        # only pixels the moved model left (by the margin) are filled, each with the room's colour
        assert not np.any(filled & grown)
        np.testing.assert_array_equal(after[vi].mean[filled], room[vi][filled].astype(np.float32))
        np.testing.assert_array_equal(after[vi].mean[~filled], before[vi].mean[~filled])
        # ... and they are most of the arm's old place
        arm_left = (lab0 > 0) & ~grown & hole0
        if np.count_nonzero(arm_left) > 20:
            assert np.count_nonzero(filled & arm_left) > 0.9 * np.count_nonzero(arm_left)
            left += 1
        # the reader's masks: much of the arm's old place is foreground before (the first frame's
        # colours differ from the room's, except where the room is a shadow of them), background
        # from the lag on
        m_before = tr.anchors.prepare(views1, last + FILL_LAG - 1)[vi].mask
        m_after = tr.anchors.prepare(views1, last + FILL_LAG)[vi].mask
        inner = cv2.erode(filled.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        if inner.any():
            assert np.mean(m_after[inner]) < 0.1 and np.mean(m_before[inner]) > np.mean(m_after[inner]) + 0.3
    assert left >= 2   # the arm moved out of its place in at least two views


def test_one_observation_short_fills_nothing(body, rng):
    tr, kf, renders0, renders1, views1, room = _filled_scene(body, rng)
    f = tr.anchors.filler
    n = (FILL_OBSERVATIONS - 1) * FILL_EVERY
    _observe(f, range(n), renders1, views1)   # one observation short
    assert all(a is b for a, b in zip(f.models(n - 1 + FILL_LAG), f.base))


def test_untrusted_frames_fill_nothing(body, rng):
    tr, kf, renders0, renders1, views1, room = _filled_scene(body, rng)
    f = tr.anchors.filler
    _observe(f, range(10 * FILL_EVERY), renders1, views1, trusted=False)
    assert all(a is b for a, b in zip(f.models(10 * FILL_EVERY - 1 + FILL_LAG), f.base))


def test_colours_that_do_not_repeat_fill_nothing(body, rng):
    """Something that passes (a colour different at each observation) is not the background."""
    tr, kf, renders0, renders1, views1, room = _filled_scene(body, rng)
    f = tr.anchors.filler

    def views_at(k):   # another room at each frame
        r = np.random.default_rng(k)
        return _paint(renders1, [r.integers(0, 255, v.shape).astype(np.uint8) for v in views1])

    _observe(f, range(10 * FILL_EVERY), renders1, views1, views_at=views_at)
    changed = [np.count_nonzero(np.any(m.mean != b.mean, axis=2))
               for m, b in zip(f.models(10 * FILL_EVERY - 1 + FILL_LAG), f.base)]
    holes = sum(np.count_nonzero(h) for h in f.holes(0))
    # chance agreement of 4 uniform colours within the tolerance: a few pixels in a thousand
    assert sum(changed) < 0.01 * holes, (changed, holes)


def test_the_reader_waits_for_the_solve_and_close_releases_it(body, rng):
    tr, kf, renders0, renders1, views1, room = _filled_scene(body, rng)
    f = tr.anchors.filler
    got = []
    t = threading.Thread(target=lambda: got.append(f.models(FILL_LAG + 3)), daemon=True)
    t.start()
    t.join(0.3)
    assert t.is_alive() and not got          # frame 3 is not solved yet
    _observe(f, range(3), renders1, views1)
    t.join(0.3)
    assert t.is_alive()
    _observe(f, [3], renders1, views1)
    t.join(2.0)
    assert not t.is_alive() and len(got) == 1
    # close() lets a reader that waits for frames nobody will solve go
    t2 = threading.Thread(target=lambda: got.append(f.models(FILL_LAG + 50)), daemon=True)
    t2.start()
    t2.join(0.2)
    assert t2.is_alive()
    f.close()
    t2.join(2.0)
    assert not t2.is_alive()


def test_no_filler_with_a_clean_background_or_when_off(body, rng):
    tr, kf, T, pose, views, room, renders = _scene(body, rng, subject_in_background=False, fill_holes=True)
    kf.find_holes(views, T)
    kf.start_filler()
    assert kf.holes is None and tr.anchors.filler is None
    tr, kf, T, pose, views, room, renders = _scene(body, rng, subject_in_background=True, fill_holes=False)
    kf.find_holes(views, T)
    kf.start_filler()
    assert kf.holes is not None and tr.anchors.filler is None
    from mvtrack.tracker import TrackOptions

    assert TrackOptions().fill_holes   # on by default (session 8)


def test_mismatched_arguments_are_an_error():
    with pytest.raises(ValueError, match="one model, hole and tolerance per view, got 2, 1, 1"):
        HoleFiller([None, None], [None], [12.0])


def test_track_fill_holes_is_deterministic_and_changes_the_result(cap, tmp_path):
    """``mvtrack track --fill-holes`` on a capture whose temporal median holds the subject: it learns
    background pixels, and two runs give the same lines (the reader's masks use what the solve learned
    at a fixed lag, whatever the threads' timing)."""
    from click.testing import CliRunner

    from mvtrack.cli import main

    runner = CliRunner()
    outs = []
    learned = []
    for k in range(2):
        out = tmp_path / f"poses{k}.jsonl"
        res = runner.invoke(main, track_args(cap, out, "--fill-holes"))
        assert res.exit_code == 0, res.output
        outs.append(lines_of(out))
        learned += [int(m.group(1)) for m in re.finditer(r"(\d+) background pixels learned", res.output)]
    assert len(outs[0]) == N_FRAMES
    assert outs[0] == outs[1]
    assert len(learned) == 2 and learned[0] == learned[1] > 100, learned


def test_track_fill_holes_resumes_exactly(cap, tmp_path):
    """A ``--fill-holes`` run cut short and resumed gives the lines of an uninterrupted run: the resumed
    run learns again, from the video and the output, what the interrupted one had observed (on this
    capture the pixels complete their observations after the cut: the counts must carry over)."""
    from click.testing import CliRunner

    from mvtrack.cli import main

    def learned(output):
        return [int(m.group(1)) for m in re.finditer(r"track: (\d+) background pixels learned", output)]

    runner = CliRunner()
    whole = tmp_path / "whole.jsonl"
    res = runner.invoke(main, ["-v", *track_args(cap, whole, "--fill-holes")])
    assert res.exit_code == 0, res.output
    n_whole = learned(res.output)
    assert len(n_whole) == 1 and n_whole[0] > 100, res.output
    out = tmp_path / "poses.jsonl"
    res = runner.invoke(main, ["-v", *track_args(cap, out, "--fill-holes", "--frames", "45")])
    assert res.exit_code == 0, res.output
    first = lines_of(out)
    res = runner.invoke(main, ["-v", *track_args(cap, out, "--fill-holes", "--resume")])
    assert res.exit_code == 0, res.output
    assert "track: 44 frames replayed" in res.output, res.output
    assert learned(res.output) == n_whole
    lines = lines_of(out)
    assert [x["frame"] for x in lines] == list(range(N_FRAMES))
    assert lines[:45] == first
    assert lines == lines_of(whole)
