"""The tracking run: :func:`track` over a whole video, frame after frame.

:func:`track` builds the :class:`~mvtrack.tracker.Tracker` (and, with the
background models, its key frames, :mod:`mvtrack.keyframes`), restores a resumed
run's state (:mod:`mvtrack.resume`) and runs :func:`_track_loop`: each frame
pair is solved (:meth:`mvtrack.tracker.Tracker.solve_frame`, from the motion
prediction, and from the last pose as well where
:data:`mvtrack.tracker.SOLVE_BOTH_AFTER` asks for it), judged by the loop's
policy in :mod:`mvtrack.tracker` (the residual against the recent good frames,
pose jumps, the loss state), checked by the key frames and written to the sink
as soon as it is solved. The frames are decoded and prepared (grey,
undistortion, foreground masks) ahead in two reader threads (:class:`_Prefetch`)
while BLAS runs on :data:`TRACK_BLAS_THREADS` threads. Returns a
:class:`TrackSummary`.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from .body import Body
from .errors import InputError, TrackingError
from .kinematics import Pose, pose_from_world
from .posefile import PoseFrame
from .resume import as_written
from .tracker import (LOST_RESIDUAL_FLOOR, LOST_RESIDUAL_RATIO, RESIDUAL_HISTORY, SOLVE_BOTH_AFTER, STATUS_DIVERGED,
                      STATUS_LOST, STATUS_OK, FrameResult, Tracker, TrackOptions, better_solve, motion_prediction,
                      next_loss_state, pose_jump, resolve_template, written_status)

log = logging.getLogger(__name__)

# ---- tuning constants ---------------------------------------------------------
#: Frames decoded ahead by the reader thread (decoding overlaps the solve).
PREFETCH_FRAMES = 3
#: BLAS threads while tracking (the solve and the reader threads each call BLAS). OpenBLAS splits a
#: threaded call's sums among the threads it finds free at that moment, so the rounding of the
#: solve depended on the reader threads' timing: two runs of the 3000-frame harness sequence (with a
#: clip, run side by side) measured 10.20 and 10.70 mm. With one BLAS thread the two runs gave the
#: same poses (14.56 mm both; a chaotic sequence: another rounding, another outcome), and the bench
#: walk's process took the same time (9.3-10.3 s against 9.3-9.4 s).
TRACK_BLAS_THREADS = 1
#: OpenCV's own worker threads while tracking (``cv2.setNumThreads``; 1: each call runs in the thread
#: that makes it). The tracker's three threads (solve, reader, decoder) already share the cores, and
#: OpenCV's pool (one worker per core) waits actively between calls: on the bench walk's FFV1 video
#: (2 cores, four interleaved pairs of process runs) the system CPU time went from 1.2-1.8 s to
#: 0.6-0.9 s, the wall time stayed within the machine's noise, the poses stayed the same.
TRACK_CV_THREADS = 1


class _Prefetch:
    """Iterate ``source`` through ``fn`` in background threads; errors re-raised in the caller.

    Two threads in a pipeline: one decodes (iterates ``source``: OpenCV's decoder), one
    applies ``fn`` (grey, undistortion, foreground masks) to the frames in order, so the two
    stages and the solve in the caller share the cores (on the bench walk the reader's two
    stages take about 7 ms each per frame: one thread for both was the slowest of the loop).
    The frames and their results are the same as with one thread, in the same order.
    """

    _END = object()

    def __init__(self, source, fn, depth: int = PREFETCH_FRAMES):
        self._it = iter(source)
        self._fn = fn
        self._raw: queue.Queue = queue.Queue(maxsize=depth)
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._decoder = threading.Thread(target=self._decode, name="mvtrack-decoder", daemon=True)
        self._thread = threading.Thread(target=self._run, name="mvtrack-reader", daemon=True)
        self._decoder.start()
        self._thread.start()

    def _put(self, q: queue.Queue, item) -> bool:
        while not self._stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _get(self, q: queue.Queue):
        while not self._stop.is_set():
            try:
                return q.get(timeout=0.1)
            except queue.Empty:
                continue
        return self._END

    def _decode(self) -> None:
        try:
            for item in self._it:
                if not self._put(self._raw, item):
                    return
        except BaseException as exc:  # handed to the consumer, after the frames before it
            self._put(self._raw, exc)
            return
        self._put(self._raw, self._END)

    def _run(self) -> None:
        while True:
            item = self._get(self._raw)
            if item is self._END or isinstance(item, BaseException):
                self._put(self._q, item)
                return
            try:
                t = time.perf_counter()
                out = self._fn(item)
            except BaseException as exc:  # handed to the consumer
                self._put(self._q, exc)
                return
            if not self._put(self._q, (out, time.perf_counter() - t)):
                return

    def __iter__(self):
        return self

    def __next__(self):
        item = self._q.get()
        if item is self._END:
            raise StopIteration
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._decoder.join(timeout=5.0)


@dataclass
class TrackSummary:
    """What :func:`track` returns."""

    frames: int = 0
    status_counts: dict = field(default_factory=dict)
    first_bad_frame: int | None = None
    seconds: float = 0.0
    fps: float = 0.0
    mean_timings: dict = field(default_factory=dict)
    backend: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


def track(rig, body: Body, video, init_T: np.ndarray, options: TrackOptions = TrackOptions(), sink=None,
          first_frame: int = 0, renderer=None, progress=None, resume=None, backgrounds=None,
          hole_reference=None, resume_history=None, resume_template=None) -> TrackSummary:
    """Track ``body`` through ``video`` from the initial pose ``init_T``.

    Args:
        rig: the :class:`~mvtrack.rig.Rig` (its cameras in the video's view order).
        body: the body model.
        video: iterable of frames, each a list of (H, W, 3) BGR (or (H, W) grey) views
            in ``rig.cameras`` order; its first frame is the frame of ``init_T``.
        init_T: (P, 4, 4) ``T_world_part`` at the first frame.
        options: :class:`TrackOptions`.
        sink: object with ``write(PoseFrame)`` (e.g. :class:`~mvtrack.posefile.PoseWriter`);
            one frame is written as soon as it is solved (the first frame is ``init_T``).
        first_frame: frame index of the video's first frame (for numbering and time).
        renderer: optional renderer for the pinhole cameras (see :class:`Tracker`).
        progress: optional callable ``progress(n_frames_done)``.
        resume: a :class:`mvtrack.resume.ResumeState` read back from an interrupted run's
            output: ``init_T`` is its last frame (``first_frame``), the video's first frame
            is that frame's image and is not written again (see :mod:`mvtrack.resume`).
        backgrounds: per camera :class:`~mvtrack.silhouette.Background` (as recorded) for the
            silhouette term and the key frames (:mod:`mvtrack.anchors`); None: those are off.
        hole_reference: ``(views, T_world_part)`` of the run's first frame and its given pose (the
            same for a fresh and a resumed run): where the background model holds the subject
            there, the silhouette checks ignore it (:meth:`mvtrack.keyframes.KeyFrames.find_holes`).
        resume_history: with ``resume`` and :attr:`TrackOptions.fill_holes`: ``(views, PoseFrame)`` of
            the interrupted run's frames before the resumed one (the video from the run's first frame,
            the output's lines), from which the background behind the subject is learned again
            (:meth:`mvtrack.keyframes.KeyFrames.replay_background`); without it a resumed run starts
            again from the first frame's holes.
        resume_template: with ``resume`` and :attr:`TrackOptions.template`: the views (as recorded) of
            ``resume.template_frame``, from which the templates the interrupted run was using are
            registered again (at its written pose ``resume.template_T``); without them a resumed run
            registers the templates from its first frame.

    Returns:
        :class:`TrackSummary` (``frames``: frames written).
    """
    init_T = np.asarray(init_T, float)
    if init_T.shape != (len(body.parts), 4, 4):
        raise InputError(f"initial pose: expected {len(body.parts)} parts, got {init_T.shape[0]}")
    fps = float(rig.fps)
    if options.template is None:
        options = resolve_template(options, fps)
        log.info("track: the template term %s (%g frames/s; --template/--no-template decide)",
                 "on" if options.template else "off", fps)
    tracker = Tracker(body, rig.cameras, options, renderer, backgrounds)
    if tracker.anchors is not None and tracker.anchors.masks_on:
        from .keyframes import KeyFrames

        tracker.keyframes = KeyFrames(tracker, fps, refit=options.refit)
        if hole_reference is not None:
            views0, T0 = hole_reference
            tracker.keyframes.find_holes(views0, T0)
        if resume is not None:
            tracker.keyframes.restore(resume.recent)
    summary = TrackSummary(backend=getattr(tracker.renderer, "backend", ""))
    counts: dict[str, int] = {}
    sums: dict[str, float] = {}
    t_start = time.perf_counter()
    pose = pose_from_world(body, init_T)
    if resume is not None and tracker.anchors is not None and tracker.anchors.template_on \
            and resume.template_T is not None:
        if resume_template is None:
            log.warning("track: resuming --template without the frame its templates came from: they are "
                        "registered from here (the output will differ from an uninterrupted run's)")
        else:
            tracker.register_templates_from(resume_template, resume.template_T, resume.template_frame)
    offset = 0   # run frames before the video's first (a resumed run's history)
    if tracker.keyframes is not None:
        tracker.keyframes.start_filler()
        if resume is not None and tracker.anchors.filler is not None:
            if resume_history is None:
                log.warning("track: resuming --fill-holes without the run's history: the background behind "
                            "the subject is learned again from here (the output will differ from an "
                            "uninterrupted run's)")
            else:
                log.info("track: learning the background behind the subject again from the %d frames before "
                         "the resumed one", resume.n_written - 1)
                offset = tracker.keyframes.replay_background(resume_history)
                log.info("track: %d frames replayed, %d background pixels learned behind the subject", offset,
                         tracker.anchors.filler.filled)
    counter = itertools.count(offset)
    blas = threadpool_limits(limits=TRACK_BLAS_THREADS, user_api="blas")
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(TRACK_CV_THREADS)
    reader = _Prefetch(video, lambda views: tracker.prepare_frame(views, next(counter)))
    try:
        n = _track_loop(tracker, body, reader, pose, options, sink, first_frame, fps, progress, summary,
                        counts, sums, resume)
    finally:
        if tracker.anchors is not None and tracker.anchors.filler is not None:
            tracker.anchors.filler.close()
            log.info("track: %d background pixels learned behind the subject", tracker.anchors.filler.filled)
        reader.close()
        blas.restore_original_limits()
        cv2.setNumThreads(cv_threads)
    if n == 0:
        raise TrackingError("the video has no frames to track")
    if resume is not None:  # the reference frame was not written again
        n -= 1
    summary.frames = n
    summary.status_counts = counts
    summary.seconds = time.perf_counter() - t_start
    summary.fps = n / summary.seconds if summary.seconds > 0 else 0.0
    summary.mean_timings = {k: v / n for k, v in sums.items()}
    return summary


def _flag_jump(res: FrameResult, pose_a: Pose, pose_b: Pose, fps: float) -> None:
    if res.status == STATUS_OK and pose_jump(pose_a, pose_b, fps):
        res.status = STATUS_DIVERGED
        res.flags = sorted(set(res.flags) | {"pose_jump"})


def _track_loop(tracker, body, reader, pose, options, sink, first_frame, fps, progress, summary, counts, sums,
                resume=None):
    # Everything carried from frame to frame is what the output holds (mvtrack.resume):
    # the written poses, the written residuals of ok frames, the last status.
    prev_pose: Pose | None = None
    history: list[float] = []
    lost = False  # a frame was lost or diverged: the following ones are lost until recovered
    last_flags: list = []   # as written with the last frame
    if resume is not None:
        prev_pose = None if resume.T_prev is None else pose_from_world(body, resume.T_prev)
        history, lost, last_flags = list(resume.history), resume.lost, list(resume.flags)
        tracker.stale = {vi for vi, c in enumerate(tracker.cameras) if f"frozen:{c.name}" in resume.flags}
    frame = first_frame
    n = 0
    while True:
        t_io = time.perf_counter()
        try:
            prepared, t_prep = next(reader)
        except StopIteration:
            break
        t_io = time.perf_counter() - t_io
        tg = time.perf_counter()
        tracker.load_frame(prepared)
        t_grad = time.perf_counter() - tg
        if n == 0:
            tracker.advance()
            if resume is not None:  # the reference frame of a resumed run is already written
                frame += 1
                n += 1
                continue
            status, extra = STATUS_OK, {"residual": 0.0, "n_equations": 0, "iterations": 0, "init": True}
            timings = {"gradients": 1e3 * t_grad}
        else:
            tr = time.perf_counter()
            T_ref = tracker.math.fk(pose)
            renders = tracker.renderer.render_all(T_ref)
            t_render = time.perf_counter() - tr
            if tracker.keyframes is not None:   # the background behind the subject, as it leaves
                tracker.keyframes.learn_background(n, renders)
            tracker.rng = np.random.default_rng([options.seed, frame])  # per frame (resume)
            delta_pred = motion_prediction(body, prev_pose, pose, options)
            tracker.check_views()
            new_pose, res = tracker.solve_frame(pose, renders, delta_pred)
            both = delta_pred is not None and not SOLVE_BOTH_AFTER.isdisjoint(last_flags)
            if both:   # the last change of pose may be a correction: also solve from the pose itself
                tracker.rng = np.random.default_rng([options.seed, frame])   # as the first solve had it
                new_pose2, res2 = tracker.solve_frame(pose, renders, None)
                if better_solve(res2, new_pose2, res, new_pose, pose, fps):
                    new_pose, res = new_pose2, res2
                    res.flags = sorted(set(res.flags) | {"unpredicted"})
            if res.status == STATUS_DIVERGED and delta_pred is not None and not both:
                # the prediction may have thrown the solve off: retry from the reference pose
                new_pose2, res2 = tracker.solve_frame(pose, renders, None)
                if res2.status == STATUS_OK or res2.residual < res.residual:
                    new_pose, res = new_pose2, res2
                    res.flags = sorted(set(res.flags) | {"retried"})
            if res.status == STATUS_OK and len(history) >= 5 and \
                    res.residual > LOST_RESIDUAL_RATIO * max(float(np.median(history)), LOST_RESIDUAL_FLOOR):
                res.status = STATUS_LOST
                res.flags = sorted(set(res.flags) | {"residual_high"})
            # flagged only: retrying a jumping solve without the prediction measured worse (pitch)
            _flag_jump(res, pose, new_pose, fps)
            if tracker.keyframes is not None:  # silhouette check, re-fit (a recovery), template refresh
                tk = time.perf_counter()
                new_pose, res = tracker.keyframes.check(frame, pose, new_pose, res, lost)
                res.timings["keyframes"] = 1e3 * (time.perf_counter() - tk)   # re-fits included
            if lost and res.status == STATUS_OK and "recovered" not in res.flags:
                # a frame-to-frame residual cannot tell a re-acquired body from a model resting on the
                # background: without a recovery (a key-frame re-fit), frames after a loss stay lost
                res.status = STATUS_LOST
                res.flags = sorted(set(res.flags) | {"after_loss"})
            lost = next_loss_state(lost, res.status, res.flags)
            if res.status == STATUS_OK:
                history = (history + [round(res.residual, 4)])[-RESIDUAL_HISTORY:]  # as written
            prev_pose, pose, last_flags = pose, new_pose, res.flags
            tracker.advance()
            status = written_status(res.status, res.flags)
            res.timings["render"] = 1e3 * t_render
            res.timings["gradients"] = 1e3 * t_grad
            extra = res.extra()
            timings = res.timings
        timings["decode"] = 1e3 * t_prep   # in the reader thread, overlapped with the solve
        tw = time.perf_counter()
        T_out = tracker.math.fk(pose)
        if sink is not None:
            timings["io"] = 1e3 * t_io
            extra["timings"] = {k: round(v, 3) for k, v in timings.items()}
            sink.write(PoseFrame.from_T(frame, frame / fps, status, body, T_out, extra))
        pose = pose_from_world(body, as_written(T_out))  # continue from the pose as written (resume)
        timings["io"] = 1e3 * (t_io + time.perf_counter() - tw)
        for k, v in timings.items():
            sums[k] = sums.get(k, 0.0) + v
        counts[status] = counts.get(status, 0) + 1
        if status != STATUS_OK and summary.first_bad_frame is None:
            summary.first_bad_frame = frame
        frame += 1
        n += 1
        if progress is not None:
            progress(n)
    return n
