"""Masks of a first-frame background (no clip) with and without its shadows lifted, against the truth.

    .venv/bin/python scripts/shadow_masks.py FOLDER [FOLDER ...] [--every 10] [--png OUT.png --camera 3 --frame 60]

FOLDER is a recording of ``mvtrack simulate`` or the harness (``rig.yaml``, the video, ``body.yaml``,
``truth.jsonl``), e.g. ``mvtrack simulate -o F --motion punch --fps 60 --calibration none --shadow 0.43``.
Where the video's temporal median holds the subject the tracker takes the first frame as the
background (:meth:`mvtrack.keyframes.KeyFrames.find_holes`), and that frame holds the subject's cast
shadow; :func:`mvtrack.keyframes.lit_first_frame` gives those pixels the median's colour. For each
folder one JSON line: the mean IoU of the masks of every ``--every``-th frame against the body rendered
at the true pose, both outside the first frame's hole (as the tracker uses them), with the plain first
frame and with the lifted one, and the pixels lifted per view. ``--png``: one view's first frame (lifted
pixels red), the mask of ``--frame`` with each background, the true outline drawn in green.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--every", type=int, default=10, help="every N-th frame is measured")
    ap.add_argument("--png", help="picture of the first folder's --camera at --frame")
    ap.add_argument("--camera", type=int, default=3, help="camera number (1-based) of the picture")
    ap.add_argument("--frame", type=int, default=60, help="frame of the picture")
    args = ap.parse_args()
    import cv2

    from mvtrack import harness, keyframes
    from mvtrack.foreground import ForegroundModel
    from mvtrack.render import Renderer
    from mvtrack.silhouette import Background, SilhouetteOptions

    for fi, folder in enumerate(args.folders):
        rec = harness.load_recording(folder)
        median = harness.backgrounds(rec, "median")
        renderer = Renderer(rec.body, rec.rig.cameras, backend="numba")
        truth = {t: [lab > 0 for lab, _ in renderer.render_all(rec.truth[t].T_array(rec.body))]
                 for t in [0, *range(args.every, len(rec.frames), args.every), args.frame]
                 if t < len(rec.frames)}
        opts = SilhouetteOptions()
        iou = {"plain": [], "lifted": []}
        lifted_px, picture = [], None
        for vi in range(len(rec.rig.cameras)):
            fg = ForegroundModel(median[vi], opts)
            hole = keyframes.first_frame_hole(truth[0][vi])
            first = np.ascontiguousarray(rec.frames[0][vi], np.float32)
            lifted, n = keyframes.lit_first_frame(first, fg, hole)
            lifted_px.append(n)
            models = {"plain": ForegroundModel(Background(first), opts),
                      "lifted": ForegroundModel(Background(lifted), opts)}
            for t in range(args.every, len(rec.frames), args.every):
                tr = truth[t][vi] & ~hole
                for k, m in models.items():
                    mask = m.mask(rec.frames[t][vi]) & ~hole
                    union = np.count_nonzero(mask | tr)
                    if union:
                        iou[k].append(np.count_nonzero(mask & tr) / union)
            if args.png and fi == 0 and vi == args.camera - 1 and args.frame < len(rec.frames):
                picture = _picture(rec.frames[0][vi], first, lifted, rec.frames[args.frame][vi],
                                   [models[k].mask(rec.frames[args.frame][vi]) for k in ("plain", "lifted")],
                                   truth[args.frame][vi], hole)
        print(json.dumps({"recording": os.path.basename(os.path.normpath(folder)),
                          "iou_plain": round(float(np.mean(iou["plain"])), 3),
                          "iou_lifted": round(float(np.mean(iou["lifted"])), 3),
                          "lifted_px_per_view": lifted_px}), flush=True)
        if picture is not None:
            cv2.imwrite(args.png, picture, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return 0


def _picture(view0, first, lifted, view, masks, truth, hole):
    """(H, 4 W, 3) uint8: the first frame with its lifted pixels red, the frame, its two masks."""
    import cv2

    a = view0.copy()
    a[np.any(lifted != first, axis=2)] = (0, 0, 255)
    tiles = [a, view.copy()]
    for m in masks:
        t = np.zeros_like(view)
        t[m & ~hole] = 255
        t[hole] = (80, 80, 80)
        tiles.append(t)
    outline = cv2.morphologyEx(truth.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    for t in tiles[1:]:
        t[outline] = (0, 200, 0)
    labels = ("first frame (lifted red)", "the frame", "mask: first frame", "mask: shadows lifted")
    for t, s in zip(tiles, labels):
        cv2.putText(t, s, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return np.hstack(tiles)


if __name__ == "__main__":
    raise SystemExit(main())
