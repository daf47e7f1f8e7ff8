#!/usr/bin/env bash
# The numbers and figure of docs/sequences.md: train on 3 generated sequences, smooth 3 others.
#   experiments/sequences.sh [WORKDIR]       (default /tmp/jlaw-sequences; ~1 h on 2 busy cores)
# Scenes use the default --layout shared-room (one room, a camera path per scene); add --layout per-room for the earlier stand-in.
set -euo pipefail
W=${1:-/tmp/jlaw-sequences}
mkdir -p "$W"
S=$W/scenes
jlaw scenes generate -o "$S" --frames 600 --size 64 --scenes 6 --seed 0 --quiet
TRAIN=("$S/scene_00" "$S/scene_01" "$S/scene_02")
TEST=("$S/scene_03" "$S/scene_04" "$S/scene_05")
[ -f "$W/ckpt/config.json" ] || jlaw train tum "${TRAIN[@]}" -o "$W/ckpt" --quiet
for solver in alternating joint pose-graph; do
  jlaw smooth "${TEST[@]}" --checkpoint "$W/ckpt" -o "$W/$solver" --solver "$solver" --resume
done
mkdir -p "$W/online" "$W/online-pg"
jlaw smooth "${TEST[0]}" --checkpoint "$W/ckpt" -o "$W/online/scene_03.h5" --trajectory "$W/online/scene_03.txt" \
  --online --solver joint --resume
jlaw smooth "${TEST[0]}" --checkpoint "$W/ckpt" -o "$W/online-pg/scene_03.h5" \
  --trajectory "$W/online-pg/scene_03.txt" --online --solver pose-graph --resume
for s in "${TEST[@]}"; do
  n=$(basename "$s")
  jlaw eval "$s" "$W/alternating/$n.txt" "$W/joint/$n.txt" "$W/pose-graph/$n.txt" --odometry --json "$W/eval_$n.json"
done
python experiments/sequences_doc.py "$W" docs
