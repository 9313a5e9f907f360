"""``mvtrack track RIG VIDEO... --body BODY --init INIT.jsonl -o POSES.jsonl``."""

from __future__ import annotations

import logging
import threading
import time

import click

from . import check_interrupt, command, progress_enabled

log = logging.getLogger(__name__)


def _camera_subset(rig, cameras: str | None):
    if not cameras:
        return rig, list(range(len(rig.cameras)))
    names = [c.strip() for c in cameras.split(",") if c.strip()]
    unknown = [n for n in names if n not in rig.names]
    if unknown:
        raise click.BadParameter(f"unknown camera {', '.join(unknown)} (the rig has {', '.join(rig.names)})",
                                 param_hint="--cameras")
    if len(set(names)) != len(names):
        raise click.BadParameter("a camera is listed twice", param_hint="--cameras")
    return rig.subset(names), [rig.names.index(n) for n in names]


class _Job:
    """``fn(*args)`` in a thread; :meth:`result` waits and returns it (or raises its error).

    The start-up overlaps the background model's video decoding (OpenCV releases the GIL)
    with the tracker's imports, loading the body (its meshes from the mesh cache) and the first
    loads of the numba caches (about 1.2 s of the 2.7 s start-up logged on the bench walk's FFV1
    video; the background alone, 300 frames decoded forward to its 15 samples and their medians,
    takes about 1.3 s there when the other core is free).
    """

    def __init__(self, fn, *args):
        self._out = None
        self._exc: BaseException | None = None
        #: set by :meth:`cancel`; ``fn`` gets it as its ``stop`` argument
        self.stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(fn, args), name="mvtrack-background",
                                        daemon=True)
        self._thread.start()

    def _run(self, fn, args) -> None:
        try:
            self._out = fn(*args, stop=self.stop)
        except BaseException as exc:  # handed to the caller
            self._exc = exc

    def cancel(self) -> None:
        """Ask ``fn`` to stop early; its result (or error) is not wanted."""
        self.stop.set()

    def result(self):
        self._thread.join()
        if self._exc is not None:
            raise self._exc
        return self._out


def _load_backgrounds(sub, paths, background: tuple, stop=None):
    """Per camera backgrounds: the given clip or images, else the temporal median of the video
    (``stop``: an event that ends the sampling early, when the result is not wanted)."""
    if background:
        from .fit_init import _backgrounds

        return _backgrounds(sub, paths, background)
    from ..foreground import backgrounds_from_video

    out = backgrounds_from_video(sub, paths, stop=stop)
    if stop is None or not stop.is_set():
        log.info("background: temporal median of frames sampled across the video")
    return out


def _background_job(sub, paths, background: tuple) -> _Job:
    """:func:`_load_backgrounds` in a thread; the modules it uses are imported first, here: two
    threads importing the same modules at once may see each other's half-imported modules."""
    from .. import silhouette, video  # noqa: F401
    if background:
        from . import fit_init  # noqa: F401
    else:
        from .. import foreground  # noqa: F401
    return _Job(_load_backgrounds, sub, paths, background)


def _history(rig, paths, output, start: int, n: int):
    """``(views, PoseFrame)`` of the first ``n`` frames of an output being resumed (a generator: the
    video from the run's first frame ``start`` and the output's lines, read as they are needed)."""
    from ..posefile import PoseReader
    from ..video import open_video

    if n <= 0:
        return
    with open_video(rig, paths, start=start, max_frames=n) as video:
        yield from zip(video, PoseReader(output, strict=True))


def _warm_up(body, cameras, T, backend: str) -> None:
    """Load the renderer's compiled kernels from numba's cache (and start LLVM) now, while the
    background decodes: one render of one view, thrown away (results do not depend on it)."""
    if backend != "numba":
        return
    from ..fitrender import _make_renderer

    _make_renderer(body, cameras[:1]).render(T, 0)


@command("track")
@click.argument("rig_path", metavar="RIG", type=click.Path(dir_okay=False))
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True)
@click.option("--body", "body_path", required=True, type=click.Path(dir_okay=False),
              help="Body model (body.yaml).")
@click.option("--init", "init_path", required=True,
              help="Initial pose (.jsonl; the line of frame --start, else the first line).")
@click.option("-o", "--output", required=True, help="Output poses (.jsonl), - for stdout.")
@click.option("--cameras", help="Track with these cameras only (comma-separated names).")
@click.option("--start", type=click.IntRange(min=0), default=0, show_default=True,
              help="First frame (the frame of the initial pose).")
@click.option("--frames", type=click.IntRange(min=1), default=None, help="Track at most this many frames.")
@click.option("--iterations", type=click.IntRange(min=1), default=None,
              help="Gauss-Newton iterations per pyramid level [default: 3].")
@click.option("--levels", type=click.IntRange(min=1), default=None, help="Pyramid levels [default: 3].")
@click.option("--downscale", type=click.IntRange(min=0, max=8), default=None,
              help="Halve the views this many times before tracking (large views: 1.4-1.8x faster at 1; "
                   "0 = full resolution) [default: 0].")
@click.option("--robust", type=click.Choice(["huber", "tukey", "none"]), default=None,
              help="Robust weights of the equations [default: huber].")
@click.option("--predict/--no-predict", default=None,
              help="Start each frame from a damped constant-velocity prediction [default: on].")
@click.option("--joint-limits/--no-joint-limits", default=None, help="Soft joint-angle limits [default: on].")
@click.option("--visibility/--no-visibility", default=None,
              help="Leave out model points the model occludes at the current estimate (one region render "
                   "per frame) [default: on].")
@click.option("--silhouette/--no-silhouette", default=None,
              help="Silhouette term: the model's outline against each view's foreground (background "
                   "subtraction) in every iteration's system [default: see README].")
@click.option("--silhouette-weight", type=click.FloatRange(min=0.0, max=1e6), default=None,
              help="Information of an outline point relative to an average flow point.")
@click.option("--template/--no-template", default=None,
              help="Template term: each part's appearance at the last trusted key frame [default: on at 50 "
                   "frames/s or more, off below].")
@click.option("--template-weight", type=click.FloatRange(min=0.0, max=1e6), default=None,
              help="Weight of a template point relative to a flow point.")
@click.option("--edges/--no-edges", default=None,
              help="Edge term: the model's outline against the image edges of each view (Canny; no "
                   "background needed) [default: off].")
@click.option("--edge-weight", type=click.FloatRange(min=0.0, max=1e6), default=None,
              help="Information of an outline point against the edges relative to an average flow point.")
@click.option("--refit/--no-refit", default=None,
              help="Key-frame re-fits (fit-init from the current estimate) when the silhouettes degrade "
                   "or a frame is not ok; a successful re-fit recovers a lost track [default: see README].")
@click.option("--fill-holes/--no-fill-holes", default=None,
              help="Learn the background behind the subject where it leaves a background hole (a temporal "
                   "median that holds the subject) while tracking; --resume learns it again from the video "
                   "and the output [default: on].")
@click.option("--background", multiple=True,
              help="Background of the silhouettes: a clip or image(s) of the empty scene (quad: one; separate: "
                   "one per camera; repeat the option) [default: temporal median of the video].")
@click.option("--backend", type=click.Choice(["numba", "pyrender", "egl", "osmesa", "auto"]), default="numba",
              show_default=True, help="Renderer of the model's region and depth images.")
@click.option("--resume", is_flag=True,
              help="Continue an interrupted run: keep the complete frames of the output (-o), append the "
                   "rest (same result as an uninterrupted run with the same options).")
def track_cmd(rig_path, videos, body_path, init_path, output, cameras, start, frames, iterations, levels,
              downscale, robust, predict, joint_limits, visibility, silhouette, silhouette_weight, template, template_weight,
              edges, edge_weight, refit, fill_holes, background, backend, resume):
    """Track the body through the VIDEO(s) of the RIG from an initial pose.

    VIDEO is one quad video (layout quad) or one video per camera in rig order
    (layout separate); a folder of images stands for a video (its images in
    name order). One pose line per frame is written as soon as it is
    solved, with its status (ok, lost, diverged, degraded), residual, number of
    equations, iterations and timings.
    """
    from ._startup import T0

    marks = [("command line", time.perf_counter())]   # the start-up split, logged at the end
    from ..rig import load_rig

    if resume and output == "-":
        raise click.UsageError("--resume continues an output file; it cannot be used with -o -")
    rig = load_rig(rig_path)
    sub, idx = _camera_subset(rig, cameras)
    paths = list(videos)
    if rig.layout.kind == "separate" and cameras and len(paths) == len(rig.cameras):
        paths = [paths[i] for i in idx]
    # the background model decodes in a thread while the tracker's modules, the body, the initial
    # pose and the caches load: started before the imports when the options likely need it (the
    # defaults re-fit), checked against the options once they are known
    bg_job = _background_job(sub, paths, tuple(background)) if refit is not False or silhouette else None
    from dataclasses import replace

    from ..body import load_body
    from ..errors import InputError
    from ..posefile import PoseReader, PoseWriter
    from ..tracker import TrackOptions
    from ..trackrun import track
    from ..video import open_video

    marks.append(("imports", time.perf_counter()))
    opts = TrackOptions(backend=backend)
    changes = {k: v for k, v in dict(iterations=iterations, levels=levels, downscale=downscale, robust=robust, predict=predict,
                                      joint_limits=joint_limits, visibility=visibility, silhouette=silhouette,
                                      silhouette_weight=silhouette_weight, template=template,
                                      template_weight=template_weight, edges=edges, edge_weight=edge_weight,
                                      refit=refit, fill_holes=fill_holes).items() if v is not None}
    opts = replace(opts, **changes)
    if not (opts.silhouette or opts.refit):
        if bg_job is not None:   # not needed after all: stop its decoding, drop its result
            bg_job.cancel()
        bg_job = None
    elif bg_job is None:
        bg_job = _background_job(sub, paths, tuple(background))
    body = load_body(body_path)
    marks.append(("body", time.perf_counter()))
    init = None
    reader = PoseReader(init_path)
    for f in reader:
        if init is None or f.frame == start:
            init = f
            if f.frame == start:
                break
    if init is None:
        raise InputError(f"{reader.source}: no pose in the file")
    if init.frame != start:
        log.warning("%s: no pose for frame %d; using the pose of frame %d", reader.source, start, init.frame)
    init_T = init.T_array(body, reader.source)
    if init.status != "ok" and not resume:
        log.warning("%s: the initial pose (frame %d) has status '%s': the track starts from a pose that is "
                    "not trusted (fit-init's silhouettes did not match it: check its overlays)", reader.source,
                    init.frame, init.status)
    if bg_job is not None:
        _warm_up(body, sub.cameras, init_T, opts.backend)
    marks.append(("initial pose and cache warm-up", time.perf_counter()))
    backgrounds = bg_job.result() if bg_job is not None else None
    marks.append(("waiting for the background", time.perf_counter()))
    hole_reference = None
    if backgrounds is not None:   # the run's first frame and its given pose (a resumed run too)
        with open_video(sub, paths, start=start, max_frames=1) as first:
            hole_reference = (next(iter(first)), init_T)
    state = None
    history = template_views = None
    if resume:
        from ..resume import load_state

        state = load_state(output, body, start, init_T=init_T)
        if state is None:
            log.info("%s: no complete frame to resume from; tracking from the start", output)
    if state is None:
        video = open_video(sub, paths, start=start, max_frames=frames)
        total = video.n_frames
    else:
        if frames is not None and state.n_written >= frames:
            log.info("%s: already complete (%d frames)", output, state.n_written)
            return
        # the last complete frame is the reference image of the first new frame
        video = open_video(sub, paths, start=state.frame,
                           max_frames=None if frames is None else frames - state.n_written + 1)
        total = None if video.n_frames is None else video.n_frames - 1
        if total == 0:
            video.close()
            log.info("%s: already complete (%d frames, the video ends at frame %d)", output,
                     state.n_written, state.frame)
            return
        log.info("%s: resuming after frame %d (%d frames kept)", output, state.frame, state.n_written)
        if opts.fill_holes and backgrounds is not None:   # what the run learned is learned again (exact)
            history = _history(sub, paths, output, start, state.n_written - 1)
        if opts.template and state.template_frame is not None:   # the templates the run was using
            with open_video(sub, paths, start=state.template_frame, max_frames=1) as one:
                template_views = next(iter(one))
        init_T, start = state.T, state.frame
    # the foreground masks of lossy video drop the halo beside the outline (TrackOptions.lossy_video)
    opts = replace(opts, lossy_video=not video.lossless, inter_frame_video=not video.intra_only)
    bar = None
    if progress_enabled():
        from tqdm import tqdm

        bar = tqdm(total=total, unit="frame", desc="track", leave=False, dynamic_ncols=True)
    marks.append(("video and output", time.perf_counter()))
    t_first: list[float] = []

    def progress(n):
        check_interrupt()   # a Ctrl-C that Python's handler lost (see mvtrack.cli.check_interrupt)
        if not t_first and n >= 2:   # the first solved frame written (n = 1: the initial pose)
            t_first.append(time.perf_counter())
        if bar is not None:
            bar.update(1)
    with PoseWriter(output, append=state is not None) as sink:
        try:
            summary = track(sub, body, video, init_T, opts, sink, first_frame=start,
                            progress=progress, resume=state,
                            backgrounds=backgrounds, hole_reference=hole_reference,
                            resume_history=history, resume_template=template_views)
        finally:
            if bar is not None:
                bar.close()
    if t_first:
        marks.append(("tracker set-up and first frame", t_first[0]))
    t_prev, parts = T0, []
    for name, t in marks:
        parts.append(f"{name} {t - t_prev:.2f}")
        t_prev = t
    log.info("start-up %.2f s: %s s (background decoded in a thread)", t_prev - T0, ", ".join(parts))
    counts = ", ".join(f"{k} {v}" for k, v in sorted(summary.status_counts.items()))
    log.info("tracked %d frames with %d cameras in %.1f s (%.1f frames/s; %s)", summary.frames,
             len(sub.cameras), summary.seconds, summary.fps, counts)
    if summary.first_bad_frame is not None:
        log.warning("first frame not ok: %d", summary.first_bad_frame)
