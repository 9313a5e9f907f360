"""The tracker's foreground masks of harness recordings against their true silhouettes.

    .venv/bin/python scripts/mask_iou.py FOLDER [FOLDER ...] [--background clip|median] [--frames 17]

FOLDER is a harness recording (``python -m mvtrack.harness`` writes them to /tmp/mvtrack-drift).
The masks are made as ``mvtrack track`` makes them from a background model (the options it derives
from the codec: the halo rule on lossy colour video, the 1 px tolerance on inter-frame coding), with
:attr:`mvtrack.silhouette.SilhouetteOptions.halo_luma` off and on; the true silhouettes are the body
rendered at the true pose. Without a clip (``--background median``) the numbers include the places
where the median holds the subject, which the tracker treats as holes. One JSON line per recording
on stdout: per setting the mean and worst IoU over the sampled frames x views, and the subject's
pixels missed and the extra pixels, both as fractions of the subject's pixel count.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--background", choices=("clip", "median"), default="clip")
    ap.add_argument("--frames", type=int, default=17, help="frames sampled evenly over each recording")
    args = ap.parse_args()
    from mvtrack import harness
    from mvtrack.foreground import ForegroundModel
    from mvtrack.fitinit import render_labels
    from mvtrack.kinematics import pose_from_world
    from mvtrack.silhouette import INTER_FRAME_SHIFT_PX, SilhouetteOptions

    for folder in args.folders:
        rec = harness.load_recording(folder)
        bgs = harness.backgrounds(rec, args.background)
        if rec.lossless:
            base = SilhouetteOptions(edge_fraction=0.0)
        else:
            base = SilhouetteOptions(shift_px=0 if rec.intra_only else INTER_FRAME_SHIFT_PX)
        frames = np.unique(np.linspace(0, len(rec.frames) - 1, args.frames).round().astype(int))
        truth = {int(f): [lab > 0 for lab in render_labels(rec.body, rec.rig.cameras, pose_from_world(
            rec.body, rec.truth[f].T_array(rec.body)))] for f in frames}
        out = {"recording": os.path.basename(os.path.normpath(folder)), "background": args.background}
        for luma in (False, True):
            models = [ForegroundModel(b, replace(base, halo_luma=luma)) for b in bgs]
            ious, missed, extra, total = [], 0, 0, 0
            for f in frames:
                for m, view, t in zip(models, rec.frames[f], truth[int(f)]):
                    mask = m.mask(view)
                    ious.append(np.count_nonzero(mask & t) / max(1, np.count_nonzero(mask | t)))
                    missed += np.count_nonzero(t & ~mask)
                    extra += np.count_nonzero(mask & ~t)
                    total += np.count_nonzero(t)
            out["halo_luma" if luma else "before"] = {
                "iou": round(float(np.mean(ious)), 4), "iou_min": round(float(np.min(ious)), 4),
                "missed": round(missed / max(1, total), 4), "extra": round(extra / max(1, total), 4)}
        print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
