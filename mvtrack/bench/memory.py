"""Bench section: the soak, peak memory of ``mvtrack track`` against sequence length.

A synthetic capture (the default 12-part body in a smooth periodic whole-body
motion, procedurally textured, seen by 4 cameras of 160x120 in one FFV1 quad
video) of 300 and 3000 frames is tracked by a ``mvtrack track`` process. Its
resident memory is sampled from ``/proc/<pid>/status`` while it runs and its
peak (``ru_maxrss`` from ``wait4``) is reported. Streaming (video frames,
pose lines, bounded histories) keeps it constant in the sequence length: the
3000-frame peak equals the 300-frame one within a few MB.

To keep the soak short it runs at low cost per frame: 160x120 views, 2
pyramid levels, 1 Gauss-Newton iteration per level (the tracker's memory does
not depend on these beyond its fixed per-view buffers). :func:`synth_capture`
is also used by the reliability and resume tests.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

#: Sequence lengths of the soak.
SOAK_FRAMES = (300, 3000)
#: Tracker settings of the soak (low cost per frame; see the module docstring).
SOAK_OPTIONS = ("--levels", "2", "--iterations", "1")
VIEW_SIZE = (160, 120)
N_CAMERAS = 4
#: Distinct frames of the periodic motion (the video repeats them).
PERIOD = 120
#: Seconds between two RSS samples of the running process.
SAMPLE_S = 0.05
PROCESS_TIMEOUT_S = 900

# procedural texture (grey levels) on each part, in part coordinates (m); static textured background
_WAVES = ((np.array([41.0, 17.0, 29.0]), 38.0, 0.3), (np.array([-13.0, 53.0, 23.0]), 30.0, 1.1),
          (np.array([22.0, -31.0, 61.0]), 24.0, 2.0), (np.array([77.0, 40.0, -35.0]), 14.0, 0.7))


def _texture(p: np.ndarray, part: np.ndarray) -> np.ndarray:
    out = np.full(len(p), 128.0)
    for k, (f, a, ph) in enumerate(_WAVES):
        out += a * np.sin(p @ f + ph + 0.9 * part * (k + 1))
    return out


def ring_cameras(n: int = N_CAMERAS, size=VIEW_SIZE, radius: float = 3.5, height: float = 1.4,
                 target=(0.0, 0.0, 1.0)):
    """``n`` cameras on a ring around the body, the whole body in view."""
    from ..camera import Camera, look_at

    w, h = size
    f = 0.9 * w  # about 58 degrees horizontal field of view
    cams = []
    for k in range(n):
        a = 0.4 + 2 * np.pi * k / n
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        cams.append(Camera(f"cam{k + 1}", (w, h), K=K, R_world_cam=look_at(eye, target), t_world_cam=eye))
    return cams


def periodic_motion(body, n_frames: int, period: int = PERIOD, seed: int = 0) -> list[np.ndarray]:
    """Smooth whole-body motion repeating every ``period`` frames: (P, 4, 4) per frame."""
    from ..kinematics import apply_increment, forward_kinematics, rest_pose

    rng = np.random.default_rng(seed)
    n = body.layout.n
    amp = rng.uniform(0.1, 0.35, n)
    cycles = rng.integers(1, 3, n)           # whole cycles per period: the motion loops
    ph = rng.uniform(0, 2 * np.pi, n)
    out = []
    for t in range(n_frames):
        s = 2 * np.pi * (t % period) / period
        d = amp * np.sin(cycles * s + ph)
        d[:3] = [0.15 * np.sin(s), 0.08 * np.sin(2 * s), 0.0]
        d[3:6] *= 0.3
        out.append(forward_kinematics(body, apply_increment(body, rest_pose(body), d)))
    return out


def textured_views(renderer, cameras, T: np.ndarray) -> list[np.ndarray]:
    """(H, W) uint8 grey views of the body in pose ``T``."""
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


def synth_capture(folder, n_frames: int, *, cameras=None, layout: str = "quad", period: int = PERIOD,
                  fps: float = 30.0, seed: int = 0, edit=None, truth: bool = True) -> dict:
    """Write a synthetic capture into ``folder``: rig.yaml, video(s), init.jsonl, truth.jsonl.

    Args:
        cameras: the rig's cameras (default :func:`ring_cameras`).
        layout: ``quad`` (one video.avi, at most 4 cameras) or ``separate`` (cam<k>.avi each).
        period: distinct frames of the motion; the video repeats them.
        edit: optional ``edit(frame, views) -> views`` changing the (H, W) uint8 grey
            views of a frame before they are written (a black camera, noise, ...).
        truth: also write every frame's true pose.

    Returns:
        dict with ``rig``, ``videos`` (list), ``init``, ``truth``, ``body`` (paths) and
        ``T`` (the distinct true poses, frame ``i`` is ``T[i % period]``).
    """
    from ..body import default_body_path, load_default_body
    from ..posefile import PoseFrame, PoseWriter, write_poses
    from ..render import Renderer
    from ..rig import Layout, Rig, write_rig
    from ..video import VideoSink

    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    body = load_default_body()
    cams = list(cameras) if cameras is not None else ring_cameras()
    if layout == "quad":
        tiles = tuple(c.name for c in cams) + (None,) * (4 - len(cams))
        rig = Rig(fps, Layout("quad", tiles), tuple(cams))
        videos = [os.path.join(folder, "video.avi")]
    else:
        rig = Rig(fps, Layout("separate"), tuple(cams))
        videos = [os.path.join(folder, f"{c.name}.avi") for c in cams]
    rend = Renderer(body, cams, backend="numba")
    Ts = periodic_motion(body, min(period, n_frames), period, seed)
    frames = [textured_views(rend, cams, T) for T in Ts]
    paths = {"rig": os.path.join(folder, "rig.yaml"), "videos": videos, "body": default_body_path(),
             "init": os.path.join(folder, "init.jsonl"), "truth": os.path.join(folder, "truth.jsonl"), "T": Ts}
    write_rig(rig, paths["rig"])
    with VideoSink(rig, videos) as sink:
        for i in range(n_frames):
            views = frames[i % len(frames)]
            if edit is not None:
                views = edit(i, [v.copy() for v in views])
            sink.write(views)
    write_poses([PoseFrame.from_T(0, 0.0, "ok", body, Ts[0])], paths["init"])
    if truth:
        with PoseWriter(paths["truth"]) as w:
            for i in range(n_frames):
                w.write(PoseFrame.from_T(i, i / fps, "ok", body, Ts[i % len(Ts)]))
    return paths


def _vm_kb(pid: int, key: str) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def measure_track(cap: dict, out: str, extra=(), timeout: float = PROCESS_TIMEOUT_S) -> dict:
    """Run ``mvtrack track`` on a capture in a subprocess; its peak RSS and RSS samples.

    Returns:
        dict: ``seconds``, ``peak_mb`` (ru_maxrss of the process), ``samples``
        [(seconds since start, VmRSS MB)], ``rc``.
    """
    cmd = [sys.executable, "-m", "mvtrack", "-q", "track", cap["rig"], *cap["videos"], "--body", cap["body"],
           "--init", cap["init"], "-o", out, *SOAK_OPTIONS, *extra]
    errfile = tempfile.TemporaryFile()
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=errfile)
    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def sample():
        while not done.is_set():
            kb = _vm_kb(proc.pid, "VmRSS")
            if kb is not None:
                samples.append((time.perf_counter() - t0, kb / 1024.0))
            done.wait(SAMPLE_S)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    try:
        # wait4 gives this child's own rusage (peak RSS), whatever else ran before
        deadline = time.monotonic() + timeout
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                proc.kill()
                pid, status, ru = os.wait4(proc.pid, 0)
                break
            time.sleep(0.02)
        proc.returncode = os.waitstatus_to_exitcode(status)
    finally:
        done.set()
        th.join()
        errfile.seek(0)
        err = errfile.read()
        errfile.close()
    return {"seconds": time.perf_counter() - t0, "peak_mb": ru.ru_maxrss / 1024.0, "samples": samples,
            "rc": proc.returncode, "stderr": err.decode(errors="replace").strip()}


def _rss_at(samples, frac: float) -> float:
    """RSS (MB) of the sample nearest to ``frac`` of the run's duration."""
    if not samples:
        return float("nan")
    t_end = samples[-1][0]
    return min(samples, key=lambda s: abs(s[0] - frac * t_end))[1]


def run(report) -> None:
    rows = []
    with tempfile.TemporaryDirectory(prefix="mvtrack-soak-") as tmp:
        cap = synth_capture(os.path.join(tmp, "capture"), max(SOAK_FRAMES), truth=False)
        for n in SOAK_FRAMES:
            m = measure_track(cap, os.path.join(tmp, f"poses_{n}.jsonl"), ("--frames", str(n)))
            if m["rc"] != 0:
                raise RuntimeError(f"mvtrack track failed (exit {m['rc']}): {m['stderr']}")
            with open(os.path.join(tmp, f"poses_{n}.jsonl")) as fh:
                lines = sum(1 for _ in fh)
            rows.append([n, lines, m["seconds"], lines / m["seconds"], m["peak_mb"],
                         _rss_at(m["samples"], 0.25), _rss_at(m["samples"], 0.5), _rss_at(m["samples"], 0.95)])
    rows.append(["3000 - 300", "", "", "", rows[1][4] - rows[0][4], "", "", ""])
    report(f"memory: peak RSS of mvtrack track against sequence length ({N_CAMERAS} views "
           f"{VIEW_SIZE[0]}x{VIEW_SIZE[1]} quad FFV1, {' '.join(SOAK_OPTIONS)})",
           ["frames", "lines written", "process s", "frames/s", "peak RSS (MB)", "RSS at 25% (MB)",
            "RSS at 50% (MB)", "RSS at 95% (MB)"], rows)


if __name__ == "__main__":  # python -m mvtrack.bench.memory: this section alone
    from . import __main__ as bench

    sys.exit(bench.main(["--only", "memory", "--out", os.devnull]))
