#!/usr/bin/env bash
# The main job on the shipped sample (data_samples/): calibrate the rig from the
# calibration recording, fit the model to the first frame from a rough guess,
# track the whole recording, then evaluate against the simulator's truth and
# make the pictures people look at. Outputs go to demo_out/.
set -euo pipefail
cd "$(dirname "$0")/.."
MV=".venv/bin/mvtrack"
S=data_samples
O=demo_out
mkdir -p "$O"

echo "== 1. calibrate the four cameras from the chessboard recording" >&2
$MV calibrate "$S/rig_uncalibrated.yaml" "$S/calib.avi" --target "$S/target.yaml" \
    --floor --reference-frame 0 -o "$O/rig.yaml" --overlays "$O/calib_overlays"

echo "== 2. fit the body to frame 0 from a rough guess (standing, position and heading only)" >&2
$MV fit-init "$O/rig.yaml" "$S/video.avi" --body configs/body_default.yaml \
    --guess "$S/guess.yaml" --background "$S/background.avi" -o "$O/init.jsonl" --overlays "$O/fit_overlays"

echo "== 3. track every frame" >&2
$MV track "$O/rig.yaml" "$S/video.avi" --body configs/body_default.yaml \
    --init "$O/init.jsonl" --background "$S/background.avi" -o "$O/poses.jsonl"

echo "== 4. evaluate against the simulator's ground truth" >&2
$MV evaluate "$O/poses.jsonl" "$S/truth.jsonl" --body configs/body_default.yaml \
    --plot "$O/error.png" | tee "$O/evaluate.txt"

echo "== 5. outputs: BVH, TRC, overlay video and frames, joint-angle plot" >&2
$MV export bvh "$O/poses.jsonl" --body configs/body_default.yaml --rig "$O/rig.yaml" -o "$O/poses.bvh"
$MV export trc "$O/poses.jsonl" --body configs/body_default.yaml --rig "$O/rig.yaml" -o "$O/markers.trc"
$MV overlay "$O/rig.yaml" "$S/video.avi" "$O/poses.jsonl" --body configs/body_default.yaml \
    -o "$O/overlay.mp4" --every 15 --png-dir "$O/overlay_frames"
$MV plot "$O/poses.jsonl" --truth "$S/truth.jsonl" --body configs/body_default.yaml -o "$O/angles.png"
echo "demo finished: results in $O/" >&2
