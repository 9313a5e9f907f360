"""Bench section: the cost of each absolute term per frame (issue 10).

A short simulated recording (:mod:`mvtrack.harness`: a kick at 60 frames/s,
4 views of 320x240, textured subject in a textured room, a background clip)
tracked in this process with the new terms off, each alone, and the defaults
with the clip and without it (the video's temporal median; there also with the
edge term, off by default).
Tables:

* per frame (ms): the flow equations (build), the solve, each term's share
  (silhouette rows, template rows, edge rows, key-frame re-fits) and frames/s, with the
  mean joint error against the truth for context;
* per view (ms): the foreground mask and the distance-field pyramid of one
  frame (done in the reader thread, beside the solve), and the key-frame
  silhouette check (IoU; its render is the next frame's reference render).

Numbers move with the machine's load; the load average is printed.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import replace

import numpy as np

#: The recording: motion, frame rate, frames.
MOTION, FPS, FRAMES = "kick", 60.0, 150
#: Repetitions of the per-view timings (best reported).
VIEW_REPEATS = 30


def _configs():
    from ..tracker import TrackOptions

    d = TrackOptions()
    off = replace(d, silhouette=False, template=False, refit=False)
    return [("terms off", off, "clip"), ("+silhouette", replace(off, silhouette=True), "clip"),
            ("+template", replace(off, template=True), "clip"), ("+refit", replace(off, refit=True), "clip"),
            ("+edges", replace(off, edges=True), "clip"), ("defaults", d, "clip"),
            ("defaults, no clip (median bg)", d, "median"),
            ("defaults + edges, no clip", replace(d, edges=True), "median")]


def _best(fn, n=VIEW_REPEATS) -> float:
    fn()
    best = float("inf")
    for _ in range(n):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return 1e3 * best


def run(report) -> None:
    from .. import harness as H
    from ..foreground import ForegroundModel, clean_roi
    from ..silterms import SIL_BAND_PX, silhouette_frame

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    root = os.environ.get("MVTRACK_BENCH_DATA") or os.path.join(tempfile.gettempdir(), "mvtrack-bench-terms")
    sc = H.Scenario("kick60-short", MOTION, FPS, FRAMES, seed=4, blur=1)
    rec = H.load_recording(H.ensure_recording(sc, root))
    rows = []
    keys = ["build", "solve", "silhouette", "template", "edges", "refit", "render"]
    for name, opt, background in _configs():
        r = H.run(rec, opt, name, background=background)
        t = r.mean_timings
        rows.append([name] + [t.get(k, 0.0) for k in keys] + [r.fps, float(np.mean(r.joint_mean_mm))])
    report(f"terms: ms per frame, {MOTION} at {FPS:g} frames/s, 4 views 320x240, {FRAMES} frames "
           f"(in process; load {load:.1f})",
           ["configuration"] + [f"{k} ms" for k in keys] + ["frames/s", "mean joint error mm"], rows)
    bgs = H.backgrounds(rec, "clip")
    view = rec.frames[FRAMES // 2][0]
    fm = ForegroundModel(bgs[0])
    raw = fm.raw(view)
    mask, box = clean_roi(raw, fm.options, SIL_BAND_PX)
    from ..render import Renderer

    rend = Renderer(rec.body, rec.rig.cameras, backend="numba")
    labels, _ = rend.render(rec.truth[FRAMES // 2].T_array(rec.body), 0)
    vrows = [["foreground decision (colour model, 3x3 median)", _best(lambda: fm.raw(view))],
             ["mask clean-up in the subject's box", _best(lambda: clean_roi(raw, fm.options, SIL_BAND_PX))],
             ["distance-field pyramid (3 levels)", _best(lambda: silhouette_frame(mask, 3, box))],
             ["mask only (key frames without the silhouette term)", _best(lambda: fm.mask(view))],
             ["IoU of the model with the mask", _best(lambda: np.count_nonzero((labels > 0) & mask)
                                                      / max(1, np.count_nonzero((labels > 0) | mask)))]]
    report("terms: ms per view (the masks are made in the reader thread)", ["step", "ms"], vrows)
