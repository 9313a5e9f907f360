#!/usr/bin/env bash
# The whole pipeline on simulated rigs, nothing from the truth but the recording itself:
# simulate -> calibrate --floor --reference-frame 0 -> fit-init from guess.yaml -> track -> evaluate.
#   scripts/pipeline_sweep.sh [OUTDIR]        (default /tmp/mvtrack-sweep; two rigs at a time)
# One line per rig on stdout: fit-init and track mean joint error (mm), worst frame, statuses.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/tmp/mvtrack-sweep}
M="$PWD/.venv/bin/mvtrack"
mkdir -p "$OUT"
one() {
  local N=$1; shift
  local O="$OUT/$N"; rm -rf "$O"; mkdir -p "$O"
  "$M" -q simulate -o "$O/sim" "$@" > "$O/sim.txt" 2> "$O/sim.err" || { echo "$N: simulate failed: $(tail -1 "$O/sim.err")"; return; }
  local S="$O/sim" V C BG=()
  if [ -f "$S/video.avi" ]; then V=("$S/video.avi"); C=("$S/calib.avi"); BG=(--background "$S/background.avi")
  else V=("$S"/video_cam*.avi); C=("$S"/calib_cam*.avi); for b in "$S"/background_cam*.avi; do BG+=(--background "$b"); done; fi
  "$M" -q calibrate "$S/rig_uncalibrated.yaml" "${C[@]}" --target "$S/target.yaml" --floor --reference-frame 0 \
      -o "$O/rig.yaml" > "$O/cal.txt" 2> "$O/cal.err" || { echo "$N: calibrate failed: $(tail -1 "$O/cal.err")"; return; }
  "$M" -q fit-init "$O/rig.yaml" "${V[@]}" --body "$S/body.yaml" --guess "$S/guess.yaml" "${BG[@]}" \
      -o "$O/init.jsonl" > "$O/fit.txt" 2> "$O/fit.err" || { echo "$N: fit-init failed: $(tail -1 "$O/fit.err")"; return; }
  "$M" -q track "$O/rig.yaml" "${V[@]}" --body "$S/body.yaml" --init "$O/init.jsonl" "${BG[@]}" \
      -o "$O/poses.jsonl" 2> "$O/track.err" || { echo "$N: track failed: $(tail -1 "$O/track.err")"; return; }
  head -1 "$S/truth.jsonl" > "$O/truth0.jsonl"
  local I T
  I=$("$M" evaluate "$O/init.jsonl" "$O/truth0.jsonl" --body "$S/body.yaml" | sed -n 2p | awk '{print $5}')
  T=$("$M" evaluate "$O/poses.jsonl" "$S/truth.jsonl" --body "$S/body.yaml" | sed -n '2p;5p' | tr -s ' ' | tr '\n' ' ')
  echo "$N: fit-init $I mm | track $T"
}
export -f one; export OUT M
cat <<'JOBS' | xargs -P2 -L1 bash -c 'one "$@"' _
walk_3cam_640x360_mp4v --motion walk --frames 60 --cameras 3 --size 640x360 --layout separate --codec mp4v --fps 25
kick_6cam_distorted --motion kick --frames 60 --cameras 6 --layout separate --codec mjpg --dist -0.25,0.08
armlift_2cam --motion arm_lift --frames 60 --cameras 2 --layout separate
punch_small_body_fov90 --motion punch --frames 60 --body configs/body_small.yaml --fov 90 --radius 2.5 --codec mjpg
pitch_large_body_charuco --motion pitch --frames 60 --body configs/body_large.yaml --calibration charuco --codec mjpg
cartwheel_plain_parts_mp4v --motion cartwheel --frames 60 --background plain --textures parts --codec mp4v --seed 3
spin_8cam_far --motion spin --frames 60 --cameras 8 --layout separate --radius 7 --fov 40 --height 3
walk_5cam_25fps --motion walk --frames 50 --cameras 5 --layout separate --fps 25 --speed 1.5 --codec mjpg
kick_quad640_blur_mp4v --motion kick --frames 60 --size 640x480 --codec mp4v --blur 3
punch_small_body_fov70 --motion punch --frames 60 --radius 3 --fov 70 --height 2.0 --codec mjpg --body configs/body_small.yaml
JOBS
