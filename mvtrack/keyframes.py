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

import numpy as np

from .anchors import CachedRenderer
from .kinematics import Pose, pose_from_world
from .resume import as_written

log = logging.getLogger(__name__)

#: Re-fit when the mean IoU falls this far below the median of the recent trusted frames ...
IOU_DROP = 0.03
#: ... or the worst view's IoU this far below its recent median ...
IOU_VIEW_DROP = 0.06
#: ... or this many frames after the last re-fit (0 = never by the clock).
REFIT_EVERY = 0
#: A re-fit of a frame that is ok replaces the tracked pose when it raises the mean IoU by this.
IOU_GAIN = 0.005
#: ... or below this, whatever the recent frames did (and such a frame is never ok).
IOU_FLOOR = 0.45
#: A re-fit recovers the frame when its IoU is within this of the recent median ...
IOU_ACCEPT_DROP = 0.06
#: ... and at least this.
IOU_ACCEPT_FLOOR = 0.55
#: A frame is trusted for a template refresh when its IoU is within this of the recent median.
IOU_TRUST_DROP = 0.03
#: Frames whose IoUs form the recent median.
IOU_HISTORY = 30
#: Before that many trusted frames exist, the reference is this (a typical good fit).
IOU_DEFAULT = 0.8
#: Frames between template registrations (at least).
TEMPLATE_REFRESH_FRAMES = 30
#: A re-fit that moves the root farther than this (m) from the tracked estimate is not trusted.
REFIT_MAX_SHIFT = 0.15
#: LM iterations of a re-fit per level (half and full resolution; measured: 6 is as good as 12
#: from a pose 5 cm off, in half the time).
REFIT_ITERATIONS = 6
#: ... and of a re-fit of a frame that is not ok (levels 2, 1, 0).
RECOVER_ITERATIONS = 12
#: Frames between two re-fits of frames that are ok (the cost is bounded; a lost frame is re-fitted
#: at once).
REFIT_MIN_GAP = 4
#: After this many failed re-fits in a row, re-fits are tried only every REFIT_BACKOFF frames.
REFIT_MAX_FAILS = 3
REFIT_BACKOFF = 15


class KeyFrames:
    """The key-frame policy of one tracker (see the module docstring).

    Args:
        tracker: the :class:`~mvtrack.tracker.Tracker` (its anchors provide the masks).
        fps: frame rate (for the jump check of a re-fit).
        refit: re-fit degraded frames.
    """

    def __init__(self, tracker, fps: float, refit: bool = True):
        self.tracker = tracker
        self.fps = float(fps)
        self.refit = bool(refit)
        if not isinstance(tracker.renderer, CachedRenderer):
            tracker.renderer = CachedRenderer(tracker.renderer)
        self.history: list[float] = []
        self.history_min: list[float] = []
        self.since_refit = REFIT_MIN_GAP
        self.fails = 0
        self.since_fail = 0
        self.since_register = 0
        self.refits = 0
        self.seconds = 0.0

    # ---- measurements --------------------------------------------------------------
    def _next_render_pose(self, pose: Pose) -> np.ndarray:
        """The T the next frame renders at: the pose as written, as the loop continues from it."""
        math = self.tracker.math
        return math.fk(pose_from_world(self.tracker.body, as_written(math.fk(pose))))

    def ious(self, pose: Pose, masks) -> np.ndarray:
        """(C,) IoU of the model at ``pose`` with the masks (NaN for a skipped view)."""
        renders = self.tracker.renderer.render_all(self._next_render_pose(pose))
        out = np.full(len(renders), np.nan)
        for vi, ((labels, _), m) in enumerate(zip(renders, masks)):
            if vi in self.tracker.skip or m is None:
                continue
            a = labels > 0
            union = np.count_nonzero(a | m)
            out[vi] = np.count_nonzero(a & m) / union if union else 1.0
        return out

    @property
    def reference(self) -> float:
        return float(np.median(self.history)) if len(self.history) >= 5 else IOU_DEFAULT

    @property
    def reference_min(self) -> float:
        return float(np.median(self.history_min)) if len(self.history_min) >= 5 else IOU_DEFAULT

    # ---- the check ------------------------------------------------------------------
    def check(self, frame: int, pose_ref: Pose, pose: Pose, res, lost: bool):
        """After the solve of ``frame``: measure, maybe re-fit, maybe schedule a template refresh.

        Returns:
            (pose, res) -- possibly the re-fitted pose, ``res`` with status, flags and
            ``res.terms["iou"]`` updated.
        """
        from .tracker import STATUS_LOST, STATUS_OK

        anchors = self.tracker.anchors
        data = anchors.next_frame if anchors is not None else None
        if data is None:
            return pose, res
        masks = [d.mask for d in data]
        iou = self.ious(pose, masks)
        mean = float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")
        worst = float(np.nanmin(iou)) if np.isfinite(iou).any() else float("nan")
        ref = self.reference
        flags = set(res.flags)
        degraded = not (mean >= IOU_FLOOR) or mean < ref - IOU_DROP or worst < self.reference_min - IOU_VIEW_DROP
        not_ok = res.status != STATUS_OK or lost
        self.since_fail += 1
        self.since_refit += 1
        due = REFIT_EVERY > 0 and self.since_refit >= REFIT_EVERY
        spaced = not_ok or self.since_refit >= REFIT_MIN_GAP   # ok frames: not every frame
        if self.refit and (degraded or not_ok or due) and spaced and \
                (self.fails < REFIT_MAX_FAILS or self.since_fail >= REFIT_BACKOFF):
            t0 = time.perf_counter()
            self.since_refit = 0
            new_pose, iou2 = self._refit(pose, masks, strong=not_ok)
            mean2 = float(np.nanmean(iou2)) if np.isfinite(iou2).any() else float("nan")
            self.seconds += time.perf_counter() - t0
            res.timings["refit"] = 1e3 * (time.perf_counter() - t0)
            # a re-fit corrects the estimate: its change is bounded in position only (silhouettes do
            # not see a limb's twist, which the fit sets towards its rest angle)
            jump = float(np.linalg.norm(new_pose.t_root - pose.t_root)) > REFIT_MAX_SHIFT
            good = mean2 >= max(IOU_ACCEPT_FLOOR, ref - IOU_ACCEPT_DROP) and not jump
            # a better fit is kept even when it does not recover the frame: the next re-fit starts closer
            if good or (not jump and mean2 > mean + IOU_GAIN):
                pose, iou, mean = new_pose, iou2, mean2
                worst = float(np.nanmin(iou)) if np.isfinite(iou).any() else float("nan")
                flags.add("refit")
                self.refits += 1
            if good:
                res.status = STATUS_OK
                self.fails = 0
                flags -= {"residual_high"}
                anchors.request_templates()
            else:
                if "refit" not in flags:   # no progress at all: back off
                    self.fails += 1
                    self.since_fail = 0
                if not_ok:
                    res.status = STATUS_LOST
                    flags.add("refit_failed")
        if not (mean >= IOU_FLOOR) and res.status == STATUS_OK:
            res.status = STATUS_LOST
            flags.add("silhouette_low")
        if res.status == STATUS_OK:
            if np.isfinite(mean) and ("refit" in flags or not degraded):
                self.history = (self.history + [mean])[-IOU_HISTORY:]
                self.history_min = (self.history_min + [worst])[-IOU_HISTORY:]
            self.since_register += 1
            if self.since_register >= TEMPLATE_REFRESH_FRAMES and mean >= ref - IOU_TRUST_DROP:
                anchors.request_templates()
                self.since_register = 0
        res.flags = sorted(flags)
        res.terms["iou"] = round(mean, 4) if np.isfinite(mean) else None
        return pose, res

    def _refit(self, pose: Pose, masks, strong: bool = False):
        from .errors import TrackingError
        from .fitinit import FitOptions, fit_pose

        tr = self.tracker
        use = [vi for vi in range(len(masks)) if vi not in tr.skip and masks[vi] is not None]
        if not use:
            return pose, np.full(len(masks), np.nan)
        try:
            opts = FitOptions.refine(iterations={"all": REFIT_ITERATIONS})
            if strong:  # a lost frame: from a quarter of the resolution up, more steps
                opts = FitOptions.refine(levels=(2, 1, 0), schedule=(("all",),) * 3,
                                         iterations={"all": RECOVER_ITERATIONS})
            fit = fit_pose([tr.cameras[vi] for vi in use], tr.body, [masks[vi] for vi in use], pose, opts)
        except TrackingError as exc:
            log.debug("re-fit failed: %s", exc)
            return pose, np.full(len(masks), np.nan)
        new_pose = Pose(np.array(fit.pose.R_local), np.array(fit.pose.t_root))
        return new_pose, self.ious(new_pose, masks)
