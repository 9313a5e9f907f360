"""Calibration accuracy against the simulator's truth: `mvtrack calibrate --floor` on simulated rigs.

    .venv/bin/python scripts/calib_check.py [--out DIR] [--keep]

For each case: the shipped sample, or `mvtrack simulate` (one frame of the subject, the calibration recording with the board
on the floor in frame 0), `mvtrack calibrate ... --floor --reference-frame 0` (the `photos` case from
folders of JPEG stills), then the calibrated cameras against the true ones: centre error (mm), rotation
error (deg), focal error (px), worst camera and mean over the rig. Prints a Markdown table (and writes
it to DIR/calib_check.md). The README's calibration numbers come from this script.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile

import cv2
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MVTRACK = [sys.executable, "-m", "mvtrack", "-q"]

#: name -> simulate arguments (all with one frame of the subject)
CASES = {
    "shipped sample (data_samples/: 4 cameras, quad 320x240, MJPG, chessboard)": None,
    "ChArUco board (4 cameras, quad 320x240, MJPG)": ["--codec", "mjpg", "--calibration", "charuco"],
    "5 cameras, separate 320x240, MJPG": ["--cameras", "5", "--layout", "separate", "--codec", "mjpg"],
    "6 cameras, lenses k1 -0.25 k2 0.08, separate 320x240": ["--cameras", "6", "--layout", "separate",
                                                            "--codec", "mjpg", "--dist", "-0.25,0.08"],
    "photos: 3 cameras 640x360, k1 -0.12, JPEG stills": ["--cameras", "3", "--layout", "separate",
                                                        "--size", "640x360", "--dist", "-0.12"],
}


def run(args: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(args, check=True, capture_output=True, text=True, cwd=ROOT, **kw)


def to_photos(videos: list[str], folder: str) -> list[str]:
    """Each calibration video -> a folder of JPEG stills (quality 95), one per frame."""
    out = []
    for v in videos:
        d = os.path.join(folder, os.path.splitext(os.path.basename(v))[0])
        os.makedirs(d, exist_ok=True)
        cap = cv2.VideoCapture(v)
        k = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            cv2.imwrite(os.path.join(d, f"IMG_{k}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            k += 1
        out.append(d)
    return out


def errors(true_rig: str, cal_rig: str) -> np.ndarray:
    """(C, 3) per camera: centre error mm, rotation error deg, fx error px."""
    from mvtrack.rig import load_rig

    a, b = load_rig(true_rig), load_rig(cal_rig)
    rows = []
    for ca, cb in zip(a.cameras, b.cameras):
        dR = ca.R_world_cam.T @ cb.R_world_cam
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        rows.append([1e3 * np.linalg.norm(cb.t_world_cam - ca.t_world_cam), ang, abs(cb.fx - ca.fx)])
    return np.array(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench", help="folder of calib_check.md [bench]")
    ap.add_argument("--keep", action="store_true", help="keep the simulated recordings (printed)")
    a = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="mvtrack-calib-")
    lines = ["| case | model | views per camera | centre mm (mean / worst) | rotation deg (mean / worst) "
             "| fx px (mean / worst) |", "|---|---|---|---|---|---|"]
    try:
        for k, (name, sim) in enumerate(CASES.items()):
            d = os.path.join(tmp, f"case{k}")
            if sim is None:
                shutil.copytree(os.path.join(ROOT, "data_samples"), d)
            else:
                run(MVTRACK + ["simulate", "-o", d, "--frames", "1", "--background-frames", "0"] + sim)
            videos = sorted(glob.glob(os.path.join(d, "calib*.avi")))
            if name.startswith("photos"):
                videos = to_photos(videos, os.path.join(d, "photos"))
            out = os.path.join(d, "calibrated.yaml")
            try:
                r = run(MVTRACK + ["calibrate", os.path.join(d, "rig_uncalibrated.yaml"), *videos, "--target",
                                   os.path.join(d, "target.yaml"), "--floor", "--reference-frame", "0",
                                   "--json", "-o", out])
            except subprocess.CalledProcessError as exc:
                lines.append(f"| {name} | failed: {exc.stderr.strip().splitlines()[-1]} | | | | |")
                continue
            rep = json.loads(r.stdout)
            e = errors(os.path.join(d, "rig.yaml"), out)
            views = "-".join(str(f) for f in (min(c["frames_used"] for c in rep["cameras"]),
                                              max(c["frames_used"] for c in rep["cameras"])))
            lines.append(f"| {name} | {rep.get('distortion', '')} | {views} | "
                         + " | ".join(f"{e[:, i].mean():.{p}f} / {e[:, i].max():.{p}f}"
                                      for i, p in ((0, 1), (1, 3), (2, 2))) + " |")
            print(lines[-1], file=sys.stderr, flush=True)
    finally:
        if a.keep:
            print(f"recordings kept in {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    table = "\n".join(lines)
    print(table)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "calib_check.md"), "w") as f:
        f.write("# Calibration against the simulator's truth (`scripts/calib_check.py`)\n\n" + table + "\n")


if __name__ == "__main__":
    main()
