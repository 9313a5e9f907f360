"""Fit-init's restarts of one recording side by side: per restart the mean IoU, the photo inconsistency
of the full-size views and the mean error of the part origins against the truth (mm).

    .venv/bin/python scripts/fit_restarts.py FOLDER [--restarts 5]

FOLDER is an ``mvtrack simulate`` output or a harness recording (rig.yaml, body.yaml, guess.yaml,
truth.jsonl, video.* or video_CAM.*, background.* or background_CAM.*). fit-init runs as ``mvtrack fit-init`` does; one JSON line on stdout
(fit-init's table on stderr); the fit goes to FOLDER/fit_restarts.jsonl.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import json
import os
import sys

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder")
    ap.add_argument("--restarts", type=int, default=5)
    args = ap.parse_args()
    import mvtrack.fitinit as F
    from mvtrack.body import load_body
    from mvtrack.cli import main as cli
    from mvtrack.posefile import read_single_pose
    from mvtrack.render import Renderer

    rows = []
    fit_once = F._fit_once

    def recorded(cameras, body, masks, init, options, views):
        res = fit_once(cameras, body, masks, init, options, views)
        renders = Renderer(res.body, cameras, backend="numba").render_all(res.T_world_part)
        pi, _ = F.photo_inconsistency(cameras, [np.asarray(v, np.float32) for v in views], renders)
        rows.append((float(np.mean(res.iou_after)), float(pi), res.T_world_part.copy()))
        return res

    F._fit_once = recorded
    d = args.folder
    videos = sorted(glob.glob(os.path.join(d, "video.*"))) or sorted(glob.glob(os.path.join(d, "video_*.*")))
    backgrounds = sorted(glob.glob(os.path.join(d, "background.*"))) or \
        sorted(glob.glob(os.path.join(d, "background_*.*")))
    if not videos:
        raise SystemExit(f"{d}: no video.* or video_CAM.* file")
    out = os.path.join(d, "fit_restarts.jsonl")
    try:
        with contextlib.redirect_stdout(sys.stderr):   # fit-init's own table
            cli(["-q", "fit-init", os.path.join(d, "rig.yaml"), *videos, "--body", os.path.join(d, "body.yaml"),
                 "--guess", os.path.join(d, "guess.yaml"), *[a for b in backgrounds for a in ("--background", b)],
                 "--restarts", str(args.restarts), "-o", out], standalone_mode=False)
    finally:
        F._fit_once = fit_once
    body = load_body(os.path.join(d, "body.yaml"))
    truth = read_single_pose(os.path.join(d, "truth.jsonl")).T_array(body)
    restarts = [{"iou": round(iou, 4), "photo_inconsistency": round(pi, 4),
                 "error_mm": round(1000 * float(np.linalg.norm(T[:, :3, 3] - truth[:, :3, 3], axis=1).mean()), 1)}
                for iou, pi, T in rows]
    print(json.dumps({"recording": os.path.basename(os.path.normpath(d)), "restarts": restarts}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
