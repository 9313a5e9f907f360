"""Drift harness (issue 10): joint error against frame number, with and without each term.

Simulated recordings (:func:`mvtrack.simulate.simulate`: 4 cameras of 320x240,
textured subject, textured room, motion blur, sensor noise) of fast motions
and long concatenated sequences are tracked with several
:class:`~mvtrack.tracker.TrackOptions` configurations; each frame's mean joint
error against the truth gives one curve per configuration, plotted into one
PNG (matplotlib Agg).

The background model of each view comes from a short clip of the empty scene
(:func:`write_background_clip`, what a user records before the subject walks
in), or from the temporal median of the video itself (``background="median"``).
Nothing of the truth reaches the tracker: it gets the rig, the body, the
first frame's pose, the video and the background clip, like ``mvtrack track``.

Rerun the README plot::

    python -m mvtrack.harness --out docs/drift.png          (or: make drift)

Generated recordings go to ``--data`` (default ``/tmp/mvtrack-drift``), reused
when their settings match.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .errors import InputError

log = logging.getLogger(__name__)

#: Default folder of the generated recordings (outside the repository).
DEFAULT_DATA = "/tmp/mvtrack-drift"
#: Frames of the empty scene in a background clip.
BACKGROUND_FRAMES = 5
#: Motion blur sub-frames and sensor noise of the recordings.
BLUR = 3
NOISE = 2.0
#: Loss threshold on the mean joint error (m), as ``mvtrack evaluate``.
LOSS_M = 0.1


@dataclass(frozen=True)
class Scenario:
    """One simulated recording."""

    name: str
    motion: str
    fps: float
    frames: int | None = None
    seed: int = 1
    codec: str = "ffv1"
    blur: int = BLUR
    noise: float = NOISE
    shadow: float = 0.0   # the subject's cast shadow on the floor (mvtrack.shadows; 0: none)

    def sim_options(self):
        from .simulate import Appearance, SimOptions

        codec = "ffv1" if self.codec in TRANSCODED else self.codec   # transcoded after (ensure_recording)
        return SimOptions(motion=self.motion, n_frames=self.frames, fps=self.fps, seed=self.seed, blur=self.blur,
                          noise=self.noise, calibration="none", codec=codec,
                          appearance=Appearance(shadow=self.shadow))


#: Codecs OpenCV's wheels cannot write: the recording is simulated lossless and transcoded with an
#: external ffmpeg (``$MVTRACK_FFMPEG``, else the ``imageio-ffmpeg`` package's binary, else ``ffmpeg`` on
#: the PATH) into ``video.mp4`` / ``background.mp4``: {codec: ffmpeg's output options}. ``h264``: x264 at
#: a good quality with B-frames, as cameras and phones record (docs/robustness.md, Session 9).
TRANSCODED = {"h264": ("-c:v", "libx264", "-preset", "medium", "-crf", "20", "-pix_fmt", "yuv420p",
                       "-bf", "3", "-g", "60")}
ENV_FFMPEG = "MVTRACK_FFMPEG"


def _ffmpeg() -> str:
    import shutil

    exe = os.environ.get(ENV_FFMPEG, "").strip()
    if not exe:
        try:
            import imageio_ffmpeg

            exe = imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError):
            exe = shutil.which("ffmpeg") or ""
    if not exe:
        raise InputError(f"an H.264 recording needs an ffmpeg with libx264: set {ENV_FFMPEG}=/path/to/ffmpeg "
                         "(pip install imageio-ffmpeg brings one)")
    return exe


def _transcode(folder: str, codec: str) -> None:
    """video.avi and background.avi of ``folder`` -> video.mp4 and background.mp4 in ``codec``."""
    import subprocess

    exe = _ffmpeg()
    for stem in ("video", "background"):
        src, dst = os.path.join(folder, f"{stem}.avi"), os.path.join(folder, f"{stem}.mp4")
        tmp = dst + ".tmp.mp4"
        r = subprocess.run([exe, "-hide_banner", "-loglevel", "error", "-y", "-i", src, *TRANSCODED[codec], tmp],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise InputError(f"{exe}: transcoding {src} to {codec} failed: {r.stderr.strip()[-300:]}")
        os.replace(tmp, dst)
        os.remove(src)


def recording_video(folder: str, stem: str = "video") -> str:
    """The recording's ``video`` or ``background`` file (``.mp4`` when transcoded, else ``.avi``)."""
    mp4 = os.path.join(folder, f"{stem}.mp4")
    return mp4 if os.path.exists(mp4) else os.path.join(folder, f"{stem}.avi")


#: The motions of the issue's recordings: the fast ones (kicks, punches, spins at 60-120
#: frames/s), a cartwheel at 60 and a walk at 30 (docs/robustness.md).
FAST = (Scenario("punch60", "punch", 60.0), Scenario("kick60", "kick", 60.0), Scenario("spin120", "spin", 120.0),
        Scenario("kick120", "kick", 120.0), Scenario("cartwheel60", "cartwheel", 60.0),
        Scenario("walk30", "walk", 30.0))
#: The long sequence (concatenated built-in clips, fast ones included), 4 cameras.
LONG = Scenario("long3000", "long", 60.0, 3000, seed=3)


def configurations(defaults=None) -> dict:
    """The compared settings: the paper's plain increments, the tracker with all new terms off,
    each term alone, and the defaults."""
    from .tracker import TrackOptions

    d = TrackOptions() if defaults is None else defaults
    off = replace(d, silhouette=False, template=False, refit=False)
    return {
        "paper (1 solve/frame)": replace(off, iterations=1, levels=1, robust="none", predict=False,
                                         joint_limits=False),
        "terms off": off,
        "+silhouette": replace(off, silhouette=True),
        "+template": replace(off, template=True),
        "+refit": replace(off, refit=True),
        "+edges": replace(off, edges=True),
        "defaults": d,
        NO_CLIP: d,
        NO_CLIP_HOLES: replace(d, fill_holes=False),
    }


#: The defaults without the clip of the empty scene: the background is the temporal median of the
#: video itself (checked against the first frame, see :meth:`mvtrack.keyframes.KeyFrames.find_holes`),
#: as ``mvtrack track`` does without ``--background``.
NO_CLIP = "no clip (median bg)"
#: ... with the holes kept, not filled while tracking (``--no-fill-holes``; :mod:`mvtrack.holefill`
#: fills them by default since session 8).
NO_CLIP_HOLES = "no clip, holes kept"


def background_of(config: str) -> str:
    """The background model a configuration is tracked with (:func:`backgrounds`)."""
    return "median" if config in (NO_CLIP, NO_CLIP_HOLES) else "clip"


# ---------------------------------------------------------------------------
# data


def _settings_key(sc: Scenario) -> dict:
    key = asdict(sc)
    if not sc.shadow:   # recordings simulated before shadows existed stay valid
        del key["shadow"]
    return key


def ensure_recording(sc: Scenario, root: str = DEFAULT_DATA) -> str:
    """Simulate ``sc`` into ``root/<name>`` unless an identical one is there; returns the folder."""
    from .simulate import simulate

    out = os.path.join(root, sc.name)
    stamp = os.path.join(out, "harness.json")
    key = _settings_key(sc)
    if os.path.exists(stamp):
        with open(stamp) as f:
            if json.load(f) == key and os.path.exists(recording_video(out, "background")):
                return out
    t0 = time.perf_counter()
    for stem in ("video", "background"):   # a transcoded recording made before
        if os.path.exists(os.path.join(out, f"{stem}.mp4")):
            os.remove(os.path.join(out, f"{stem}.mp4"))
    simulate(out, sc.sim_options())
    write_background_clip(out, sc.sim_options())
    if sc.codec in TRANSCODED:
        _transcode(out, sc.codec)
    with open(stamp, "w") as f:
        json.dump(key, f)
    log.info("simulated %s in %.0f s", sc.name, time.perf_counter() - t0)
    return out


def write_background_clip(out_dir: str, opts) -> str:
    """``background.avi``: the recording's empty room (same seed, same cameras, its own noise).

    The room of :func:`mvtrack.simulate.simulate` is drawn from the second of its seed's four
    streams; the clip is made the same way without the subject.
    """
    import cv2

    from .body import load_default_body
    from .rig import load_rig
    from .simulate import Scene, to_uint8
    from .video import VideoSink

    rig = load_rig(os.path.join(out_dir, "rig.yaml"))
    ss = np.random.SeedSequence(int(opts.seed))
    _, rng_look, _, _ = (np.random.default_rng(s) for s in ss.spawn(4))
    scene = Scene(load_default_body(), rig.cameras, opts.appearance, rng_look, backend=opts.backend)
    rng = np.random.default_rng([int(opts.seed), 77])
    path = os.path.join(out_dir, "background.avi")
    with VideoSink(rig, [path], codec=opts.codec) as sink:
        for _ in range(BACKGROUND_FRAMES):
            views = []
            for i in range(len(rig.cameras)):
                img = np.asarray(scene.backgrounds[i], np.float32)
                if scene.maps[i] is not None:
                    mx, my = scene.maps[i]
                    img = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                views.append(to_uint8(img, opts.noise, rng))
            sink.write(views)
    return path


@dataclass
class Recording:
    """A recording loaded for tracking (frames decoded once, in memory)."""

    folder: str
    rig: object
    body: object
    frames: list
    truth: list
    init_T: np.ndarray
    backgrounds: dict = field(default_factory=dict)
    first_frame: int = 0      # frame index of frames[0] (the truth's numbering)
    lossless: bool = True     # the video's codec (mvtrack track sets TrackOptions.lossy_video from it)
    intra_only: bool = True   # ... and TrackOptions.inter_frame_video


def load_recording(folder: str, max_frames: int | None = None) -> Recording:
    from .body import load_body
    from .posefile import PoseReader
    from .rig import load_rig
    from .video import open_video

    rig = load_rig(os.path.join(folder, "rig.yaml"))
    body = load_body(os.path.join(folder, "body.yaml"))
    with open_video(rig, [recording_video(folder)], max_frames=max_frames) as src:
        lossless, intra_only = src.lossless, src.intra_only
        frames = list(src)
    truth = list(PoseReader(os.path.join(folder, "truth.jsonl")))[: len(frames)]
    init = next(iter(PoseReader(os.path.join(folder, "init.jsonl"))))
    return Recording(folder, rig, body, frames, truth, init.T_array(body), lossless=lossless,
                     intra_only=intra_only)


def start_at(rec: Recording, start: int) -> Recording:
    """The recording from frame ``start`` on, its first pose the truth's there (another run of the
    same recording: a tracker that forks on a pixel is judged on several).

    Raises:
        ValueError: ``start`` outside ``[0, len(rec.frames))``.
    """
    if not 0 <= start < len(rec.frames):
        raise ValueError(f"start frame {start} outside the recording's {len(rec.frames)} frames")
    if start == 0:
        return rec
    return replace(rec, frames=rec.frames[start:], truth=rec.truth[start:],
                   init_T=rec.truth[start].T_array(rec.body), first_frame=rec.first_frame + start,
                   backgrounds=rec.backgrounds)


def backgrounds(rec: Recording, kind: str = "clip"):
    """Per camera background model: ``clip`` (background.avi) or ``median`` (the video's temporal median)."""
    from .foreground import backgrounds_from_video

    if kind not in rec.backgrounds:
        if kind == "clip":
            path = recording_video(rec.folder, "background")
        elif kind == "median":
            path = recording_video(rec.folder)
        else:
            raise ValueError(f"background: clip or median, got {kind!r}")
        rec.backgrounds[kind] = backgrounds_from_video(rec.rig, [path])
    return rec.backgrounds[kind]


class _ListSink:
    def __init__(self):
        self.frames = []

    def write(self, f):
        self.frames.append(f)


@dataclass
class Run:
    """One tracked configuration: per-frame errors and the run's numbers."""

    name: str
    frames: np.ndarray        # frame indices
    joint_mean_mm: np.ndarray  # per frame
    joint_max_mm: np.ndarray
    status: list
    seconds: float
    fps: float
    mean_timings: dict
    swing_deg: np.ndarray | None = None   # (F, P) per frame and part (mvtrack.evaluate.swing_twist_deg)
    twist_deg: np.ndarray | None = None   # (F, P)
    # per frame: the mean error of the body's distal markers (mvtrack.evaluate; NaN without any), which
    # the joint centres miss when a forearm points the wrong way from a right elbow
    marker_mean_mm: np.ndarray | None = None

    def summary(self, last: int | None = None) -> dict:
        jm = self.joint_mean_mm
        lost = np.flatnonzero(~(jm <= 1e3 * LOSS_M))
        out = {"frames": int(len(jm)), "mean_mm": float(np.mean(jm)), "worst_frame_mm": float(np.max(jm)),
               "max_joint_mm": float(np.max(self.joint_max_mm)),
               "frames_to_loss": int(lost[0]) if lost.size else None,
               "frames_over_100mm": int(lost.size),
               # frames whose worst joint centre (not the mean) is over the loss distance
               "frames_joint_over_100mm": int(np.count_nonzero(~(self.joint_max_mm <= 1e3 * LOSS_M))),
               "not_ok": int(sum(s != "ok" for s in self.status)), "fps": round(self.fps, 1)}
        if last:
            out[f"mean_last{last}_mm"] = float(np.mean(jm[-last:]))
        if self.marker_mean_mm is not None and np.isfinite(self.marker_mean_mm).any():
            out["marker_mean_mm"] = float(np.nanmean(self.marker_mean_mm))
        if self.twist_deg is not None and len(self.twist_deg):   # mean over the frames and the parts
            out["swing_mean_deg"] = float(np.mean(self.swing_deg))
            out["twist_mean_deg"] = float(np.mean(self.twist_deg))
        return out


def run(rec: Recording, options, name: str = "", background: str = "clip", frames: int | None = None) -> Run:
    """Track the recording with ``options``; per-frame errors against its truth."""
    from .evaluate import evaluate
    from .trackrun import track

    vid = rec.frames if frames is None else rec.frames[:frames]
    options = replace(options, lossy_video=not rec.lossless, inter_frame_video=not rec.intra_only)  # as track
    bgs = backgrounds(rec, background) if (options.silhouette or options.refit) else None
    sink = _ListSink()
    # as mvtrack track: the background models are checked against the first frame and its given pose
    summ = track(rec.rig, rec.body, vid, rec.init_T, options, sink, backgrounds=bgs, first_frame=rec.first_frame,
                 hole_reference=(vid[0], rec.init_T) if bgs is not None and len(vid) else None)
    ev = evaluate(rec.body, sink.frames, rec.truth[: len(vid)])
    return Run(name, np.array([f.frame for f in ev.frames]), np.array([f.joint_mean_mm for f in ev.frames]),
               np.array([f.joint_max_mm for f in ev.frames]), [f.status for f in ev.frames], summ.seconds,
               summ.fps, summ.mean_timings, np.array([f.swing_deg for f in ev.frames]),
               np.array([f.twist_deg for f in ev.frames]), np.array([f.marker_mean_mm for f in ev.frames], float))


# ---------------------------------------------------------------------------
# the plot


def plot(panels: list[tuple[str, list[Run]]], path: str, title: str = "") -> None:
    """One panel per recording: mean joint error (mm, log scale) against the frame, one curve per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels)
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.6 * n + 0.6), squeeze=False)
    for ax, (label, runs) in zip(axes[:, 0], panels):
        for r in runs:
            s = r.summary()
            ax.plot(r.frames, np.maximum(r.joint_mean_mm, 0.5), lw=1.0,
                    label=f"{r.name}: mean {s['mean_mm']:.0f} mm, worst {s['worst_frame_mm']:.0f} mm")
        ax.axhline(1e3 * LOSS_M, color="k", ls=":", lw=0.8)
        ax.set_yscale("log")
        ax.set_ylabel("mean joint error (mm)")
        ax.set_title(label, fontsize=10)
        ax.legend(fontsize=7, loc="upper left", ncol=2)
        ax.grid(alpha=0.3, which="both")
    axes[-1, 0].set_xlabel("frame")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()) if title else None)  # room for the title
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


PLOT_TITLE = "mvtrack: mean joint error per frame (simulated recordings, against their truth)"


def _save_curves(panels, path: str) -> None:
    data = {}
    for p, (label, runs) in enumerate(panels):
        data[f"p{p}_label"] = np.array(label)
        for r, run_ in enumerate(runs):
            key = f"p{p}_r{r}"
            data[key + "_name"] = np.array(run_.name)
            data[key + "_frames"] = run_.frames
            data[key + "_mean"] = run_.joint_mean_mm
            data[key + "_max"] = run_.joint_max_mm
            data[key + "_status"] = np.array(run_.status)
            data[key + "_fps"] = np.array(run_.fps)
    np.savez_compressed(path, **data)


def merge_panels(*panel_lists):
    """Panels of several runs of the harness joined by recording (same label), runs in order, a
    configuration of a later list replacing the same one of an earlier list."""
    out: dict = {}
    for panels in panel_lists:
        for label, runs in panels:
            have = out.setdefault(label, [])
            for r in runs:
                names = [x.name for x in have]
                if r.name in names:
                    have[names.index(r.name)] = r
                else:
                    have.append(r)
    return list(out.items())


def _load_curves(path: str):
    z = np.load(path)
    panels = []
    p = 0
    while f"p{p}_label" in z:
        runs = []
        r = 0
        while f"p{p}_r{r}_name" in z:
            k = f"p{p}_r{r}"
            runs.append(Run(str(z[k + "_name"]), z[k + "_frames"], z[k + "_mean"], z[k + "_max"],
                            list(z[k + "_status"]), 0.0, float(z[k + "_fps"]), {}))
            r += 1
        panels.append((str(z[f"p{p}_label"]), runs))
        p += 1
    return panels


def format_table(rows: list[tuple[str, str, dict]]) -> str:
    keys = ["frames", "mean_mm", "worst_frame_mm", "max_joint_mm", "frames_to_loss", "frames_over_100mm",
            "not_ok", "fps"]
    extra = sorted({k for _, _, s in rows for k in s if k.startswith("mean_last")})
    keys += extra + [k for k in ("marker_mean_mm", "swing_mean_deg", "twist_mean_deg")
                     if any(k in s for _, _, s in rows)]
    head = "| recording | configuration | " + " | ".join(keys) + " |"
    lines = [head, "|" + "---|" * (len(keys) + 2)]
    for rec, cfg, s in rows:
        vals = []
        for k in keys:
            v = s.get(k)
            vals.append("-" if v is None else (f"{v:.1f}" if isinstance(v, float) else str(v)))
        lines.append(f"| {rec} | {cfg} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def select_scenarios(spec: str, long_frames: int | None = None, codec: str | None = None) -> list[Scenario]:
    """``fast``, ``long`` or scenario names, comma-separated -> the scenarios; with ``codec``, each
    recorded with that codec instead (named ``<name>_<codec>``)."""
    chosen = []
    for tok in spec.split(","):
        tok = tok.strip()
        if tok == "fast":
            chosen += list(FAST)
        elif tok == "long":
            chosen.append(replace(LONG, frames=long_frames or LONG.frames))
        else:
            found = [s for s in FAST + (LONG,) if s.name == tok]
            if not found:
                raise SystemExit(f"unknown scenario {tok!r}: use fast, long or one of "
                                 f"{', '.join(s.name for s in FAST + (LONG,))}")
            chosen += found
    if codec:
        chosen = [replace(s, name=f"{s.name}_{codec}", codec=codec) for s in chosen]
    return chosen


def _summary(r: Run) -> dict:
    """A run's summary; a long sequence's also over its last 500 frames."""
    return r.summary(500 if len(r.frames) >= 1500 else None)


def _report(rows: list[tuple[str, str, dict]], json_path: str | None) -> None:
    """The table on stdout, and as JSON at ``json_path`` when given."""
    print(format_table(rows))
    if json_path:
        with open(json_path, "w") as f:
            json.dump([{"recording": a, "configuration": b, **c} for a, b, c in rows], f, indent=1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mvtrack.harness", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/drift.png", help="PNG to write")
    ap.add_argument("--data", default=DEFAULT_DATA, help="folder of the generated recordings")
    ap.add_argument("--scenarios", default="fast,long", help="fast, long, or names (punch60,kick60,...)")
    ap.add_argument("--configs", default=None, help="comma-separated configuration names (default: all)")
    ap.add_argument("--long-frames", type=int, default=LONG.frames, help="frames of the long sequence")
    ap.add_argument("--frames", type=int, default=None, help="track at most this many frames of each")
    ap.add_argument("--codec", default=None, help="simulate the recordings with this codec instead (mjpg, mp4v, "
                    "...: lossy video; h264 through an external ffmpeg, see TRANSCODED; named <scenario>_<codec>)")
    ap.add_argument("--starts", default="0", help="comma-separated start frames: each recording is also tracked "
                    "from these frames on, from its true pose there (rows named <scenario>@<start>)")
    ap.add_argument("--json", default=None, help="also write the summaries as JSON here")
    ap.add_argument("--curves", default=None, help="also write the per-frame errors (.npz) here")
    ap.add_argument("--replot", default=None, help="only re-plot the curves of earlier --curves files (comma-"
                    "separated: joined by recording, a later file's configuration replacing an earlier one's); "
                    "with --json, their table too")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    if args.replot:
        panels = merge_panels(*(_load_curves(p) for p in args.replot.split(",")))
        plot(panels, args.out, PLOT_TITLE)
        _report([(label.split(":")[0], r.name, _summary(r)) for label, runs in panels for r in runs], args.json)
        return 0
    chosen = select_scenarios(args.scenarios, args.long_frames, args.codec)
    cfgs = configurations()
    if args.configs:
        want = [c.strip() for c in args.configs.split(",")]
        cfgs = {k: v for k, v in cfgs.items() if k in want}
    else:   # an option that is off is measured when asked for
        cfgs.pop(NO_CLIP_HOLES)
    panels, rows = [], []
    starts = [int(x) for x in args.starts.split(",")]
    for sc in chosen:
        folder = ensure_recording(sc, args.data)
        full = load_recording(folder, args.frames)
        for start in starts:
            rec = start_at(full, start)
            label = sc.name if start == 0 else f"{sc.name}@{start}"
            runs = []
            for name, opt in cfgs.items():
                r = run(rec, opt, name, background=background_of(name))
                s = _summary(r)
                log.info("%s / %s: %s", label, name, s)
                runs.append(r)
                rows.append((label, name, s))
            panels.append((f"{label}: {sc.motion} at {sc.fps:g} frames/s, 4 views 320x240", runs))
    plot(panels, args.out, PLOT_TITLE)
    if args.curves:
        _save_curves(panels, args.curves)
    _report(rows, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
