"""Each key-frame re-fit of a harness run against the truth: was the re-fitted pose closer to it?

A measurement of the re-fit policy (``mvtrack.keyframes``), not part of the tracker: the tracker never
sees the truth; this script wraps :meth:`KeyFrames.check` and :meth:`KeyFrames._refit` of one run to
compute, for every re-fit, the mean joint error (mm) of the pose it started from and of the pose it
found, and reads the policy's own numbers (outcome, IoU before and after, reference, recovery bound,
largest move) from its debug log record.

    python scripts/refit_oracle.py run SCENARIO CODEC START BACKGROUND > events.jsonl
    python scripts/refit_oracle.py summary events*.jsonl

``run``: one harness recording (``mvtrack.harness`` scenario: punch60, kick60, spin120, kick120,
cartwheel60, walk30, pitch30; CODEC ffv1, h264, mjpg or mp4v; from frame START; BACKGROUND ``clip``
or ``median``), simulated into /tmp/mvtrack-drift if it is not there; one JSON line per re-fit, then
a line ``{"mean_mm": ...}`` of the run. ``summary``: the change of error (result - start) of the
pose the policy kept, grouped by frame rate (below / from 50 frames/s), outcome and IoU gain.
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import replace

import numpy as np

DATA = "/tmp/mvtrack-drift"


class _Capture(logging.Handler):
    """The arguments of the policy's ``frame %d: re-fit %s: IoU ...`` debug records."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.last = None

    def emit(self, record):
        if record.msg.startswith("frame %d: re-fit"):
            self.last = record.args


def run(scenario: str, codec: str, start: int, background: str) -> None:
    from mvtrack import harness, keyframes
    from mvtrack.evaluate import evaluate, frame_errors
    from mvtrack.tracker import TrackOptions
    from mvtrack.trackrun import track

    scenarios = list(harness.FAST) + [harness.LONG, harness.Scenario("pitch30", "pitch", 30.0)]
    sc = next(s for s in scenarios if s.name == scenario)
    if codec != "ffv1":
        sc = replace(sc, name=f"{sc.name}_{codec}", codec=codec)
    rec = harness.start_at(harness.load_recording(harness.ensure_recording(sc, DATA)), start)
    cap = _Capture()
    log = logging.getLogger("mvtrack.keyframes")
    log.addHandler(cap)
    log.setLevel(logging.DEBUG)
    log.propagate = False
    state = {}
    check, refit = keyframes.KeyFrames.check, keyframes.KeyFrames._refit

    def error(self, pose) -> float:
        truth = rec.truth[state["frame"] - rec.first_frame].T_array(rec.body)
        return round(frame_errors(rec.body, self.tracker.math.fk(pose), truth)[0], 2)

    def wrapped_check(self, frame, pose_ref, pose, res, lost):
        state.update(frame=frame, calls=[])
        cap.last = None
        not_ok_in = res.status != "ok" or lost
        e_in = error(self, pose)
        out_pose, out_res = check(self, frame, pose_ref, pose, res, lost)
        if state["calls"] and cap.last is not None:
            _, outcome, iou_before, iou_after, ref, accept, jump, not_local, move = cap.last
            print(json.dumps({"frame": frame, "fps": rec.rig.fps, "not_ok_in": bool(not_ok_in),
                              "outcome": outcome, "iou_before": iou_before, "iou_after": iou_after, "reference": ref,
                              "accept": accept, "jump": bool(jump), "local": not not_local, "largest_move_m": move,
                              "error_tracked_mm": e_in, "error_refits_mm": state["calls"],
                              "error_kept_mm": error(self, out_pose)}), flush=True)
        return out_pose, out_res

    def wrapped_refit(self, pose, masks, strong=False, search=False):
        new_pose, iou = refit(self, pose, masks, strong, search)
        state["calls"].append(error(self, new_pose))
        return new_pose, iou

    keyframes.KeyFrames.check, keyframes.KeyFrames._refit = wrapped_check, wrapped_refit
    options = replace(TrackOptions(), lossy_video=not rec.lossless, inter_frame_video=not rec.intra_only)
    sink = harness._ListSink()
    track(rec.rig, rec.body, rec.frames, rec.init_T, options, sink, backgrounds=harness.backgrounds(rec, background),
          first_frame=rec.first_frame, hole_reference=(rec.frames[0], rec.init_T))
    ev = evaluate(rec.body, sink.frames, rec.truth[: len(rec.frames)])
    print(json.dumps({"mean_mm": float(np.mean([f.joint_mean_mm for f in ev.frames]))}))


#: IoU-gain buckets of the re-fits the policy took (accepted, improved); kept and failed ones: one row.
GAIN_EDGES = (0.0, 0.01, 0.02, 0.04, 1.0)


def summary(paths) -> None:
    """The table of docs/robustness.md, Session 17: re-fits of frames that were ok, by frame rate,
    outcome and IoU gain; the error change is that of the pose the policy kept when it took the re-fit,
    else of the pose the (first) re-fit found."""
    events = []
    for p in paths:
        with open(p) as f:
            events += [e for e in map(json.loads, f) if "outcome" in e and not e["not_ok_in"]]
    print("| frames/s | outcome | IoU gain | re-fits | error change (mm, mean) | median | closer to the truth |")
    print("|---|---|---|---|---|---|---|")
    for hi in (True, False):
        for outcome in ("accepted", "improved", "kept", "failed"):
            sel = [e for e in events if (e["fps"] >= 50) == hi and e["outcome"] == outcome]
            took = outcome in ("accepted", "improved")
            groups = [(f"{lo:g}-{up:g}", [e for e in sel if lo <= e["iou_after"] - e["iou_before"] + 1e-9 < up])
                      for lo, up in zip(GAIN_EDGES[:-1], GAIN_EDGES[1:])] if took else [("any", sel)]
            for label, part in groups:
                if not part:
                    continue
                d = np.array([(e["error_kept_mm"] if took else e["error_refits_mm"][0]) - e["error_tracked_mm"]
                              for e in part])
                print(f"| {'60-120' if hi else '30'} | {outcome} | {label} | {len(d)} | {d.mean():+.1f} | "
                      f"{np.median(d):+.1f} | {(d < 0).mean():.0%} |")


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    if len(sys.argv) == 6 and sys.argv[1] == "run":
        run(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])
    elif len(sys.argv) >= 3 and sys.argv[1] == "summary":
        summary(sys.argv[2:])
    else:
        sys.exit(__doc__)
