"""Bench section: region + depth rendering, ms per view and per 4-view frame.

The default 12-part body seen by four cameras at 3.5 m, at 320x240 and
640x480, for every backend: numba in this process, each pyrender GL platform
in its own subprocess (PyOpenGL fixes its platform per process). Times are
the best of several batches after a warm-up (the least disturbed by other
load on a shared machine); JIT compile, shader compile and mesh upload are
excluded and reported separately as start-up.

Colour views (the simulator's, :meth:`mvtrack.simulate.Scene.shade`: the
default body in its outfit in the textured room, lambert shading) are a
second table: the numpy path in this process, pyrender
(:mod:`mvtrack.render_color`) on each GL platform in its own subprocess;
start-up there includes baking the textures and drawing the room once per
camera.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

SIZES = ((320, 240), (640, 480))
N_CAMERAS = 4
#: Timing batches and renders per batch (the best batch is reported).
BATCHES = 7
FRAMES_PER_BATCH = 10
GL_BACKENDS = ("egl", "osmesa")
#: Colour views are slower (numpy path): fewer, shorter batches.
COLOR_BATCHES = 3
COLOR_FRAMES_PER_BATCH = 4
COLOR_SEED = 0
SUBPROCESS_TIMEOUT_S = 600


def bench_cameras(size):
    from ..camera import Camera, look_at

    w, h = size
    s = w / 320.0
    cams = []
    for k, a in enumerate(np.deg2rad([0.0, 90.0, 180.0, 270.0]) + 0.3):
        eye = np.array([3.5 * np.cos(a), 3.5 * np.sin(a), 1.4])
        K = np.array([[330.0 * s, 0, (w - 1) / 2 + 3.0], [0, 330.0 * s, (h - 1) / 2 - 2.0], [0, 0, 1]])
        cams.append(Camera(f"cam{k + 1}", size, K=K, R_world_cam=look_at(eye, [0, 0, 1.1]),
                           t_world_cam=eye))
    return cams


def bench_poses(body):
    """A few poses (rest, arms raised) so that timings are not one lucky view."""
    from ..kinematics import forward_kinematics, rest_pose
    from ..rotations import exp_so3

    pose = rest_pose(body)
    out = [forward_kinematics(body, pose)]
    R = pose.R_local.copy()
    R[body.index["upper_arm_r"]] = exp_so3([0.0, -1.2, 0.0])
    R[body.index["forearm_r"]] = exp_so3([1.3, 0.0, 0.0])
    R[body.index["upper_arm_l"]] = exp_so3([0.9, 0.0, 0.0])
    R[body.index["thigh_l"]] = exp_so3([0.0, -0.6, 0.0])
    out.append(forward_kinematics(body, type(pose)(R, pose.t_root)))
    return out


def measure(backend: str) -> list[dict]:
    """Time ``backend`` in this process: one dict per image size."""
    from ..body import load_default_body
    from ..render import Renderer, gl_context

    body = load_default_body()
    poses = bench_poses(body)
    results = []
    for size in SIZES:
        t0 = time.perf_counter()
        r = Renderer(body, bench_cameras(size), backend=backend)
        for T in poses:
            r.render_all(T)
        startup = time.perf_counter() - t0
        view_ms, frame_ms = [], []
        for _ in range(BATCHES):
            t = time.perf_counter()
            for k in range(FRAMES_PER_BATCH):
                r.render(poses[k % len(poses)], k % N_CAMERAS)
            view_ms.append((time.perf_counter() - t) / FRAMES_PER_BATCH * 1e3)
            t = time.perf_counter()
            for k in range(FRAMES_PER_BATCH):
                r.render_all(poses[k % len(poses)])
            frame_ms.append((time.perf_counter() - t) / FRAMES_PER_BATCH * 1e3)
        device = "CPU (numba)" if r.backend == "numba" else gl_context().gl_renderer.split(" / ")[0]
        results.append({"backend": r.backend, "device": device, "size": list(size), "view_ms": float(np.min(view_ms)),
                        "frame_ms": float(np.min(frame_ms)), "startup_s": startup})
    return results


def measure_color(renderer: str) -> list[dict]:
    """Time the simulator's colour views in this process: ``renderer`` ``numpy``, or
    ``egl`` / ``osmesa`` for pyrender on that platform; one dict per image size."""
    from ..body import load_default_body
    from ..simulate import Appearance, Scene

    body = load_default_body()
    poses = bench_poses(body)
    results = []
    for size in SIZES:
        t0 = time.perf_counter()
        if renderer == "numpy":
            scene = Scene(body, bench_cameras(size), Appearance(), np.random.default_rng(COLOR_SEED),
                          backend="numba")
        else:
            scene = Scene(body, bench_cameras(size), Appearance(), np.random.default_rng(COLOR_SEED),
                          backend=renderer, renderer="pyrender")
        for i in range(N_CAMERAS):
            scene.shade(i, poses[0], labels=False)
        startup = time.perf_counter() - t0
        view_ms, frame_ms = [], []
        for _ in range(COLOR_BATCHES):
            t = time.perf_counter()
            for k in range(COLOR_FRAMES_PER_BATCH):
                scene.shade(k % N_CAMERAS, poses[k % len(poses)], labels=False)
            view_ms.append((time.perf_counter() - t) / COLOR_FRAMES_PER_BATCH * 1e3)
            t = time.perf_counter()
            for k in range(COLOR_FRAMES_PER_BATCH):
                for i in range(N_CAMERAS):
                    scene.shade(i, poses[k % len(poses)], labels=False)
            frame_ms.append((time.perf_counter() - t) / COLOR_FRAMES_PER_BATCH * 1e3)
        if renderer == "numpy":
            device = "CPU (numpy)"
        else:
            from ..render import gl_context

            device = gl_context().gl_renderer.split(" / ")[0]
        results.append({"backend": renderer, "device": device, "size": list(size), "view_ms": float(np.min(view_ms)),
                         "frame_ms": float(np.min(frame_ms)), "startup_s": startup})
    return results


def _measure_subprocess(backend: str, color: bool = False) -> list[dict] | str:
    env = dict(os.environ)
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        proc = subprocess.run([sys.executable, "-m", __name__, "--backend", backend] + (["--color"] if color else []),
                              capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S, env=env)
    except subprocess.TimeoutExpired:
        return f"timed out after {SUBPROCESS_TIMEOUT_S} s"
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
        return lines[-1] if lines else f"exit code {proc.returncode}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(report) -> None:
    from ..body import load_default_body

    n_tri = load_default_body().n_triangles
    measured = {"numba": measure("numba")}
    for b in GL_BACKENDS:
        measured[b] = _measure_subprocess(b)
    rows = _table_rows(measured, "numba")
    report(f"Region + depth rendering (default body, {n_tri} triangles, {N_CAMERAS} views, "
           f"{os.cpu_count()} CPUs)", ["backend", "device", "size", "ms / view", f"ms / {N_CAMERAS}-view frame",
                                      "start-up s (incl. JIT/shaders)"], rows)
    run_color(report)


def _table_rows(measured: dict, local: str) -> list:
    """Table rows of ``{name: [measurement] | 'why unavailable'}``; names other than ``local`` are GL
    platforms, labelled ``pyrender-<platform>``."""
    rows = []
    for name, res in measured.items():
        label = name if name == local else f"pyrender-{name}"
        if isinstance(res, str):
            rows.append([label, "-", "-", "-", "-", f"unavailable: {res}"])
            continue
        for r in res:
            rows.append([label, r["device"], f"{r['size'][0]}x{r['size'][1]}", r["view_ms"], r["frame_ms"],
                         f"{r['startup_s']:.2f}"])
    return rows


def run_color(report) -> None:
    """The colour table: numpy path here, pyrender per GL platform in subprocesses."""
    measured = {"numpy": measure_color("numpy")}
    for b in GL_BACKENDS:
        measured[b] = _measure_subprocess(b, color=True)
    rows = _table_rows(measured, "numpy")
    report(f"Colour views of the simulator (textured default body in the room, lambert, {N_CAMERAS} views, "
           f"{os.cpu_count()} CPUs)", ["renderer", "device", "size", "ms / view", f"ms / {N_CAMERAS}-view frame",
                                      "start-up s (incl. texture bake, room)"], rows)


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="time one render backend; JSON on stdout")
    ap.add_argument("--backend", required=True)
    ap.add_argument("--color", action="store_true", help="time the simulator's colour views instead")
    args = ap.parse_args(argv)
    print(json.dumps(measure_color(args.backend) if args.color else measure(args.backend)))
    return 0


if __name__ == "__main__":
    sys.exit(_main())
