"""Key frames of the tracker (issue 10): silhouette checks, re-fits, template refreshes.

After each frame's solve the model is rendered at the new pose (the render the
next frame needs anyway, so it is cached, not repeated) and its silhouette in
every view is compared with the foreground silhouette (IoU). Then:

* **re-fit**: when the overlap degrades (below the recent median by
  :data:`IOU_DROP`, or below :data:`IOU_FLOOR`) or the frame is not ok, the
  frame is re-fitted with the fit-init machinery (:func:`mvtrack.fitinit.fit_pose`,
  :meth:`FitOptions.refine`) from the current estimate. A re-fit that brings
  the overlap back (:data:`IOU_ACCEPT_DROP`, :data:`IOU_ACCEPT_FLOOR`) without a
  jump faster than a body moves makes the frame ok again, flagged ``refit``
  (a recovery: a lost track continues as ok); one that does not leaves a frame
  that was not ok as ``lost`` (``refit_failed``), and a frame whose overlap is
  below :data:`IOU_FLOOR` is never written as ok (``silhouette_low``).
* **template refresh**: a trusted frame (ok, overlap within
  :data:`IOU_TRUST_DROP` of the recent median) at least
  :data:`TEMPLATE_REFRESH_FRAMES` after the last registration re-registers the
  parts' appearance (:meth:`mvtrack.anchors.Anchors.register_templates`) at the
  next frame's start, from this frame's image and pose.

Everything is measured on the images only (no truth); the thresholds are
relative to the sequence's own recent overlaps, so a body model that fits a
real subject less well (a lower IoU throughout) is not re-fitted every frame.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import replace

import numpy as np

from .anchors import CachedRenderer
from .kinematics import Pose, pose_from_world
from .resume import RECENT_RECORDS, as_written
from .silhouette import disc

log = logging.getLogger(__name__)

#: A view whose foreground overlaps the model at the initial pose less than this has a bad background.
BACKGROUND_MIN_IOU = 0.7
#: Frames of written state the policy looks back on (its whole state; see KeyFrames).
RECENT = 64
#: Re-fit when the mean IoU falls this far below the median of the recent trusted frames ...
IOU_DROP = 0.03
#: ... or the worst view's IoU this far below its recent median ...
IOU_VIEW_DROP = 0.06
#: ... or this many frames after the last re-fit (0 = never by the clock).
REFIT_EVERY = 0
#: A re-fit of a frame that is ok replaces the tracked pose only when it raises the mean IoU by this;
#: otherwise the tracked pose is kept (outcome ``kept``: a failure for the back-off, no limb search
#: after it). On lossy video the true pose's overlap itself wanders by 0.03-0.05 (H.264: 0.92 at rest,
#: 0.87 in the punch, alternating between frame types), every such frame looks degraded, and accepting
#: every re-fit that merely reaches the recovery bound replaced the flow's pose by the silhouettes'
#: noise each 4 frames (a fit started at the truth lands 7.7 mm off on those masks, 3.8 on FFV1):
#: measured in docs/robustness.md, Session 10. 0.005 until Session 17; then, against the truth (each
#: re-fit's start and result in 76 harness runs, docs/robustness.md, Session 17), of the 78 re-fits of
#: ok frames at 60-120 frames/s that gained less than 0.01 and were accepted only 26 % came out closer
#: to it than the tracked pose (1.6 mm farther on average), those gaining 0.01-0.02 even, more a clear
#: correction: 0.01 took the 56 harness runs from 13.33 to 12.04 mm (27 better, 8 worse; runs missing
#: the goal 4 -> 2). Below LOW_RATE_FPS see IOU_GAIN_LOW_RATE.
IOU_GAIN = 0.01
#: ... or below this, whatever the recent frames did (and such a frame is never ok).
IOU_FLOOR = 0.45
#: A re-fit recovers the frame when its IoU is within this of the recent median ...
IOU_ACCEPT_DROP = 0.06
#: ... and at least this.
IOU_ACCEPT_FLOOR = 0.55
#: An ok frame whose mean IoU stays below the recovery bound (max(IOU_ACCEPT_FLOOR, reference -
#: IOU_ACCEPT_DROP)) once MISMATCH_MIN_HISTORY ok frames make the reference is written ``degraded``
#: (flag silhouette_mismatch). Measured over 24 harness runs (14 recordings, clip and median backgrounds,
#: lossy codecs): such frames' worst joint was > 100 mm off in 79 % (median 263 mm), the other frames'
#: in 11 % (median 20 mm). With 5 frames of history, the first frames of a track started at the
#: truth (IoU 1.0) set a reference no later frame reaches (a 16-frame test scene went degraded with
#: joints 25 mm off).
MISMATCH_STATUS = True
MISMATCH_MIN_HISTORY = 30
#: The long memory of the overlaps: an ok frame whose mean IoU is more than LONG_MISMATCH_DROP below the
#: IOU_REFERENCE_QUANTILE of the IoUs of the frames written ok over the last LONG_MEMORY_S seconds (at
#: least IOU_HISTORY of them; at most resume.RECENT_RECORDS frames) is written ``degraded`` too (flag
#: silhouette_mismatch). The recent reference follows a wrong pose that lasts: on the 3000-frame harness
#: sequence without a clip, forearms 0.2-0.3 m off inside the silhouettes for hundreds of frames, their
#: overlap 0.86-0.91 against 0.93-0.95 before, were written ok (48 % of the frames written ok had a joint
#: over 100 mm off). Only the status changes: the policy goes on as with an ok frame, the poses are the
#: same. (Used as the re-fits' reference as well, it measured worse: docs/robustness.md, Session 7.)
LONG_MEMORY_S = 20.0
LONG_MISMATCH_DROP = 0.07
#: A view that kept a background model holding part of the subject at the first frame (a partial hole,
#: see :meth:`KeyFrames.find_holes`) and whose silhouette overlaps the model less than VIEW_LOST_IOU
#: while the other views' median overlap is at least VIEW_LOST_OTHERS (at least two other views), on
#: every frame of the last VIEW_LOST_S seconds (at least VIEW_LOST_MIN_FRAMES frames, at most RECENT),
#: has a background model that no longer explains its scene: its silhouettes are not used from the next
#: frame on (as a view whose background does not explain the first frame; its flow equations stay).
#: Measured on 6 views of
#: 640x480 without a clip (a punch in place, MJPG): one view's temporal median held 26 % of the subject
#: at the first frame, and as the subject moved the median's copy of it became foreground: that view's
#: overlap fell from 0.82 to 0.30-0.38 while the other five stayed at 0.95-0.98, and 42 of 120 frames
#: were written degraded for it. (Other views are not dropped: what lowers their overlap for a while, a
#: person passing in front of one camera, passes.)
VIEW_LOST_IOU = 0.6
VIEW_LOST_OTHERS = 0.85
VIEW_LOST_S = 0.5
VIEW_LOST_MIN_FRAMES = 10
#: A frame is trusted for a template refresh when its IoU is within this of the recent median.
IOU_TRUST_DROP = 0.03
#: Ok frames whose IoUs form the reference, and its quantile.
IOU_HISTORY = 60
IOU_REFERENCE_QUANTILE = 0.8
#: Before that many trusted frames exist, the reference is this (a typical good fit).
IOU_DEFAULT = 0.8
#: Frames between template registrations (at least).
TEMPLATE_REFRESH_FRAMES = 30
#: A re-fit that moves the root farther than this (m) from the tracked estimate is not trusted.
REFIT_MAX_SHIFT = 0.15
#: ... of a frame that is not ok (a re-acquisition after the estimate went astray).
REFIT_MAX_SHIFT_LOST = 0.5
#: ... or turns a trunk part (root, parts with several children) by more than this (rad): silhouettes
#: do not tell front from back, a turned-around trunk fits them as well.
REFIT_MAX_TRUNK_TURN = 0.6
#: ... except, below LOW_RATE_FPS, for a re-fit that restores a degraded frame's overlap (see
#: IOU_RESTORE_DROP): up to this (rad). A trunk the silhouettes would have turned round is half a turn
#: off; a restoring re-fit that turns it by less undoes the tracker's drift (the 30 fps pitch without a
#: clip: the waist tracked 24 degrees off, its re-fit 12 degrees off and 36 degrees from the tracked
#: one, the mean joint error 70 -> 11 mm, refused by the 0.6 rad bound; docs/robustness.md, Session 16).
REFIT_MAX_TRUNK_TURN_RESTORE = 1.57
#: Use fit-init's limb search after a re-fit that did not bring the overlap back.
REFIT_SEARCH = True
#: A re-fit of a frame that is ok moves no part origin or marker farther than this (m), plus this
#: many metres per unit of IoU it gains (a large gain is a correction, a marginal one with a large
#: move another solution the silhouettes allow as well).
REFIT_MAX_MOVE = 0.08
REFIT_MOVE_PER_IOU = 2.0
#: ... but any move is a correction when the re-fit brings a degraded frame's IoU back to within this of
#: the reference, gaining at least this (measured on the simulated pitch: the tracked forearm flipped
#: in the whip, IoU 0.91 against a reference of 0.97; the re-fit, 0.975, moved the hand 0.46 m, back
#: to within 7 mm of the truth, and was refused by the move bound alone).
IOU_RESTORE_DROP = 0.015
IOU_RESTORE_GAIN = 0.03
#: ... or when it wins back at least this fraction of the frame's shortfall from the reference (motion
#: blur keeps even the true pose's overlap low: on the harness's 30 fps pitch, the limb search's
#: re-fits of frames 44 and 48 put a flipped forearm back, IoU 0.877 -> 0.940 and 0.801 -> 0.907
#: against a reference of 0.977, distal error down from 31 to 12 and 95 to 16 mm, and were refused).
IOU_RESTORE_FRACTION = 0.5
#: Views with silhouettes that such a correction needs (measured: with the temporal-median background
#: of a subject throwing in place, two of four views had none, and the overrides raised the pitch's
#: mean joint error from 21 to 58 mm).
RESTORE_MIN_VIEWS = 3
#: LM iterations of a re-fit per level (half and full resolution; measured: 6 is as good as 12
#: from a pose 5 cm off, in half the time).
REFIT_ITERATIONS = 6
#: Pyramid levels of the re-fit of a frame that is ok (fit-init's refine: half and full size).
REFIT_LEVELS = (1, 0)
#: ... and of a re-fit of a frame that is not ok (levels 2, 1, 0).
RECOVER_ITERATIONS = 12
#: The re-fits' levels are counted from the pyramid level nearest above this many rows, not from the
#: views' own size: views of 480 rows are re-fitted at 240 and 120 rows (level 0 is 320x240 for the
#: views the levels above were measured on). A re-fit renders every view at every LM trial step, so
#: its cost grows with the pixels (measured: 0.8 s a re-fit for 6 views of 640x480, against 0.1 s for
#: 4 of 320x240); at 240 rows a silhouette pixel is about 1.5 cm at 4 m, and the flow equations of
#: the full-size views align the pose finer after it.
REFIT_ROWS = 240
#: A lost frame's second re-fit starts from the last trusted frame's pose (:attr:`KeyFrames.last_ok`)
#: only while that frame is at most this old (s): a solve that jumped away from a frame that was ok
#: is brought back from it, but in fast motion a pose 0.1 s old is farther from the frame than the
#: tracked estimate (a hand at 10 m/s has moved a metre), and each such re-fit (a strong one, with
#: the limb search after a failure) cost 0.2-0.4 s. Measured on the 78 harness runs (56 at 60-120
#: frames/s, 24 at 30; session 18): every run tracked the same poses but one, the MJPG pitch from frame
#: 4 with the clip (14.8 -> 6.4 mm), and the runs with long losses ran 1.5-2.3 times as fast (run
#: interleaved: the H.264 pitch from frame 0 without a clip 31.2 and 20.3 s -> 12.5 and 9.7 s; the
#: limit at 0.2 s changed no run; docs/robustness.md, Session 18).
LAST_OK_MAX_AGE_S = 0.1
#: Frames between two re-fits of frames that are ok (the cost is bounded; a lost frame is re-fitted
#: at once).
REFIT_MIN_GAP = 4
#: Below this frame rate a whipping limb outruns the flow within a frame (at 30 frames/s a forearm
#: moves 0.3 m a frame, blurred), and the re-fits chase it: a degraded frame right after an accepted
#: re-fit is re-fitted at once (the flow that followed the re-fit lost the limb it put back), a re-fit
#: that wins back half of a degraded frame's shortfall is a correction in views with holes too, and one
#: that restores the overlap may turn a trunk part by up to REFIT_MAX_TRUNK_TURN_RESTORE. Measured on
#: the simulated 30 fps pitches (docs/robustness.md, Session 16): `mvtrack simulate --motion pitch`
#: seeds 0-3 without a clip 16.1 -> 8.1 mm, with one 11.1 -> 5.6; the harness's 24 runs at 30 frames/s
#: 17.9 -> 17.1. At 60 frames/s and more each rule measured worse or even on the 56 harness runs (the
#: first 14.64 -> 15.66 mm in Session 15; the other two 13.76 -> 13.89, 3 runs better, 4 worse).
#: From this rate up, a re-fit of an ok frame replaces the tracked pose only when it recovers the
#: overlap (``accepted``), not when it merely raises it (``improved``, which a frame that is not ok
#: keeps: the next re-fit starts closer). Measured against the truth (docs/robustness.md, Session 17):
#: at 60-120 frames/s the four improved re-fits of ok frames in 18 harness runs were all farther from
#: the truth than the tracked pose (by 1.2-3.5 mm; the H.264 spin from frame 0 with the clip lost an
#: arm after them, 36.7 -> 13.0 mm without); at 30 frames/s 4 of 11 were closer, by up to 40 mm (a
#: whipping limb the flow had lost), and dropping them there measured worse (24 runs 17.1 -> 18.4 mm).
LOW_RATE_FPS = 50.0
#: IOU_GAIN below LOW_RATE_FPS: at 30 frames/s the small-gain re-fits were no closer to the truth either
#: (37 of them, 1.1 mm farther on average), yet refusing them measured worse on the 24 runs at 30
#: frames/s (17.1 -> 19.3 mm, 11 runs better, 10 worse, 3 -> 6 missing the goal; a kept re-fit counts as
#: a failure for the back-off, and in a whip the re-fits must chase), so the gain asked there stays
#: Session 10's.
IOU_GAIN_LOW_RATE = 0.005
#: After this many failed re-fits in a row, re-fits are tried only every REFIT_BACKOFF frames.
REFIT_MAX_FAILS = 3
REFIT_BACKOFF = 15
#: Re-fit outcomes that count as failures for that back-off.
NO_PROGRESS = ("failed", "kept")
#: First-frame backgrounds: a view whose background model says 'background' on much of the subject at the
#: run's first frame (less than FIRST_FRAME_MAX_COVERAGE of the model's pixels at the given pose are
#: foreground: a temporal median of a subject that stayed in place holds the subject) takes the first
#: frame outside the subject as its background (a static background is exact there; the noise level is
#: estimated per image, as for a single background image), and the subject's place there, the model grown
#: by :data:`FIRST_FRAME_HOLE_PX` (px at 240 rows), becomes a *hole*: the overlaps and re-fits take the
#: model's own silhouette there and the flow gate keeps its points. The threshold sits between what an
#: initial pose 5 cm off covers with a clean background (0.74-0.86 in the four views of
#: tests/test_keyframe_holes.py) and what the medians of subjects in place cover (the simulated punch
#: 0.44-0.56, the pitch 0.21-0.24). Measured without a background clip (harness recordings, mean joint /
#: distal marker error, mm; before, such views lost their silhouettes): punch 60 fps 127 / 318 -> 14 / 54,
#: kick 60 fps 79 / 235 -> 7.2 / 8.7, the 30 fps pitch 17.7 / 29 -> 8.9 / 14; the walk and the
#: cartwheel (whose medians are good) unchanged. The per-pixel noise of the median, inflated where the
#: subject passed, measured worse (punch 42 mm); a threshold of 0.5 (the punch's views half replaced, half
#: with partial holes) lost the punch at frame 103.
FIRST_FRAME_BACKGROUND = True
FIRST_FRAME_MAX_COVERAGE = 0.7
FIRST_FRAME_HOLE_PX = 4
#: ... and on lossy colour video that first frame is a background with its own compression artefacts,
#: which the next frames' differ from: the smallest colour difference that counts as foreground there
#: (grey levels; silhouette.SilhouetteOptions.min_difference is 12). Two frames' artefacts: mp4v frames
#: differ from a clean background by up to 14.5 levels away from the subject (99th percentile, the
#: harness's kick60_mp4v), two compressed frames by about sqrt(2) as much. Measured without a clip
#: (harness recordings, mean joint error mm, 12 -> 20): MJPG punch60 35.9 -> 20.8, spin120 31.0 -> 20.4,
#: kick60 12.8 -> 13.1, cartwheel60 8.4 (no first-frame background); mp4v kick60 36.5 -> 11.7,
#: punch60 45.9 -> 25.4. Lossless and grey video keep 12.
FIRST_FRAME_LOSSY_MIN_DIFF = 20.0
#: ... and there a weak pixel beside a contrasty one is dropped as halo whatever its brightness
#: (:attr:`mvtrack.silhouette.SilhouetteOptions.halo_luma` off). Measured on the 21 lossy harness runs
#: without a clip (every view's background a first frame; mean of the mean joint errors, mm): 19.77 with
#: it off, 21.72 on (13 of 21 runs better off), though its masks miss fewer of the subject's pixels
#: outside the holes (H.264 punch 13.9 -> 9.8 %); the cause was not found (docs/robustness.md,
#: Session 14).
FIRST_FRAME_HALO_LUMA = False
#: ... and where the first frame, outside the hole, shows a shadow over the temporal median (darker by more
#: than the masks' threshold, down to the shadow brightness, with the median's chromaticity: the shadow
#: of a limb that moves on), the background there is the median's: a frame holds its subject's shadow,
#: and once the limb moves on the lit floor would be foreground. Where the subject's shadow stays
#: (the feet's), the median holds it too. Off: on the harness's recordings with simulated cast shadows
#: (``mvtrack simulate --shadow 0.43``) it took the first-frame masks' IoU from 0.53 to 0.84 (punch) and
#: 0.54 to 0.76 (kick), but the 42 no-clip runs tracked 16.16 -> 16.90 mm (18 better, 14 worse, frames
#: not ok 2240 -> 1948, one run lost for 67 frames); without shadows nothing changes (docs/robustness.md,
#: Session 20).
FIRST_FRAME_LIT = False
#: ... and only pixels of a patch that a square of this half-width (px at 240 rows) fits in: a cast
#: shadow is a solid patch, a lossy codec's difference between one frame and the median scattered pixels
#: and one- or two-pixel lines (the harness's MJPG, mp4v and H.264 recordings without shadows: 170-1600
#: such pixels a view, 0-9 left by the opening; the FFV1 punch and kick with simulated shadows kept
#: 58-99 % of theirs, the mp4v punch 27-380 pixels a view: docs/robustness.md, Session 20).
FIRST_FRAME_LIT_OPEN_PX = 1
#: With :data:`FIRST_FRAME_LIT` off, such shadow pixels (after the opening) on at least this fraction of
#: the subject's pixels in a view are a warning that names the view and suggests a clip of the empty
#: scene (the lossy harness recordings without shadows leave 0-9 pixels a view; the shadowed ones
#: 30-650, Session 20).
FIRST_FRAME_SHADOW_WARN_FRAC = 0.02
#: Partial holes, in the views that keep their background model: the model pixels it calls background at
#: the first frame, opened by a disc of this radius (px at 240 rows) -- an initial pose a few centimetres
#: off leaves thin strips along the outline, which the opening removes, while a median that holds a part
#: of the subject (legs that never moved) leaves solid regions -- then grown by :data:`HOLE_GROW_PX`, and
#: kept when they cover at least :data:`HOLE_MIN_FRAC` of the model. Measured without a clip on the
#: 3000-frame harness sequence: 69 mm mean (lost at 1875) with unopened partial holes, 509 mm (lost at
#: 696) without any; the unopened holes froze an initial pose 4 cm off in place (tests/test_drift.py).
HOLE_OPEN_PX = 4
HOLE_GROW_PX = 3
HOLE_MIN_FRAC = 0.05
#: :mod:`mvtrack.holefill` (TrackOptions.fill_holes): the background in the holes is observed only at
#: frames written ok without these flags, whose silhouette overlap is as good as the recent frames'
#: (within IOU_TRUST_DROP): a background learned from a mistracked frame stays.
FILL_DISTRUST = frozenset({"silhouette_mismatch", "silhouette_degraded", "pose_jump",
                           "recovered", "refit_failed", "retried", "after_loss"})


def requests_templates(flags, terms: dict) -> bool:
    """Did the frame with these written flags and terms ask for the templates to be registered again
    from it (:meth:`mvtrack.anchors.Anchors.request_templates`: a recovery, an accepted re-fit, a
    refresh)? The registration itself happens at the next frame's solve, from this frame."""
    return "recovered" in flags or terms.get("refit") == "accepted" or bool(terms.get("template_refresh"))


class KeyFrames:
    """The key-frame policy of one tracker (see the module docstring).

    Its state is a function of what the output holds (:mod:`mvtrack.resume`): the status,
    flags and ``terms`` (``iou``, ``iou_min``, ``refit``) of the last :data:`RECENT` frames
    as written, and the IoUs of the frames written ok over the last :data:`LONG_MEMORY_S`
    seconds, so a resumed run continues exactly as an uninterrupted one (:meth:`restore`).

    Args:
        tracker: the :class:`~mvtrack.tracker.Tracker` (its anchors provide the masks).
        fps: frame rate.
        refit: re-fit degraded frames.
    """

    def __init__(self, tracker, fps: float, refit: bool = True):
        self.tracker = tracker
        self.fps = float(fps)
        self.refit = bool(refit)
        if not isinstance(tracker.renderer, CachedRenderer):
            tracker.renderer = CachedRenderer(tracker.renderer)
        self.records: deque = deque(maxlen=RECENT)   # (status, flags, terms) as written
        #: the IoUs of the frames written ok (None for the others) over the long memory
        self.long_iou: deque = deque(maxlen=min(RECENT_RECORDS,
                                                max(IOU_HISTORY, int(round(LONG_MEMORY_S * self.fps)))))
        #: views whose background model does not explain the first frame (None: not checked yet)
        self.bad_views: set | None = None
        #: the last frame written ok and not degraded (a recovery's second start; measured on 56 harness
        #: runs, the masks' one-pixel tolerance then on MJPG too: frames over 100 mm 118 -> 35, 4 runs
        #: changed; docs/robustness.md, Session 12)
        self.last_ok: Pose | None = None
        self.last_ok_frame: int | None = None   # its frame (set with it; see LAST_OK_MAX_AGE_S)
        #: per view (H, W) bool background holes, or None (see :meth:`find_holes`)
        self.holes: list | None = None
        self._dropped: set = set()   # views whose holes were dropped (their silhouettes are not used)
        #: views that kept their background model with a partial hole: the model held part of the subject
        #: at the first frame (:meth:`find_holes`); only these can lose their silhouettes (:meth:`_lost_views`)
        self.partial_views: set = set()
        #: run frames of a resumed run's output before its first frame (:meth:`replay_background`)
        self.index_offset = 0
        self.refits = 0
        self.seconds = 0.0

    def restore(self, records) -> None:
        """Continue from the (status, flags, terms) of the frames an interrupted run wrote."""
        self.records.clear()
        self.long_iou.clear()
        for st, fl, terms in list(records)[-max(RECENT, self.long_iou.maxlen):]:
            self._remember(st, frozenset(fl), dict(terms))
        tracked = [t for _, _, t in self.records if "iou" in t or "bg_bad" in t]
        if tracked:
            names = [c.name for c in self.tracker.cameras]
            self.bad_views = {names.index(n) for n in tracked[-1].get("bg_bad", []) if n in names}
            self.tracker.anchors.bad_views = set(self.bad_views)
            self._drop_holes(self.bad_views)
            self._drop_lost_views(None)   # a view the last frame's record dropped (the rule reads the records)

    # ---- state, from the records ------------------------------------------------------
    def _remember(self, status: str, flags: frozenset, terms: dict) -> None:
        """One frame's record, as written (the policy's status: ``degraded`` is ``ok`` with the flag)."""
        from .tracker import FLAG_MISMATCH, STATUS_OK

        self.records.append((status, flags, terms))
        v = terms.get("iou")
        ok = status == STATUS_OK and FLAG_MISMATCH not in flags
        self.long_iou.append(float(v) if ok and isinstance(v, (int, float)) and not isinstance(v, bool) else None)

    @property
    def reference_long(self) -> float:
        """What good fits reached over the long memory (:data:`LONG_MEMORY_S`): the reference's quantile
        of the IoUs of the frames written ok; -inf before IOU_HISTORY of them."""
        h = [v for v in self.long_iou if v is not None]
        return float(np.quantile(h, IOU_REFERENCE_QUANTILE)) if len(h) >= IOU_HISTORY else -np.inf

    def _long_mismatch(self, mean: float) -> bool:
        """Is an overlap ``mean`` more than :data:`LONG_MISMATCH_DROP` below what good fits reached over
        the long memory? Not while --fill-holes fills the holes (:mod:`mvtrack.holefill`): the overlaps
        of 20 s ago were measured against other silhouettes, and a frame so flagged is not trusted to
        learn from (:data:`FILL_DISTRUST`), which stopped the learning (measured: docs/robustness.md,
        Session 8)."""
        return self.tracker.anchors.filler is None and mean < self.reference_long - LONG_MISMATCH_DROP

    def _ok_values(self, key: str, records=None) -> list:
        vals = [t.get(key) for st, fl, t in (self.records if records is None else records) if st == "ok"]
        return [v for v in vals if isinstance(v, (int, float))][-IOU_HISTORY:]

    @property
    def reference(self) -> float:
        """What a good fit reaches now: a high quantile of the recent ok frames' IoUs (a slow
        degradation does not lower it the way a median would)."""
        return self._reference_of(self.records)

    def _reference_of(self, records) -> float:
        h = self._ok_values("iou", records)
        return float(np.quantile(h, IOU_REFERENCE_QUANTILE)) if len(h) >= 5 else IOU_DEFAULT

    @property
    def reference_min(self) -> float:
        h = self._ok_values("iou_min")
        return float(np.quantile(h, IOU_REFERENCE_QUANTILE)) if len(h) >= 5 else IOU_DEFAULT

    def _since(self, pred) -> int:
        """Frames since the last record satisfying ``pred`` (a large number if none)."""
        for k, rec in enumerate(reversed(self.records)):
            if pred(rec):
                return k
        return RECENT + 1

    @property
    def since_refit(self) -> int:
        return self._since(lambda r: "refit" in r[2]) + 1

    def fails(self, lost: bool) -> int:
        """Re-fit attempts in a row (the most recent ones, of frames that were lost, or ok) that made
        no progress."""
        n = 0
        for st, fl, t in reversed(self.records):
            out = t.get("refit")
            if out is None or ("refit_failed" in fl) != lost:
                continue
            if out not in NO_PROGRESS:
                break
            n += 1
        return n

    def _last_outcome(self):
        for _, _, t in reversed(self.records):
            if "refit" in t:
                return t["refit"]
        return None

    def since_fail(self, lost: bool) -> int:
        return self._since(lambda r: r[2].get("refit") in NO_PROGRESS and ("refit_failed" in r[1]) == lost) + 1

    @property
    def since_register(self) -> int:
        return self._since(lambda r: "template_refresh" in r[2] or "refit" in r[1]) + 1

    def _largest_move(self, a: Pose, b: Pose) -> float:
        """Largest displacement (m) of a part origin or a body marker between two poses."""
        from .kinematics import markers_world

        Ta, Tb = self.tracker.math.fk(a), self.tracker.math.fk(b)
        d = float(np.linalg.norm(Ta[:, :3, 3] - Tb[:, :3, 3], axis=1).max())
        if self.tracker.body.marker_list:
            d = max(d, float(np.linalg.norm(markers_world(self.tracker.body, Ta)[1]
                                            - markers_world(self.tracker.body, Tb)[1], axis=1).max()))
        return d

    def _trunk_turn(self, a: Pose, b: Pose) -> float:
        """Largest change (rad) of a trunk part's orientation in the world between two poses."""
        if not hasattr(self, "_trunk"):
            names = self.tracker.body.names
            kids = np.bincount(self.tracker.body.parent_index[self.tracker.body.parent_index >= 0],
                               minlength=len(names))
            # the root and the parts with several children (abdomen, chest, waist on the default body)
            self._trunk = [j for j in range(len(names)) if self.tracker.body.parent_index[j] < 0 or kids[j] > 1]
        Ta, Tb = self.tracker.math.fk(a), self.tracker.math.fk(b)
        out = 0.0
        for j in self._trunk:
            c = (np.trace(Ta[j, :3, :3].T @ Tb[j, :3, :3]) - 1.0) * 0.5
            out = max(out, float(np.arccos(np.clip(c, -1.0, 1.0))))
        return out

    def find_holes(self, views0, T0: np.ndarray) -> None:
        """Check the background models against the run's first frame (:data:`FIRST_FRAME_MAX_COVERAGE`):
        a view whose model holds the subject takes that frame outside the subject as its background,
        the subject's place a hole.

        Args:
            views0: per camera (H, W, 3) BGR views of the run's first frame as recorded (the same
                frame whether the run is fresh or resumed).
            T0: (P, 4, 4) ``T_world_part`` of the initial pose given for that frame.
        """
        from .foreground import ForegroundModel
        from .silhouette import Background

        tr, anchors = self.tracker, self.tracker.anchors
        if anchors is None or anchors.foreground is None or not FIRST_FRAME_BACKGROUND:
            return
        und = [u(v) for v, u in zip(views0, tr.undistort)]
        und = [v if v.ndim == 3 else np.repeat(v[:, :, None], 3, axis=2) for v in und]
        renders = tr.renderer.render_all(np.asarray(T0, float))
        from . import foreground

        if foreground.SHADOW_BOUND_ADAPT:
            for vi, (labels, _) in enumerate(renders):
                fg = anchors.foreground[vi]
                bound, n = foreground.measured_shadow_bound(und[vi], fg, labels > 0)
                if bound < fg.options.shadow_min_brightness:
                    anchors.foreground[vi] = fg.with_options(replace(fg.options, shadow_min_brightness=bound))
                    log.info("track: %s: the subject's shadow is darker than the shadow bound (%d pixels away "
                             "from the subject at the first frame): the bound is %.2f of the background's "
                             "brightness, not %.2f", tr.cameras[vi].name, n, bound, fg.options.shadow_min_brightness)
        data0 = anchors.prepare(und)
        holes = []
        for vi, ((labels, _), d) in enumerate(zip(renders, data0)):
            model = labels > 0
            n_model = np.count_nonzero(model)
            scale = labels.shape[0] / 240
            if n_model == 0:
                holes.append(None)
                continue
            if np.count_nonzero(model & d.mask) >= FIRST_FRAME_MAX_COVERAGE * n_model:
                holes.append(_partial_hole(model, d.mask, n_model, scale))
                if holes[-1] is not None:
                    self.partial_views.add(vi)
                    log.info("track: %s: the background model holds %.0f%% of the subject at the first frame; "
                             "ignored there", tr.cameras[vi].name,
                             100.0 * np.count_nonzero(holes[-1] & model) / n_model)
                continue
            fg = anchors.foreground[vi]
            # its noise: from each image; on lossy colour video (the views whose masks drop the halo)
            # no difference below FIRST_FRAME_LOSSY_MIN_DIFF counts, and the halo is dropped whatever its
            # brightness (FIRST_FRAME_HALO_LUMA)
            opts = fg.options
            if opts.edge_fraction > 0:
                opts = replace(opts, min_difference=_first_frame_min_difference(opts), halo_luma=FIRST_FRAME_HALO_LUMA)
            hole = first_frame_hole(model)
            first = np.ascontiguousarray(und[vi], np.float32)
            lifted, lit = lit_first_frame(first, fg, hole)
            if FIRST_FRAME_LIT and lit:
                first = lifted
                log.info("track: %s: %d pixels of the first frame look like a shadow over the temporal "
                         "median; the median's colour is their background", tr.cameras[vi].name, lit)
            elif lit >= FIRST_FRAME_SHADOW_WARN_FRAC * n_model:
                log.warning("track: %s: the first frame, taken as the background, holds what looks like the "
                            "subject's shadow (%d pixels darker than the temporal median with its colour, the "
                            "subject %d): where the subject moves on, the lit floor reads as foreground; a clip "
                            "of the empty scene (--background) avoids it", tr.cameras[vi].name, lit, n_model)
            anchors.foreground[vi] = ForegroundModel(Background(first), opts)
            holes.append(hole)
            log.info("track: %s: the background model holds the subject (%.0f%% of the model at the first frame "
                     "is foreground): its background is the first frame outside the subject", tr.cameras[vi].name,
                     100.0 * np.count_nonzero(model & d.mask) / n_model)
        self._set_holes(holes)
        if self.holes is not None:
            log.info("track: the silhouettes tell nothing where the subject stood at the first frame (holes in "
                     "%d views): %s; a clip of the empty scene (--background) gives them back (README, Anchoring)",
                     sum(h is not None for h in self.holes),
                     "the background there is learned while tracking" if tr.options.fill_holes
                     else "--fill-holes would learn them while tracking")

    def start_filler(self) -> None:
        """Learn the background in the holes while tracking (:mod:`mvtrack.holefill`; the option
        :attr:`~mvtrack.tracker.TrackOptions.fill_holes`)."""
        from .holefill import HoleFiller

        anchors = self.tracker.anchors
        if not self.tracker.options.fill_holes or not self._has_holes() or anchors.foreground is None:
            return
        tol = [_first_frame_min_difference(fg.options) for fg in anchors.foreground]
        anchors.filler = HoleFiller(anchors.foreground, self.holes, tol)
        anchors.filler.drop(self._dropped)

    def learn_background(self, index: int, renders) -> None:
        """At run frame ``index`` (the next frame; ``renders`` of the reference frame's written pose):
        the filler observes the reference frame, and the holes become those of the next frame's masks."""
        filler = self.tracker.anchors.filler
        if filler is None:
            return
        ref = self.tracker.anchors.ref_frame
        colours = [None] * len(renders) if ref is None else [None if d is None else d.hole_colours for d in ref]
        at = index + self.index_offset
        trusted = self._fill_trusted(self.records, at)
        filler.learn(at - 1, trusted and ref is not None, renders, colours, renders[0][0].shape[0] / 240)
        self._set_holes(filler.holes(at))

    def _fill_trusted(self, records, index: int) -> bool:
        """Is the frame before run frame ``index`` (its record the last of ``records``) one whose
        background the filler may learn (:data:`FILL_DISTRUST`)?"""
        from .tracker import STATUS_OK

        if not records:
            return index == 1   # the first frame, at its given pose
        st, fl, terms = records[-1]
        iou = terms.get("iou")
        return (st == STATUS_OK and not fl & FILL_DISTRUST and isinstance(iou, (int, float))
                and iou >= self._reference_of(records) - IOU_TRUST_DROP)

    def replay_background(self, history) -> int:
        """A resumed run learns again what the interrupted one learned (so it continues exactly as an
        uninterrupted run): the filler observes every frame of the output before the resumed one,
        at its written pose, trusted as the policy trusted it then.

        Args:
            history: ``(views, PoseFrame)`` of the run's frames from its first up to the one before
                the resumed frame, in order: the video's views as recorded and the output's lines.

        Returns:
            The frames replayed (the run-index offset of the resumed run's first frame).
        """
        from .tracker import policy_status

        tr = self.tracker
        filler = tr.anchors.filler if tr.anchors is not None else None
        if filler is None:   # nothing was learned: the history is not read
            return 0
        records: deque = deque(maxlen=RECENT)
        n = 0
        for views, line in history:
            if n > 0:   # the first line is the initial pose: no record (as in the uninterrupted run)
                records.append((policy_status(line.status), frozenset(line.extra.get("flags", []) or []),
                                dict(line.extra.get("terms", {}) or {})))
            T = tr.math.fk(pose_from_world(tr.body, line.T_array(tr.body)))   # bit for bit as written
            renders = tr.renderer.render_all(T)
            und = [u(v) for v, u in zip(views, tr.undistort)]
            colours = [filler.colours(vi, np.repeat(v[:, :, None], 3, axis=2) if v.ndim == 2 else v)
                       for vi, v in enumerate(und)]
            filler.at(n)
            filler.learn(n, self._fill_trusted(records, n + 1), renders, colours, renders[0][0].shape[0] / 240)
            n += 1
        self.index_offset = n
        self._set_holes(filler.holes(n))
        return n

    def _set_holes(self, holes) -> None:
        """The per view holes (None where a view has none) the overlaps and the solve use now."""
        self.holes = holes if any(h is not None for h in holes) else None
        self.tracker.anchors.holes = self.holes

    def _has_holes(self) -> bool:
        """Does some view take the model's own silhouette somewhere (a first-frame background's hole)?"""
        return self.holes is not None and any(h is not None for h in self.holes)

    def _drop_holes(self, views) -> None:
        self._dropped |= set(views)
        if self.tracker.anchors.filler is not None:
            self.tracker.anchors.filler.drop(views)
        if self.holes is not None:
            self._set_holes([None if vi in views else h for vi, h in enumerate(self.holes)])

    def _filled(self, masks, renders) -> list:
        """The masks with their holes taking the model's silhouette of ``renders`` (no information there)."""
        if self.holes is None:
            return list(masks)
        out = []
        for m, h, (labels, _) in zip(masks, self.holes, renders):
            if m is None or h is None:
                out.append(m)
                continue
            m = m.copy()
            m[h] = labels[h] > 0
            out.append(m)
        return out

    def _validate(self, pose_ref: Pose) -> None:
        """The background model must explain the first frame: a view whose foreground has an IoU
        below :data:`BACKGROUND_MIN_IOU` with the model at the (given, trusted) initial pose has a
        bad background (a subject that never left its place in a temporal median, a wrong clip)
        and its silhouettes are not used."""
        anchors = self.tracker.anchors
        ref = anchors.ref_frame
        renders = self.tracker.renderer.render_all(self.tracker.math.fk(pose_ref))
        bad = set()
        masks = self._filled([d.mask for d in ref], renders) if ref is not None else []
        for vi, ((labels, _), m) in enumerate(zip(renders, masks)):
            a = labels > 0
            union = np.count_nonzero(a | m)
            if union == 0 or np.count_nonzero(a & m) / union < BACKGROUND_MIN_IOU:
                bad.add(vi)
        if ref is None:
            bad = set(range(len(renders)))
        if bad:
            names = [self.tracker.cameras[vi].name for vi in sorted(bad)]
            log.warning("track: the background does not explain the first frame in %s: no silhouettes there "
                        "(give a clip of the empty scene with --background)", ", ".join(names))
        self.bad_views = bad
        anchors.bad_views = set(bad)
        self._drop_holes(bad)

    # ---- measurements --------------------------------------------------------------
    def _next_render_pose(self, pose: Pose) -> np.ndarray:
        """The T the next frame renders at: the pose as written, as the loop continues from it."""
        math = self.tracker.math
        return math.fk(pose_from_world(self.tracker.body, as_written(math.fk(pose))))

    def ious(self, pose: Pose, masks) -> np.ndarray:
        """(C,) IoU of the model at ``pose`` with the masks (NaN for a skipped view)."""
        renders = self.tracker.renderer.render_all(self._next_render_pose(pose))
        out = np.full(len(renders), np.nan)
        for vi, ((labels, _), m) in enumerate(zip(renders, self._filled(masks, renders))):
            if vi in self.tracker.skip or m is None:
                continue
            a = labels > 0
            union = np.count_nonzero(a | m)
            out[vi] = np.count_nonzero(a & m) / union if union else 1.0
        return out

    # ---- the check ------------------------------------------------------------------
    def check(self, frame: int, pose_ref: Pose, pose: Pose, res, lost: bool):
        """After the solve of ``frame``: measure, maybe re-fit, maybe schedule a template refresh.

        Returns:
            (pose, res) -- possibly the re-fitted pose, ``res`` with status, flags and
            ``res.terms`` (``iou``, ``iou_min``, ``refit``) updated.
        """
        from .tracker import FLAG_MISMATCH, STATUS_LOST, STATUS_OK

        anchors = self.tracker.anchors
        data = anchors.next_frame if anchors is not None else None
        if data is None:
            return pose, res
        if self.bad_views is None:
            self._validate(pose_ref)
        names = [c.name for c in self.tracker.cameras]
        if self.bad_views:
            res.terms["bg_bad"] = sorted(names[vi] for vi in self.bad_views)
        if len(self.bad_views) == len(data):
            return pose, res
        masks = [None if vi in self.bad_views else d.mask for vi, d in enumerate(data)]
        iou = self.ious(pose, masks)
        mean = _r4(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")
        worst = _r4(np.nanmin(iou)) if np.isfinite(iou).any() else float("nan")
        ref = self.reference
        flags = set(res.flags)
        degraded = not (mean >= IOU_FLOOR) or mean < ref - IOU_DROP or worst < self.reference_min - IOU_VIEW_DROP
        not_ok = res.status != STATUS_OK or lost
        due = REFIT_EVERY > 0 and self.since_refit >= REFIT_EVERY
        spaced = not_ok or self.since_refit >= REFIT_MIN_GAP   # ok frames: not every frame
        # ... but below LOW_RATE_FPS a degraded frame right after an accepted re-fit at once
        low_rate = self.fps < LOW_RATE_FPS
        chase = low_rate and degraded and self.since_refit == 1 and self._last_outcome() == "accepted"
        spaced = spaced or chase
        outcome = None
        accept = max(IOU_ACCEPT_FLOOR, ref - IOU_ACCEPT_DROP)
        # a frame that is not ok right after one that was (a solve that jumped or diverged, not a loss):
        # no pose of it may turn the trunk from the previous frame's by more than REFIT_MAX_TRUNK_TURN
        # in one frame (silhouettes do not tell a turned trunk; docs/robustness.md, Session 14)
        one_bad = not_ok and not lost

        def turned(p: Pose) -> bool:
            return one_bad and self._trunk_turn(pose_ref, p) > REFIT_MAX_TRUNK_TURN

        if self.refit and not_ok and mean >= accept and not turned(pose):
            # the silhouettes confirm the pose as it is: the loss ends here
            res.status = STATUS_OK
            flags.add("recovered")
            flags -= {"residual_high"}
            not_ok = False
            anchors.request_templates()
        if self.refit and (degraded or not_ok or due) and spaced and \
                (self.fails(not_ok) < REFIT_MAX_FAILS or self.since_fail(not_ok) >= REFIT_BACKOFF):
            t0 = time.perf_counter()
            # after a re-fit that did not bring the overlap back, fit-init's limb search (a lost limb
            # is out of reach of a local fit)
            search = REFIT_SEARCH and self._last_outcome() in ("failed", "improved")
            pose_before, mean_before = pose, mean
            new_pose, iou2 = self._refit(pose, masks, strong=not_ok or search, search=search)
            mean2 = _r4(np.nanmean(iou2)) if np.isfinite(iou2).any() else float("nan")
            if not_ok and (not mean2 >= accept or turned(new_pose)) and self._last_ok_recent(frame):
                # a solve that went astray (garbage frames, a jump): re-fit from the last ok frame's pose
                # too (in memory only: a run resumed during a loss starts from the written pose)
                alt, iou3 = self._refit(self.last_ok, masks, strong=True, search=search)
                mean3 = _r4(np.nanmean(iou3)) if np.isfinite(iou3).any() else float("nan")
                if (mean3 > mean2 and not turned(alt)) or (turned(new_pose) and not turned(alt)):
                    new_pose, iou2, mean2 = alt, iou3, mean3
            self.seconds += time.perf_counter() - t0
            res.timings["refit"] = 1e3 * (time.perf_counter() - t0)
            # a frame that is ok is corrected locally: a re-fit that moves a joint or a hand or foot
            # farther is another solution the silhouettes allow as well, not a correction
            # -- unless it restores a degraded frame's overlap to what good fits reach now: then the
            # tracked pose was the wrong solution (a limb the flow carried astray), not the re-fit
            # (from silhouettes in at least RESTORE_MIN_VIEWS views: two do not pin a limb in depth)
            # (or wins back half of the shortfall: motion blur keeps even the true pose's overlap low --
            # where no view has holes, or below LOW_RATE_FPS: each pose's overlap takes its own
            # silhouette in the holes, so the gain is measured where the silhouettes tell something)
            near_ref = mean2 >= ref - IOU_RESTORE_DROP
            most_back = (low_rate or not self._has_holes()) and mean2 - mean >= IOU_RESTORE_FRACTION * (ref - mean)
            restores = degraded and mean2 - mean >= IOU_RESTORE_GAIN and (near_ref or most_back) \
                and np.count_nonzero(np.isfinite(iou2)) >= RESTORE_MIN_VIEWS
            # a re-fit corrects the estimate: its change is bounded in position only (silhouettes do
            # not see a limb's twist, which the fit sets towards its rest angle) and in the trunk's turn
            max_turn = REFIT_MAX_TRUNK_TURN_RESTORE if (restores and low_rate) else REFIT_MAX_TRUNK_TURN
            jump = float(np.linalg.norm(new_pose.t_root - pose.t_root)) > (REFIT_MAX_SHIFT_LOST if not_ok
                                                                           else REFIT_MAX_SHIFT) \
                or (not not_ok and self._trunk_turn(pose, new_pose) > max_turn) or turned(new_pose)
            local = not_ok or restores or self._largest_move(pose, new_pose) <= \
                REFIT_MAX_MOVE + REFIT_MOVE_PER_IOU * max(0.0, mean2 - mean)
            good = mean2 >= accept and not jump and local
            # ... and an ok frame's re-fit must gain: the silhouettes' noise is no correction
            gain = IOU_GAIN_LOW_RATE if low_rate else IOU_GAIN
            kept = good and not not_ok and mean2 < mean + gain
            good = good and not kept
            # a better fit is kept even when it does not recover the frame: the next re-fit starts closer
            # -- but not one that turns the trunk round (a lost frame's re-fit may: the body seen from
            # behind fits the silhouettes as well; the H.264 spin of seed 7 without a clip: at frame 112
            # an improved re-fit turned the whole body by 160 degrees, 88.7 -> 65.2 mm with this rule;
            # docs/robustness.md, Session 13)
            better = (not_ok or low_rate) and not jump and local \
                and mean2 > mean + gain \
                and self._trunk_turn(pose, new_pose) <= REFIT_MAX_TRUNK_TURN
            if good or better:
                pose, iou, mean = new_pose, iou2, mean2
                worst = _r4(np.nanmin(iou)) if np.isfinite(iou).any() else float("nan")
                flags.add("refit")
                self.refits += 1
            outcome = "accepted" if good else ("improved" if better else ("kept" if kept else "failed"))
            if log.isEnabledFor(logging.DEBUG):
                log.debug("frame %d: re-fit %s: IoU %.4f -> %.4f (reference %.4f, accept %.4f)%s%s, largest move "
                          "%.3f m", frame, outcome, mean_before, mean2, ref, accept, ", jump" if jump else "",
                          "" if local else ", not local", self._largest_move(pose_before, new_pose))
            if good or (not_ok and mean >= accept):   # re-fitted, or confirmed as it is, by the silhouettes
                if not_ok:
                    flags.add("recovered")
                res.status = STATUS_OK
                flags -= {"residual_high"}
                anchors.request_templates()
            elif not_ok:
                res.status = STATUS_LOST
                flags.add("refit_failed")
        if not (mean >= IOU_FLOOR) and res.status == STATUS_OK:
            res.status = STATUS_LOST
            flags.add("silhouette_low")
        if MISMATCH_STATUS and res.status == STATUS_OK and mean < accept and \
                len(self._ok_values("iou")) >= MISMATCH_MIN_HISTORY:
            # below what a re-fit must reach to recover a frame, and no re-fit reached it: written degraded
            # (the policy goes on as with an ok frame: what a re-fit could not mend, a loss would not either)
            flags.add(FLAG_MISMATCH)
        if MISMATCH_STATUS and res.status == STATUS_OK and self._long_mismatch(mean):
            flags.add(FLAG_MISMATCH)   # a wrong pose that lasts (the recent reference has followed it)
        res.terms["iou"] = mean if np.isfinite(mean) else None
        res.terms["iou_views"] = [_r4(x) if np.isfinite(x) else None for x in iou]
        res.terms["iou_min"] = worst if np.isfinite(worst) else None
        if outcome is not None:
            res.terms["refit"] = outcome
        if res.status == STATUS_OK and self.since_register >= TEMPLATE_REFRESH_FRAMES \
                and mean >= ref - IOU_TRUST_DROP and anchors.template_on:
            anchors.request_templates()
            res.terms["template_refresh"] = True
        if degraded and "refit" not in flags:
            flags.add("silhouette_degraded")   # (it does not lower the reference it is compared with)
        res.flags = sorted(flags)
        # the status as the loop writes it (after a loss, ok without a re-fit is still lost)
        written = STATUS_LOST if (lost and res.status == STATUS_OK and "recovered" not in flags) else res.status
        if written == STATUS_OK and FLAG_MISMATCH not in flags and "silhouette_degraded" not in flags:
            self.last_ok = pose   # trusted: a frame the silhouettes call degraded is no second start
            self.last_ok_frame = frame
        self._remember(written, frozenset(flags), dict(res.terms))
        self._drop_lost_views(frame)
        return pose, res

    def _last_ok_recent(self, frame: int) -> bool:
        """Whether :attr:`last_ok` is set and at most :data:`LAST_OK_MAX_AGE_S` before ``frame``."""
        return self.last_ok is not None and frame - self.last_ok_frame <= LAST_OK_MAX_AGE_S * self.fps

    def _lost_views(self) -> set[int]:
        """Views whose silhouettes have stopped matching (see :data:`VIEW_LOST_IOU`), from the records."""
        n = min(RECENT, max(VIEW_LOST_MIN_FRAMES, int(round(VIEW_LOST_S * self.fps))))
        recent = list(self.records)[-n:]
        if len(recent) < n:
            return set()
        lost = None
        for _, _, terms in recent:
            views = terms.get("iou_views")
            if not isinstance(views, list):
                return set()
            low = set()
            for vi, x in enumerate(views):
                if vi not in self.partial_views:
                    continue
                others = [y for k, y in enumerate(views) if k != vi and isinstance(y, (int, float))]
                if isinstance(x, (int, float)) and x < VIEW_LOST_IOU and len(others) >= 2 \
                        and float(np.median(others)) >= VIEW_LOST_OTHERS:
                    low.add(vi)
            lost = low if lost is None else lost & low
            if not lost:
                return set()
        return lost

    def _drop_lost_views(self, frame: int | None) -> None:
        """Stop using the silhouettes of the views :meth:`_lost_views` finds (``frame``: for the log)."""
        if self.bad_views is None:
            return
        new = self._lost_views() - self.bad_views
        if not new:
            return
        if frame is not None:
            last = self.records[-1][2]["iou_views"]
            others = [y for k, y in enumerate(last) if k not in new and y is not None]
            log.warning("track: %s: the silhouettes have matched the model far worse than the other views' "
                        "for %.1f s (IoU %s against %.2f at frame %d): the background model no longer explains "
                        "that view; its silhouettes are not used from here (a clip of the empty scene, "
                        "--background, avoids it)", ", ".join(self.tracker.cameras[vi].name for vi in sorted(new)),
                        VIEW_LOST_S, ", ".join(f"{last[vi]:.2f}" for vi in sorted(new)),
                        float(np.median(others)) if others else float("nan"), frame)
        self.bad_views |= new
        self.tracker.anchors.bad_views = set(self.bad_views)
        self._drop_holes(new)

    def _refit(self, pose: Pose, masks, strong: bool = False, search: bool = False):
        from .errors import TrackingError
        from .fitinit import FitOptions, fit_pose

        tr = self.tracker
        use = [vi for vi in range(len(masks)) if vi not in tr.skip and masks[vi] is not None]
        if not use:
            return pose, np.full(len(masks), np.nan)
        try:
            k = refit_level_offset([tr.cameras[vi] for vi in use])   # the levels from REFIT_ROWS
            opts = FitOptions.refine(levels=tuple(lev + k for lev in REFIT_LEVELS),
                                     schedule=(("all",),) * len(REFIT_LEVELS), iterations={"all": REFIT_ITERATIONS})
            if strong:  # a lost frame: from a quarter of the resolution up, more steps
                opts = FitOptions.refine(levels=(2 + k, 1 + k, k), schedule=(("all",),) * 3,
                                         iterations={"all": RECOVER_ITERATIONS})
            if search:  # ... and after a failed one, fit-init's random search over each limb's joints
                opts = opts.replace(schedule=(("all",), ("search", "all"), ("all",)),
                                    iterations={"all": RECOVER_ITERATIONS, "search": 1})
            masks = self._filled(masks, tr.renderer.render_all(self._next_render_pose(pose)))
            fit = fit_pose([tr.cameras[vi] for vi in use], tr.body, [masks[vi] for vi in use], pose, opts)
        except TrackingError as exc:
            log.debug("re-fit failed: %s", exc)
            return pose, np.full(len(masks), np.nan)
        new_pose = Pose(np.array(fit.pose.R_local), np.array(fit.pose.t_root))
        return new_pose, self.ious(new_pose, masks)


def refit_level_offset(cameras) -> int:
    """Pyramid levels from the views to the re-fits' level 0: the deepest level with at least
    :data:`REFIT_ROWS` rows in the smallest view (0 for views of up to 2 x REFIT_ROWS - 1 rows)."""
    rows = min(int(c.height) for c in cameras)
    k = 0
    while rows // 2 >= REFIT_ROWS:
        rows //= 2
        k += 1
    return k


def first_frame_hole(model: np.ndarray) -> np.ndarray:
    """(H, W) bool the subject's place in a first-frame background: the (H, W) bool ``model`` pixels
    grown by :data:`FIRST_FRAME_HOLE_PX` (px at 240 rows)."""
    import cv2

    return cv2.dilate(model.astype(np.uint8), disc(FIRST_FRAME_HOLE_PX * model.shape[0] / 240)).astype(bool)


def lit_first_frame(first: np.ndarray, fg, hole: np.ndarray) -> tuple[np.ndarray, int]:
    """The first frame as a background, with the shadows it holds over the temporal median lifted.

    Args:
        first: (H, W, 3) float32 the run's first frame (undistorted).
        fg: the view's :class:`~mvtrack.foreground.ForegroundModel` of the temporal median (its
            ``mean``, thresholds and options).
        hole: (H, W) bool the subject's place at the first frame (left as it is).

    Returns:
        ``(background, n)``: (H, W, 3) float32, the median's colour where the first frame is darker
        by more than the masks' threshold, no darker than ``shadow_min_brightness`` of it and of its
        chromaticity, in patches a square of half-width :data:`FIRST_FRAME_LIT_OPEN_PX` fits in
        (:data:`FIRST_FRAME_LIT`); ``n`` such pixels.
    """
    from .silhouette import colour_distortion

    opts = fg.options
    med = np.asarray(fg.mean, np.float32)
    alpha, cd = colour_distortion(first, med)
    thr = fg.thr if fg.thr is not None else np.float32(opts.min_difference)
    darker = (1.0 - alpha) * np.linalg.norm(med, axis=2)
    lit = (alpha >= opts.shadow_min_brightness) & (darker > thr) & (cd < thr) & ~hole
    if FIRST_FRAME_LIT_OPEN_PX > 0:
        import cv2

        r = max(1, int(round(FIRST_FRAME_LIT_OPEN_PX * first.shape[0] / 240)))
        square = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        lit = cv2.morphologyEx(lit.astype(np.uint8), cv2.MORPH_OPEN, square).astype(bool)
    n = int(np.count_nonzero(lit))
    if n == 0:
        return first, 0
    out = first.copy()
    out[lit] = med[lit]
    return out, n


def _first_frame_min_difference(options) -> float:
    """The smallest colour difference that counts against a first-frame background (and within which two
    observations of one background colour agree): :data:`FIRST_FRAME_LOSSY_MIN_DIFF` on lossy colour
    video (the views whose masks drop the halo), else the options' own."""
    if options.edge_fraction > 0:
        return max(options.min_difference, FIRST_FRAME_LOSSY_MIN_DIFF)
    return options.min_difference


def _partial_hole(model: np.ndarray, mask: np.ndarray, n_model: int, scale: float):
    """(H, W) bool hole of a view that keeps its background model (see :data:`HOLE_OPEN_PX`), or None."""
    import cv2

    missed = cv2.morphologyEx((model & ~mask).astype(np.uint8), cv2.MORPH_OPEN, disc(HOLE_OPEN_PX * scale))
    if np.count_nonzero(missed) < HOLE_MIN_FRAC * n_model:
        return None
    return cv2.dilate(missed, disc(HOLE_GROW_PX * scale)).astype(bool) & ~(mask & ~model)


def _r4(x) -> float:
    """Rounded as the pose line writes it (the state is what the output holds)."""
    return round(float(x), 4)
