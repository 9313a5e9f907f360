"""The key-frame policy's state: its records and its long memory of the overlaps, live and resumed."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mvtrack import keyframes as kf
from mvtrack.resume import RECENT_RECORDS
from mvtrack.tracker import FLAG_MISMATCH, STATUS_LOST, STATUS_OK


def _policy(fps: float = 60.0) -> kf.KeyFrames:
    tracker = SimpleNamespace(renderer=None, cameras=[SimpleNamespace(name="cam1")],
                              anchors=SimpleNamespace(bad_views=set(), filler=None, holes=None))
    return kf.KeyFrames(tracker, fps)


def _records(ious, status=STATUS_OK, flags=()):
    return [(status, list(flags), {"iou": float(v), "iou_min": float(v)}) for v in ious]


def test_the_long_memory_keeps_what_good_fits_reached_after_the_recent_reference_followed_a_wrong_pose():
    pol = _policy(60.0)
    assert pol.long_iou.maxlen == round(kf.LONG_MEMORY_S * 60.0)
    good, wrong = np.full(900, 0.95), np.full(300, 0.86)
    pol.restore(_records(np.concatenate([good, wrong])))
    # the recent reference (the last IOU_HISTORY ok frames) has followed the wrong pose ...
    assert pol.reference == pytest.approx(0.86)
    assert pol.reference - kf.IOU_ACCEPT_DROP < 0.86   # (the recent flag does not fire)
    # ... the long one has not: 0.86 is more than LONG_MISMATCH_DROP below it
    expected = np.quantile(np.concatenate([good, wrong]), kf.IOU_REFERENCE_QUANTILE)
    assert pol.reference_long == pytest.approx(expected) == pytest.approx(0.95)
    assert 0.86 < pol.reference_long - kf.LONG_MISMATCH_DROP


def test_frames_not_written_ok_are_not_in_the_long_memory():
    pol = _policy(60.0)
    recs = _records(np.full(100, 0.95)) + _records(np.full(50, 0.5), flags=[FLAG_MISMATCH]) \
        + _records(np.full(50, 0.4), status=STATUS_LOST)
    pol.restore(recs)
    assert [v for v in pol.long_iou if v is not None] == [0.95] * 100
    assert pol.reference_long == pytest.approx(0.95)


def test_the_long_memory_needs_a_history():
    pol = _policy(60.0)
    pol.restore(_records(np.full(kf.IOU_HISTORY - 1, 0.95)))
    assert pol.reference_long == -np.inf
    pol.restore(_records(np.full(kf.IOU_HISTORY, 0.95)))
    assert pol.reference_long == pytest.approx(0.95)


@pytest.mark.parametrize("fps", [2.0, 30.0, 120.0, 1000.0])
def test_a_resumed_policy_has_the_state_of_the_uninterrupted_one(fps, rng):
    n = 3000
    ious = rng.uniform(0.8, 0.97, n)
    status = rng.choice([STATUS_OK, STATUS_OK, STATUS_OK, STATUS_LOST], n)
    recs = [(st, [FLAG_MISMATCH] if v < 0.82 else [], {"iou": float(v)}) for st, v in zip(status, ious)]
    live = _policy(fps)
    for st, fl, t in recs:
        live._remember(st, frozenset(fl), dict(t))
    resumed = _policy(fps)
    resumed.restore(recs[-RECENT_RECORDS:])   # what mvtrack.resume hands back
    assert list(resumed.records) == list(live.records) and len(live.records) == kf.RECENT
    assert list(resumed.long_iou) == list(live.long_iou)
    assert live.long_iou.maxlen <= RECENT_RECORDS
    assert resumed.reference_long == live.reference_long


def test_the_long_memory_is_not_consulted_while_the_holes_fill():
    pol = _policy(60.0)
    pol.restore(_records(np.concatenate([np.full(900, 0.95), np.full(300, 0.86)])))
    assert pol._long_mismatch(0.86) and not pol._long_mismatch(0.9)
    pol.tracker.anchors.filler = object()   # --fill-holes learning the background in the holes
    assert not pol._long_mismatch(0.86)


def test_refit_levels_count_from_refit_rows():
    """Re-fits work from about REFIT_ROWS rows whatever the views' size: the offset is the deepest
    pyramid level of the smallest view that keeps at least REFIT_ROWS rows."""
    from types import SimpleNamespace

    from mvtrack.keyframes import REFIT_ROWS, refit_level_offset

    def cams(*rows):
        return [SimpleNamespace(height=r) for r in rows]

    assert REFIT_ROWS == 240
    assert refit_level_offset(cams(240)) == 0
    assert refit_level_offset(cams(120)) == 0
    assert refit_level_offset(cams(479)) == 0
    assert refit_level_offset(cams(480)) == 1
    assert refit_level_offset(cams(720)) == 1
    assert refit_level_offset(cams(1080)) == 2
    assert refit_level_offset(cams(1080, 480)) == 1     # the smallest view decides


def _views_policy(fps=60.0, n_views=4):
    tracker = SimpleNamespace(renderer=None, cameras=[SimpleNamespace(name=f"cam{k + 1}") for k in range(n_views)],
                              anchors=SimpleNamespace(bad_views=set(), filler=None, holes=None))
    pol = kf.KeyFrames(tracker, fps)
    pol.bad_views = set()
    pol.partial_views = set(range(n_views))   # every view's median held part of the subject
    return pol


def _view_records(rows):
    return [(STATUS_OK, [], {"iou": float(np.nanmean([np.nan if v is None else v for v in r])),
                             "iou_views": list(r)}) for r in rows]


def test_a_view_whose_silhouettes_stop_matching_is_no_longer_used(caplog):
    """One view's overlap far below the others' for VIEW_LOST_S: its silhouettes are dropped, live and
    when a run resumes from the written records; a recovery in between, the others' low overlap (the
    pose may be wrong) or too few other views keep it."""
    n = int(round(kf.VIEW_LOST_S * 60.0))
    assert n == 30 and kf.VIEW_LOST_MIN_FRAMES <= n <= kf.RECENT
    bad = (0.97, 0.30, 0.96, 0.95)
    live = _views_policy()
    for k, rec in enumerate(_view_records([bad] * n)):
        assert live.bad_views == set(), k
        live._remember(*rec[:2], rec[2])
        live._drop_lost_views(100 + k)
    assert live.bad_views == {1} and live.tracker.anchors.bad_views == {1}
    assert "track: cam2: the silhouettes have matched the model far worse than the other views' for 0.5 s " \
           "(IoU 0.30 against 0.96 at frame 129)" in caplog.text
    resumed = _views_policy()
    resumed.restore(_view_records([bad] * n))
    assert resumed.bad_views == {1}
    resumed = _views_policy()
    resumed.restore(_view_records([bad] * (n - 1)))
    assert resumed.bad_views == set()
    for rows in ([bad] * 10 + [(0.97, 0.70, 0.96, 0.95)] + [bad] * (n - 11),   # recovered once
                 [(0.84, 0.30, 0.84, 0.84)] * n,                              # the others low too
                 [(0.97, 0.30, None, None)] * n):                             # one other view
        pol = _views_policy()
        pol.restore(_view_records(rows))
        assert pol.bad_views == set(), rows[0]
    # a view whose background held none of the subject (an occluder passing, say) is never dropped
    pol = _views_policy()
    pol.partial_views = {0, 2, 3}
    pol.restore(_view_records([bad] * n))
    assert pol.bad_views == set()


def _decision_policy(monkeypatch, iou_before: float, iou_refit: float, history: float = 0.92, fps: float = 60.0):
    """A policy of 4 views whose recent ok frames reached ``history``; the frame to check measures
    ``iou_before`` and its re-fit ``iou_refit`` (the fit itself replaced by a pose marker)."""
    from mvtrack.kinematics import Pose

    requests = []
    anchors = SimpleNamespace(bad_views=set(), filler=None, holes=None, template_on=False,
                              next_frame=[SimpleNamespace(mask=np.ones((4, 4), bool)) for _ in range(4)],
                              request_templates=lambda: requests.append(1))
    tracker = SimpleNamespace(renderer=None, skip=set(), anchors=anchors,
                              cameras=[SimpleNamespace(name=f"cam{k + 1}") for k in range(4)])
    pol = kf.KeyFrames(tracker, fps)
    pol.bad_views = set()
    pol.restore(_records(np.full(kf.IOU_HISTORY, history)))
    tracked = Pose(np.tile(np.eye(3), (12, 1, 1)), np.zeros(3))
    refitted = Pose(np.tile(np.eye(3), (12, 1, 1)), np.array([0.01, 0.0, 0.0]))
    monkeypatch.setattr(pol, "ious", lambda pose, masks: np.full(4, iou_refit if pose is refitted else iou_before))
    monkeypatch.setattr(pol, "_refit", lambda pose, masks, strong=False, search=False: (refitted, np.full(4, iou_refit)))
    monkeypatch.setattr(pol, "_largest_move", lambda a, b: 0.01)
    monkeypatch.setattr(pol, "_trunk_turn", lambda a, b: 0.0)
    return pol, tracked, refitted


def _frame_result(status=STATUS_OK):
    from mvtrack.tracker import FrameResult

    return FrameResult(status, 1.0, 1.0, 1000, 3, 10.0, [], {}, {})


@pytest.mark.parametrize("fps, gain, outcome", [(60.0, 0.002, "kept"), (60.0, 0.007, "kept"),
                                              (60.0, kf.IOU_GAIN, "accepted"), (120.0, 0.03, "accepted"),
                                              (30.0, 0.002, "kept"), (30.0, 0.007, "accepted")])
def test_an_ok_frame_keeps_its_pose_unless_the_refit_gains(monkeypatch, fps, gain, outcome):
    """A degraded ok frame's re-fit replaces the tracked pose only when it raises the overlap by
    IOU_GAIN (the silhouettes' noise is no correction; below LOW_RATE_FPS by IOU_GAIN_LOW_RATE); a kept
    re-fit counts for the back-off."""
    before = 0.92 - kf.IOU_DROP - 0.01          # degraded, above the recovery bound
    pol, tracked, refitted = _decision_policy(monkeypatch, before, before + gain, fps=fps)
    pose, res = pol.check(100, tracked, tracked, _frame_result(), lost=False)
    assert res.terms["refit"] == outcome
    assert pose is (tracked if outcome == "kept" else refitted)
    assert res.status == STATUS_OK
    assert ("refit" in res.flags) == (outcome == "accepted")
    assert ("silhouette_degraded" in res.flags) == (outcome == "kept")
    if outcome == "kept":
        assert pol.fails(False) == 1 and pol.since_fail(False) == 1


@pytest.mark.parametrize("fps, status, outcome", [(60.0, STATUS_OK, "failed"), (120.0, STATUS_OK, "failed"),
                                                  (30.0, STATUS_OK, "improved"), (60.0, STATUS_LOST, "improved")])
def test_from_50_fps_an_ok_frame_takes_a_refit_only_when_it_recovers_the_overlap(monkeypatch, fps, status, outcome):
    """A re-fit that raises a degraded frame's overlap but stays below the recovery bound replaces the
    pose of a frame that is not ok, and below LOW_RATE_FPS of an ok frame too; from that rate up
    an ok frame keeps its tracked pose (measured against the truth: such re-fits were farther from it)."""
    bound = 0.92 - kf.IOU_ACCEPT_DROP
    before = bound - 0.05
    pol, tracked, refitted = _decision_policy(monkeypatch, before, before + 0.02, fps=fps)
    pose, res = pol.check(100, tracked, tracked, _frame_result(status), lost=status != STATUS_OK)
    assert res.terms["refit"] == outcome
    assert pose is (refitted if outcome == "improved" else tracked)
    assert ("refit" in res.flags) == (outcome == "improved")
    if status == STATUS_OK:
        assert res.status == STATUS_OK
    else:
        assert res.status == STATUS_LOST and "refit_failed" in res.flags


def test_a_lost_frame_is_recovered_by_a_refit_that_reaches_the_recovery_bound(monkeypatch):
    """The gain is asked of ok frames only: a lost frame's re-fit that reaches the bound recovers it,
    and a lost frame whose overlap is already there is recovered as it is, without a re-fit."""
    bound = 0.92 - kf.IOU_ACCEPT_DROP
    pol, tracked, refitted = _decision_policy(monkeypatch, bound - 0.05, bound + 0.001)
    pose, res = pol.check(100, tracked, tracked, _frame_result(STATUS_LOST), lost=True)
    assert pose is refitted and res.terms["refit"] == "accepted" and res.status == STATUS_OK
    assert "recovered" in res.flags
    pol, tracked, refitted = _decision_policy(monkeypatch, bound + 0.001, bound + 0.002)
    pose, res = pol.check(100, tracked, tracked, _frame_result(STATUS_LOST), lost=True)
    assert res.status == STATUS_OK and "recovered" in res.flags


def test_a_lost_frame_is_refitted_from_the_last_trusted_frame_not_a_degraded_one(monkeypatch):
    """The second start of a lost frame's re-fit is the last frame written ok that the silhouettes did
    not call degraded: a degraded frame whose re-fit was kept leaves it as it was, a trusted one sets it,
    and a lost frame whose first re-fit fails is re-fitted from it."""
    before = 0.92 - kf.IOU_DROP - 0.01          # degraded, above the recovery bound
    pol, tracked, refitted = _decision_policy(monkeypatch, before, before + 0.002)
    pose, res = pol.check(100, tracked, tracked, _frame_result(), lost=False)
    assert res.terms["refit"] == "kept" and "silhouette_degraded" in res.flags
    assert pol.last_ok is None
    pol, tracked, refitted = _decision_policy(monkeypatch, 0.92, 0.92)
    pose, res = pol.check(100, tracked, tracked, _frame_result(), lost=False)
    assert "refit" not in res.terms and pol.last_ok is tracked
    # a lost frame: the first re-fit (from the tracked pose) fails, the second starts at last_ok
    starts = []
    bound = 0.92 - kf.IOU_ACCEPT_DROP
    monkeypatch.setattr(pol, "ious", lambda pose, masks: np.full(4, bound - 0.1))
    monkeypatch.setattr(pol, "_refit", lambda pose, masks, strong=False, search=False:
                        (starts.append(pose), (refitted, np.full(4, bound - 0.05)))[1])
    lost_pose = refitted
    pose, res = pol.check(101, tracked, lost_pose, _frame_result(STATUS_LOST), lost=True)
    assert starts == [lost_pose, tracked]


@pytest.mark.parametrize("lost", [False, True])
def test_a_bad_solve_after_an_ok_frame_may_not_turn_the_trunk(monkeypatch, lost):
    """A frame whose solve jumped right after an ok frame is confirmed or recovered only by a pose
    whose trunk is within REFIT_MAX_TRUNK_TURN of the previous frame's: the silhouettes confirm a
    turned trunk as well (the H.264 punch without a clip, docs/robustness.md, Session 14). The jumped
    pose and its re-fit are turned here, the re-fit from the last ok frame is not, and is taken. During
    a loss (``lost``) no such bound holds: the jumped pose is confirmed as it is."""
    from mvtrack.kinematics import Pose

    bound = 0.92 - kf.IOU_ACCEPT_DROP
    pol, previous, refitted = _decision_policy(monkeypatch, bound + 0.01, bound + 0.01)
    jumped = Pose(np.tile(np.eye(3), (12, 1, 1)), np.array([0.0, 0.02, 0.0]))
    alt = Pose(np.tile(np.eye(3), (12, 1, 1)), np.array([0.0, 0.0, 0.01]))
    pol.last_ok, pol.last_ok_frame = previous, 99
    starts = []
    monkeypatch.setattr(pol, "_refit", lambda pose, masks, strong=False, search=False:
                        (starts.append(pose), (refitted if pose is jumped else alt, np.full(4, bound + 0.01)))[1])
    monkeypatch.setattr(pol, "_trunk_turn", lambda a, b: kf.REFIT_MAX_TRUNK_TURN + 0.3
                        if a is previous and (b is jumped or b is refitted) else 0.0)
    pose, res = pol.check(100, previous, jumped, _frame_result(STATUS_LOST), lost=lost)
    assert res.status == STATUS_OK and "recovered" in res.flags
    if lost:
        assert pose is jumped
    else:
        assert pose is alt and starts == [jumped, previous] and res.terms["refit"] == "accepted"
    # a jumped pose whose trunk stayed is confirmed as it is
    monkeypatch.setattr(pol, "_trunk_turn", lambda a, b: 0.0)
    starts.clear()
    pose, res = pol.check(101, previous, jumped, _frame_result(STATUS_LOST), lost=False)
    assert pose is jumped and res.status == STATUS_OK and "recovered" in res.flags


@pytest.mark.parametrize("turn, kept", [(0.3, True), (kf.REFIT_MAX_TRUNK_TURN + 0.4, False)])
def test_a_refit_that_does_not_recover_may_not_turn_the_trunk(monkeypatch, turn, kept):
    """A lost frame's re-fit that raises the overlap without reaching the recovery bound replaces the
    pose ("improved": the next re-fit starts closer) only if it turns no trunk part by more than
    REFIT_MAX_TRUNK_TURN (a body seen from behind fits a silhouette as well); one that recovers the
    frame may turn it."""
    bound = 0.92 - kf.IOU_ACCEPT_DROP
    pol, tracked, refitted = _decision_policy(monkeypatch, bound - 0.10, bound - 0.05)
    monkeypatch.setattr(pol, "_trunk_turn", lambda a, b: turn)
    pose, res = pol.check(100, tracked, tracked, _frame_result(STATUS_LOST), lost=True)
    assert res.terms["refit"] == ("improved" if kept else "failed")
    assert pose is (refitted if kept else tracked)
    assert res.status == STATUS_LOST and "refit_failed" in res.flags
    pol, tracked, refitted = _decision_policy(monkeypatch, bound - 0.05, bound + 0.001)
    monkeypatch.setattr(pol, "_trunk_turn", lambda a, b: turn)
    pose, res = pol.check(100, tracked, tracked, _frame_result(STATUS_LOST), lost=True)
    assert pose is refitted and res.terms["refit"] == "accepted" and "recovered" in res.flags


@pytest.mark.parametrize("fps, chased", [(30.0, True), (kf.LOW_RATE_FPS, False), (60.0, False)])
def test_below_50_fps_a_degraded_frame_right_after_an_accepted_refit_is_refitted_at_once(monkeypatch, fps, chased):
    """Ok frames are re-fitted at most every REFIT_MIN_GAP frames, but below LOW_RATE_FPS a
    degraded frame right after an accepted re-fit is re-fitted at once (a 30 fps whip outruns the flow
    within a frame); not after a re-fit that failed, nor a frame later."""
    before = 0.92 - kf.IOU_DROP - 0.01          # degraded, above the recovery bound
    for last, gap, expect in (("accepted", 0, chased), ("failed", 0, False), ("accepted", 1, False)):
        pol, tracked, refitted = _decision_policy(monkeypatch, before, before + 0.03, fps=fps)
        pol._remember(STATUS_OK, frozenset({"refit"} if last == "accepted" else ()),
                      {"iou": 0.92, "iou_min": 0.92, "refit": last})
        for _ in range(gap):
            pol._remember(STATUS_OK, frozenset(), {"iou": 0.92, "iou_min": 0.92})
        assert pol.since_refit == 1 + gap
        pose, res = pol.check(100, tracked, tracked, _frame_result(), lost=False)
        assert ("refit" in res.terms) == expect, (last, gap)
        assert pose is (refitted if expect else tracked)


@pytest.mark.parametrize("before, after, turn, outcome", [
    (0.85, 0.915, 1.0, "accepted"),                                   # restores: a drifted trunk turned back
    (0.85, 0.915, kf.REFIT_MAX_TRUNK_TURN_RESTORE + 0.2, "failed"),   # ... not turned round
    (0.87, 0.89, 1.0, "failed"),                                      # no restoring gain: 0.6 rad holds
    (0.87, 0.89, kf.REFIT_MAX_TRUNK_TURN - 0.1, "accepted")])
def test_a_refit_that_restores_the_overlap_may_turn_a_drifted_trunk_back(monkeypatch, before, after, turn, outcome):
    """An ok frame's re-fit may turn no trunk part by more than REFIT_MAX_TRUNK_TURN (silhouettes do not
    tell front from back), but below LOW_RATE_FPS one that restores a degraded frame's overlap to near
    the reference may turn it by up to REFIT_MAX_TRUNK_TURN_RESTORE: a turned-round trunk is half a turn
    off. At 60 frames/s the 0.6 rad bound holds for every re-fit of an ok frame."""
    for fps in (30.0, 60.0):
        pol, tracked, refitted = _decision_policy(monkeypatch, before, after, fps=fps)
        monkeypatch.setattr(pol, "_trunk_turn", lambda a, b: turn if b is refitted else 0.0)
        pose, res = pol.check(100, tracked, tracked, _frame_result(), lost=False)
        want = outcome if fps < kf.LOW_RATE_FPS or turn <= kf.REFIT_MAX_TRUNK_TURN else "failed"
        assert res.terms["refit"] == want, fps
        assert pose is (refitted if want == "accepted" else tracked)


@pytest.mark.parametrize("holes, fps, accepted", [(False, 60.0, True), (True, 60.0, False), (True, 30.0, True)])
def test_a_refit_that_wins_back_most_of_the_shortfall_is_a_correction(monkeypatch, holes, fps, accepted):
    """A degraded frame's re-fit that wins back half of its overlap's shortfall from the reference
    (IOU_RESTORE_FRACTION) may move a limb farther than the locality bound: where no view has
    first-frame holes, and below LOW_RATE_FPS in views with holes too (their overlaps take each pose's
    own silhouette in the holes)."""
    pol, tracked, refitted = _decision_policy(monkeypatch, 0.80, 0.87, fps=fps)   # reference 0.92: 0.07 of 0.12
    if holes:
        pol.holes = [np.eye(4, dtype=bool)] * 4
        assert pol._has_holes()
    monkeypatch.setattr(pol, "_largest_move", lambda a, b: 0.5)
    pose, res = pol.check(100, tracked, tracked, _frame_result(), lost=False)
    assert res.terms["refit"] == ("accepted" if accepted else "failed")
    assert pose is (refitted if accepted else tracked)
    # half of the shortfall not won back: a move that large is another solution, not a correction
    pol, tracked, refitted = _decision_policy(monkeypatch, 0.80, 0.85, fps=fps)
    monkeypatch.setattr(pol, "_largest_move", lambda a, b: 0.5)
    pose, res = pol.check(100, tracked, tracked, _frame_result(), lost=False)
    assert res.terms["refit"] == "failed" and pose is tracked


@pytest.mark.parametrize("fps", [30.0, 60.0, 120.0])
def test_a_lost_frame_is_refitted_from_the_last_trusted_frame_only_while_it_is_recent(monkeypatch, fps):
    """The second start of a lost frame's re-fit is the last trusted frame's pose only up to
    LAST_OK_MAX_AGE_S after it (in fast motion an older pose is no closer than the tracked one, and
    each such re-fit is a strong one): later lost frames are re-fitted from their tracked pose alone."""
    pol, tracked, refitted = _decision_policy(monkeypatch, 0.92, 0.92, fps=fps)
    pose, res = pol.check(100, tracked, tracked, _frame_result(), lost=False)
    assert pol.last_ok is tracked and pol.last_ok_frame == 100
    bound = 0.92 - kf.IOU_ACCEPT_DROP
    starts = []
    monkeypatch.setattr(pol, "ious", lambda pose, masks: np.full(4, bound - 0.1))
    monkeypatch.setattr(pol, "_refit", lambda pose, masks, strong=False, search=False:
                        (starts.append(pose), (refitted, np.full(4, bound - 0.05)))[1])
    age = int(np.floor(kf.LAST_OK_MAX_AGE_S * fps + 1e-9))
    assert age >= 3
    for frame, expected in [(100 + age, [refitted, tracked]), (101 + age, [refitted])]:
        starts.clear()
        pose, res = pol.check(frame, tracked, refitted, _frame_result(STATUS_LOST), lost=True)
        assert starts == expected, frame
        assert res.status == STATUS_LOST and "refit_failed" in res.flags
