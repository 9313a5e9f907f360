"""Bench section: tracking speed (frames/s, time split), the equation builder, whole-process rate.

The default 12-part body (39 parameters) walking (the built-in walk), seen
by 1, 2 or 4 cameras of 320x240 at 3.5 m, textured procedurally (a texture
fixed on each part, a static textured background; rendered through the
project's own renderer and back-projected). Tables:

* the numba builder (fused, per-part 6x6 blocks) against the vectorised numpy
  reference (rows by broadcasting, ``A.T @ A`` by BLAS) on the same frame's
  level-0 equations of 4 views: ms per build, their ratio, ms per 15,000
  equations (best of several batches);
* frames/s of the tracker in this process and the time split per frame
  (render, gradients, equation build, solve, I/O), for 1, 2 and 4 cameras,
  with one iteration on one level and with the defaults;
* the whole ``mvtrack track`` process on a quad video (start-up included), with
  the cost of the key frames per frame (silhouette checks and re-fits, from the
  ``keyframes`` and ``refit`` timings of the pose lines) and the process with
  ``--no-refit``; and its start-up split (the ``start-up`` log line of
  ``mvtrack track``: imports, body meshes, background model, first frame with
  the numba cache loads), warm (the body's meshes from the mesh cache of
  :mod:`mvtrack.body`, as from the second run on) and with an empty mesh cache;
* large views: the whole process on ``mvtrack simulate``'s punch seen by 6 views of
  640x480 (one MJPG video each, no clip: the first-frame backgrounds and the hole
  filling in use), with its accuracy, and once more with the views halved (``--downscale``).

``MVTRACK_BENCH_BASELINE=DIR`` (a source tree, e.g. a ``git worktree`` of an
older commit) also runs the process rows with that tree's code, interleaved with
this tree's runs so that both see the same load. ``MVTRACK_BENCH_TRACK=process``
runs only the process tables (``python -m mvtrack.bench --only track``).

Numbers on a shared machine move with its load: the tables give the best of a
few runs, and the frame rates also by CPU time (user + system of the process,
all threads), which the load of other processes does not inflate; the load
average at the start is printed with the tables.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

SIZE = (320, 240)
#: Frames of the in-process runs and of the process run.
FRAMES_INPROCESS = 120
FRAMES_PROCESS = 300
#: Repetitions (best reported).
REPEATS = 2
BUILD_BATCHES = 7
BUILD_PER_BATCH = 10
PROCESS_TIMEOUT_S = 600

# procedural texture (grey levels) on each part, in part coordinates (m)
_WAVES = ((np.array([41.0, 17.0, 29.0]), 38.0, 0.3), (np.array([-13.0, 53.0, 23.0]), 30.0, 1.1),
          (np.array([22.0, -31.0, 61.0]), 24.0, 2.0), (np.array([77.0, 40.0, -35.0]), 14.0, 0.7))


def _texture(p, part):
    out = np.full(len(p), 128.0)
    for k, (f, a, ph) in enumerate(_WAVES):
        out += a * np.sin(p @ f + ph + 0.9 * part * (k + 1))
    return out


def bench_cameras(n: int, size=SIZE):
    from ..camera import Camera, look_at

    w, h = size
    cams = []
    for k in range(n):
        a = 0.4 + 2 * np.pi * k / 4
        eye = np.array([3.5 * np.cos(a), 3.5 * np.sin(a), 1.4])
        K = np.array([[300.0, 0, (w - 1) / 2], [0, 300.0, (h - 1) / 2], [0, 0, 1]])
        cams.append(Camera(f"cam{k + 1}", size, K=K, R_world_cam=look_at(eye, [0, 0, 1.0]), t_world_cam=eye))
    return cams


def motion(body, n_frames: int, seed: int = 0):
    """The built-in walk (:mod:`mvtrack.motions`) at 30 frames/s: list of (P, 4, 4)."""
    from ..kinematics import forward_kinematics
    from ..motions import MOTIONS

    poses = MOTIONS["walk"].fn(body, n_frames, 30.0, np.random.default_rng(seed))[:n_frames]
    return [forward_kinematics(body, p) for p in poses]


def textured_views(renderer, cameras, T):
    views = []
    for i, cam in enumerate(cameras):
        labels, depth = renderer.render(T, i)
        h, w = labels.shape
        vv, uu = np.nonzero(labels)
        z = depth[vv, uu].astype(float)
        K = cam.K
        p_w = cam.cam_to_world(np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], 1))
        part = labels[vv, uu].astype(np.int64) - 1
        p = np.einsum("nji,nj->ni", T[part, :3, :3], p_w - T[part, :3, 3])
        ug, vg = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        img = 90.0 + 30.0 * np.sin(0.11 * ug + 0.5 * i) * np.cos(0.07 * vg)
        img[vv, uu] = _texture(p, part)
        views.append(np.clip(img, 0, 255).astype(np.uint8))
    return views


def _best_time(fn, batches=BUILD_BATCHES, per=BUILD_PER_BATCH) -> float:
    fn()
    best = float("inf")
    for _ in range(batches):
        t = time.perf_counter()
        for _ in range(per):
            fn()
        best = min(best, (time.perf_counter() - t) / per)
    return best


def bench_builder(body, cams, Ts, renderer):
    """(n equations, numba ms, numpy ms) for the level-0 equations of all views of one frame."""
    from .. import equations as eq
    from ..tracker import TrackOptions, Tracker

    tr = Tracker(body, cams, TrackOptions(), renderer)
    tr.load(textured_views(renderer, cams, Ts[0]))
    tr.advance()
    tr.load(textured_views(renderer, cams, Ts[1]))
    pts = [p[0] for p in tr.extract(Ts[0], renderer.render_all(Ts[0]))]
    T = Ts[1]
    ne = eq.NormalEquations(len(body.parts), tr.cols.n)
    resid = [np.zeros(p.n) for p in pts]
    stacks = [v.stacks[0] for v in tr.next_images]
    Ks = [c.K for c in tr.cameras]

    def numba_build():
        ne.reset()
        for vi, p in enumerate(pts):
            eq.accumulate(ne, p, T, tr.T_cam_world[vi], Ks[vi], stacks[vi], eq.ROBUST_HUBER, 20.0, resid[vi])
        ne.finish(T, tr.cols)

    imgs = [(np.ascontiguousarray(s[:, :, 0]), np.ascontiguousarray(s[:, :, 1]),
             np.ascontiguousarray(s[:, :, 2])) for s in stacks]

    def numpy_build():
        H = np.zeros((tr.cols.n, tr.cols.n))
        for vi, p in enumerate(pts):
            Hv, gv, _ = eq.reference_normal_equations(tr.cols, p, T, tr.T_cam_world[vi], Ks[vi], *imgs[vi],
                                                      eq.ROBUST_HUBER, 20.0)
            H += Hv
        return H

    numba_build()
    n_eq = ne.n_equations
    H_nb = ne.H.copy()
    H_np = numpy_build()
    rel = float(np.abs(H_nb - H_np).max() / np.abs(H_np).max())
    return n_eq, 1e3 * _best_time(numba_build), 1e3 * _best_time(numpy_build, batches=3, per=3), rel


def bench_inprocess(body, cams, Ts, views, options):
    """(best summary, its CPU seconds)."""
    from ..rig import Layout, Rig
    from ..trackrun import track

    rig = Rig(30.0, Layout("separate"), tuple(cams))
    best = None
    for _ in range(REPEATS):
        c = time.process_time()
        s = track(rig, body, views, Ts[0], options)
        cpu = time.process_time() - c
        if best is None or s.fps > best[0].fps:
            best = (s, cpu)
    return best


#: The source tree of a baseline to run side by side (see the module docstring).
ENV_BASELINE = "MVTRACK_BENCH_BASELINE"
#: ``process``: only the process tables.
ENV_PARTS = "MVTRACK_BENCH_TRACK"


def _run_process(args, timeout=PROCESS_TIMEOUT_S, tree: str | None = None,
                 extra_env: dict | None = None) -> tuple[float, float, str]:
    """(wall s, CPU s of the child: user + system, its stderr); ``tree``: run that source tree's code."""
    import resource

    env = dict(os.environ, MVTRACK_PROGRESS="0", **(extra_env or {}))
    if tree is not None:
        env["PYTHONPATH"] = tree
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "mvtrack", "track", *args], check=True, timeout=timeout,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env, cwd=tree)
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), p.stderr


#: The mesh cache's folder (:data:`mvtrack.body.ENV_CACHE`): the process runs use the user's (warm after
#: the first run); the start-up table adds a row of this tree with an empty one.
ENV_MESH_CACHE = "MVTRACK_CACHE"
COLD_ROW = "this tree, empty mesh cache"

#: Start-up parts of the ``start-up`` log line of ``mvtrack track`` (name in the line, column).
STARTUP_PARTS = (("command line", "command-line imports (s)"), ("imports", "library imports (s)"),
                 ("body", "body meshes (s)"), ("initial pose and cache warm-up", "initial pose + cache warm-up (s)"),
                 ("waiting for the background", "background wait (s)"), ("video and output", "video + output (s)"),
                 ("tracker set-up and first frame", "tracker set-up + first frame (s)"))


def startup_split(stderr: str) -> dict:
    """{part: seconds} of the ``start-up`` log line ({} if there is none: an older tree)."""
    m = re.search(r"start-up ([0-9.]+) s: (.*) s \(", stderr)
    if not m:
        return {}
    out = {"total": float(m.group(1))}
    for name, val in re.findall(r"([^,]+?) ([0-9.]+)(?:, |$)", m.group(2)):
        out[name.strip()] = float(val)
    return out


def keyframe_costs(path: str) -> tuple[float, float, int]:
    """(key-frame ms per frame: check + re-fits, re-fit ms per frame, re-fits) of a pose file."""
    kf = rf = 0.0
    n = refits = 0
    with open(path) as f:
        for line in f:
            t = json.loads(line).get("timings", {})
            n += 1
            kf += t.get("keyframes", t.get("refit", 0.0))
            rf += t.get("refit", 0.0)
            refits += "refit" in t
    return kf / max(n, 1), rf / max(n, 1), refits


def _accuracy_and_costs(body, path: str, truth) -> tuple[dict, tuple[float, float, int]]:
    """(``evaluate`` summary against ``truth``, :func:`keyframe_costs`) of a pose file."""
    from ..evaluate import evaluate
    from ..posefile import PoseReader

    return evaluate(body, list(PoseReader(path)), truth).summary(), keyframe_costs(path)


def write_process_inputs(tmp: str, codecs=("ffv1", "mjpg"), body=None, Ts=None, views4=None) -> dict:
    """The process rows' inputs in ``tmp``: rig.yaml, init.jsonl, video_<codec>.avi (the 4-view walk
    of :data:`FRAMES_PROCESS` frames as a 640x480 quad). Returns {codec: video path}."""
    from ..body import load_default_body
    from ..posefile import PoseFrame, write_poses
    from ..rig import Layout, Rig, write_rig
    from ..video import VideoSink

    cams4 = bench_cameras(4)
    if views4 is None:
        from ..render import Renderer

        body = load_default_body()
        Ts = motion(body, FRAMES_PROCESS)
        rend4 = Renderer(body, cams4, backend="numba")
        views4 = [textured_views(rend4, cams4, T) for T in Ts]
    rig = Rig(30.0, Layout("quad", tuple(c.name for c in cams4)), tuple(cams4))
    write_rig(rig, os.path.join(tmp, "rig.yaml"))
    write_poses([PoseFrame.from_T(0, 0.0, "ok", body, Ts[0])], os.path.join(tmp, "init.jsonl"))
    videos = {}
    for codec in codecs:
        video = os.path.join(tmp, f"video_{codec}.avi")
        sink = VideoSink(rig, video, codec=codec)
        for v in views4:
            sink.write([np.repeat(x[:, :, None], 3, axis=2) for x in v])
        sink.close()
        videos[codec] = video
    return videos


def run(report) -> None:
    from ..body import load_default_body
    from ..render import Renderer

    body = load_default_body()
    cams4 = bench_cameras(4)
    Ts = motion(body, FRAMES_PROCESS)
    rend4 = Renderer(body, cams4, backend="numba")
    views4 = [textured_views(rend4, cams4, T) for T in Ts]

    if os.environ.get(ENV_PARTS, "").strip() != "process":
        _inprocess_tables(report, body, cams4, Ts, rend4, views4)
    _process_tables(report, body, Ts, views4)
    _large_views_table(report)


#: The large-views row: ``mvtrack simulate`` of a punch seen by LARGE_CAMERAS views of LARGE_SIZE, one MJPG
#: video per camera, tracked with the defaults and no clip of the empty scene (the subject starts in place:
#: the temporal median holds it, the first-frame backgrounds and the hole filling are in use).
LARGE_CAMERAS = 6
LARGE_SIZE = "640x480"
LARGE_FRAMES = 60
#: ... and this tree once more with the views halved this many times (``mvtrack track --downscale``).
LARGE_DOWNSCALE = 1


def _large_views_table(report) -> None:
    from ..body import load_body
    from ..posefile import PoseReader
    from ..rig import load_rig

    baseline = os.environ.get(ENV_BASELINE) or None
    trees = [("this tree", None)] + ([(f"baseline {_describe(baseline)}", baseline)] if baseline else [])
    rows = []
    with tempfile.TemporaryDirectory(prefix="mvtrack-bench-large-") as tmp:
        rec = os.path.join(tmp, "rec")
        subprocess.run([sys.executable, "-m", "mvtrack", "simulate", "-o", rec, "--motion", "punch",
                        "--frames", str(LARGE_FRAMES), "--cameras", str(LARGE_CAMERAS), "--size", LARGE_SIZE,
                        "--layout", "separate", "--codec", "mjpg", "--calibration", "none"], check=True,
                       timeout=PROCESS_TIMEOUT_S, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       env=dict(os.environ, MVTRACK_PROGRESS="0"))
        rig = load_rig(os.path.join(rec, "rig.yaml"))
        videos = [os.path.join(rec, f"video_{c.name}.avi") for c in rig.cameras]
        body = load_body(os.path.join(rec, "body.yaml"))
        truth = list(PoseReader(os.path.join(rec, "truth.jsonl")))
        base = [os.path.join(rec, "rig.yaml"), *videos, "--body", os.path.join(rec, "body.yaml"),
                "--init", os.path.join(rec, "init.jsonl")]
        load = os.getloadavg()[0]
        runs = [(name, tree, []) for name, tree in trees] + [(f"this tree, --downscale {LARGE_DOWNSCALE}", None,
                                                              ["--downscale", str(LARGE_DOWNSCALE)])]
        for k, (name, tree, extra) in enumerate(runs):   # one run each (a minute apiece), one after the other
            out = os.path.join(tmp, f"poses_{k}.jsonl")
            wall, cpu, err = _run_process(base + extra + ["-o", out], tree=tree)
            s, (kf, rf, nref) = _accuracy_and_costs(body, out, truth)
            rows.append([name, LARGE_FRAMES, wall, LARGE_FRAMES / wall, LARGE_FRAMES / cpu,
                         startup_split(err).get("total", ""), kf, rf, nref, s["joint_mean_mm"],
                         s["marker_mean_mm"]])
    report(f"track: large views, the whole `mvtrack track` process: {LARGE_CAMERAS} views of {LARGE_SIZE}, one MJPG "
           f"video each, `mvtrack simulate --motion punch`, defaults, no clip of the empty scene "
           f"(load average {load:.1f} on {os.cpu_count()} CPUs)",
           ["code", "frames", "wall (s)", "frames/s (wall)", "frames/s (CPU time, all threads)",
            "start-up (s, logged)", "key frames ms/frame", "re-fits ms/frame", "re-fits",
            "joint error mean (mm)", "distal marker error mean (mm)"], rows)


def _inprocess_tables(report, body, cams4, Ts, rend4, views4) -> None:
    from ..render import Renderer
    from ..tracker import TrackOptions

    # --- builder ---------------------------------------------------------------------
    n_eq, t_nb, t_np, rel = bench_builder(body, cams4, Ts, rend4)
    report("track: normal-equation builder, 4 views, level 0 (one Gauss-Newton iteration)",
           ["equations", "numba fused (ms)", "numpy reference (ms)", "numpy / numba",
            "numba ms per 15,000 equations", "max rel. difference"],
           [[n_eq, t_nb, t_np, t_np / t_nb, t_nb * 15000 / n_eq, f"{rel:.1e}"]])

    # --- in-process frames/s -------------------------------------------------------------
    configs = [("1 iteration, 1 level", TrackOptions(iterations=1, levels=1)),
               ("1 iteration, 3 levels", TrackOptions(iterations=1)),
               ("defaults (3 it. x 3 levels)", TrackOptions())]
    rows = []
    for n in (1, 2, 4):
        cams = cams4[:n]
        rend = Renderer(body, cams, backend="numba")
        views = [v[:n] for v in views4[:FRAMES_INPROCESS]]
        for name, opt in configs:
            s, cpu = bench_inprocess(body, cams, Ts, views, opt)
            mt = s.mean_timings
            total = sum(mt.get(k, 0.0) for k in ("render", "gradients", "build", "solve", "io"))
            rows.append([n, name, s.fps, s.frames / max(cpu, 1e-9), mt.get("render", 0), mt.get("gradients", 0),
                         mt.get("build", 0), mt.get("solve", 0), mt.get("io", 0), mt.get("decode", 0), total])
        del rend
    report(f"track: frames/s in process and time per frame (ms), {SIZE[0]}x{SIZE[1]} views, "
           f"{FRAMES_INPROCESS} frames, 39 parameters (load average {os.getloadavg()[0]:.1f} on "
           f"{os.cpu_count()} CPUs)",
           ["cameras", "settings", "frames/s (wall)", "frames/s (CPU time)", "render",
            "gradients (hand-over of the reader's pyramids)", "build", "solve", "io",
            "grey+undistort+pyramids+masks (reader thread)", "sum"], rows)


def _process_tables(report, body, Ts, views4) -> None:
    from ..body import default_body_path
    from ..posefile import PoseFrame

    truth = [PoseFrame.from_T(i, 0.0, "ok", body, T) for i, T in enumerate(Ts)]
    # --- whole process on a quad video ----------------------------------------------------
    baseline = os.environ.get(ENV_BASELINE) or None
    trees = [("this tree", None)] + ([(f"baseline {_describe(baseline)}", baseline)] if baseline else [])
    rows, split_rows = [], []
    with tempfile.TemporaryDirectory(prefix="mvtrack-bench-") as tmp:
        videos = write_process_inputs(tmp, body=body, Ts=Ts, views4=views4)
        load = os.getloadavg()[0]
        for codec, video in videos.items():
            base = [os.path.join(tmp, "rig.yaml"), video, "--body", default_body_path(),
                    "--init", os.path.join(tmp, "init.jsonl")]
            # start-up: a run of the initial frame and one solved frame (best of REPEATS), trees interleaved;
            # this tree also with an empty mesh cache (a first run: trimesh builds the body's meshes)
            starts = {name: [] for name, _ in trees}
            cold = []
            for r in range(REPEATS):
                for name, tree in trees:
                    starts[name].append(_run_process(base + ["--frames", "2", "-o", os.path.join(tmp, "p.jsonl")],
                                                     tree=tree))
                cold.append(_run_process(base + ["--frames", "2", "-o", os.path.join(tmp, "p.jsonl")],
                                         extra_env={ENV_MESH_CACHE: os.path.join(tmp, f"cache_{codec}_{r}")}))
            startup = {}
            for name, runs in [(name, starts[name]) for name, _ in trees] + [(COLD_ROW, cold)]:
                wall, _, err = min(runs)
                if name != COLD_ROW:
                    startup[name] = wall
                sp = startup_split(err)
                split_rows.append([codec, name, wall, sp.get("total", "")]
                                  + [sp.get(key, "") for key, _ in STARTUP_PARTS])
            for label, extra in (("1 iteration, 3 levels", ["--iterations", "1"]),
                                 ("1 iteration, 3 levels, --no-refit", ["--iterations", "1", "--no-refit"]),
                                 ("defaults", []), ("defaults, --no-refit", ["--no-refit"])):
                res = {name: [] for name, _ in trees}
                for _ in range(REPEATS):
                    for name, tree in trees:
                        out = os.path.join(tmp, f"poses_{len(res[name])}_{tree is None}.jsonl")
                        wall, cpu, _ = _run_process(base + extra + ["-o", out], tree=tree)
                        res[name].append((wall, cpu, out))
                for name, _ in trees:
                    wall, cpu, out = min(res[name])
                    s, (kf, rf, nref) = _accuracy_and_costs(body, out, truth)
                    rows.append([codec, label, name, FRAMES_PROCESS, wall, FRAMES_PROCESS / wall,
                                 FRAMES_PROCESS / cpu, startup[name], kf, rf, nref, s["joint_mean_mm"],
                                 s["marker_mean_mm"]])
    report(f"track: the whole `mvtrack track` process (start-up included), 4 views of {SIZE[0]}x{SIZE[1]} "
           f"in a 640x480 quad video (load average {load:.1f} on {os.cpu_count()} CPUs; best of {REPEATS})",
           ["codec", "settings", "code", "frames", "wall (s)", "frames/s (wall)", "frames/s (CPU time, all threads)",
            "start-up (s, 2-frame run)", "key frames ms/frame (checks + re-fits)", "re-fits ms/frame", "re-fits",
            "joint error mean (mm)", "distal marker error mean (mm)"], rows)
    report("track: start-up of `mvtrack track` (a run of 2 frames, defaults: the initial pose and one solved "
           "frame; the split from its `start-up` log line, the background model decoding in a thread meanwhile)",
           ["codec", "code", "process wall (s)", "logged (s, from the import of mvtrack.cli)"] + [c for _, c in STARTUP_PARTS],
           split_rows)


def _describe(tree: str) -> str:
    """A source tree's commit (short hash), else its path."""
    try:
        return subprocess.run(["git", "-C", tree, "rev-parse", "--short", "HEAD"], check=True,
                              capture_output=True, text=True).stdout.strip() or tree
    except (OSError, subprocess.CalledProcessError):
        return tree
