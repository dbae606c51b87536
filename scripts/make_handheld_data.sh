#!/usr/bin/env bash
# The handheld building world of issue 30 (short-range scans): six building floors, one per
# sequence, walked with a handheld 16-beam LiDAR (uppnet-data indoor handheld), and two kinds of
# pairs in KITTI-UPP's layout, each with negatives made of scans of another building:
#   OUT/local:    a map of 15 consecutive scans (every 10th frame of 15 s) against a scan between them;
#   OUT/building: the whole walk's map (every 10th frame) against one scan (cropped to 8 m by
#                 `uppnet-bench radius --radii 8`).
# The test buildings (00-05) are never trained on. TRAIN=1 makes the training buildings instead:
# 10-16 (three modern, two classic, two compact; no loft) as OUT/local/train (queries every 2 m)
# and 17 (modern) as OUT/local/val (configs/train_handheld.toml).
# Usage: [TRAIN=1] bash scripts/make_handheld_data.sh [OUT]
set -euo pipefail
OUT=${1:-data/handheld}
FRAMES=${FRAMES:-2000}
SPACING=${SPACING:-8}
if [ "${TRAIN:-0}" = 1 ]; then
  uppnet-data indoor handheld --root "$OUT/kitti" --sequences 10 11 12 17 --style modern --frames "$FRAMES" --threads 2
  uppnet-data indoor handheld --root "$OUT/kitti" --sequences 13 14 --style classic --frames "$FRAMES" --threads 2
  uppnet-data indoor handheld --root "$OUT/kitti" --sequences 15 16 --style compact --frames "$FRAMES" --threads 2
  uppnet-data kitti-upp --root "$OUT/kitti" --sequences 10 11 12 13 14 15 16 --split train --range 150 --hop 10 \
      --map-voxel 0.05 --min-query-distance 2 --out "$OUT/local"
  uppnet-data kitti-upp --root "$OUT/kitti" --sequences 17 --split val --range 150 --hop 10 \
      --map-voxel 0.05 --min-query-distance 4 --out "$OUT/local"
  # calibration (models/README-handheld-wip.md): the val building with every other pair of
  # building 16 (30) beside it, so that negatives are scans of another building; merged with the
  # outdoor validation pairs and negatives (scripts/make_generalisation_data.sh) when they exist
  grep '"sequence": "16"' "$OUT/local/train/pairs.jsonl" | awk 'NR%2==1' | head -30 > "$OUT/local/train/pairs-16.jsonl"
  uppnet-data merge --out "$OUT/local/val-calib/pairs.jsonl" "$OUT/local/val/pairs.jsonl" "$OUT/local/train/pairs-16.jsonl"
  uppnet-data negatives --index "$OUT/local/val-calib/pairs.jsonl" --out "$OUT/local/val-calib-negatives" --count 60 \
      --shares 1 0 0
  OUTDOOR=${OUTDOOR:-data/generalisation/index}
  if [ -f "$OUTDOOR/val/pairs.jsonl" ] && [ -f "$OUTDOOR/val-negatives/pairs.jsonl" ]; then
    uppnet-data merge --out "$OUT/calib/positives/pairs.jsonl" "$OUTDOOR/val/pairs.jsonl" "$OUT/local/val-calib/pairs.jsonl"
    uppnet-data merge --out "$OUT/calib/negatives/pairs.jsonl" "$OUTDOOR/val-negatives/pairs.jsonl" \
        "$OUT/local/val-calib-negatives/pairs.jsonl"
  fi
  exit 0
fi
uppnet-data indoor handheld --root "$OUT/kitti" --sequences 00 01 --style modern --frames "$FRAMES" --threads 2
uppnet-data indoor handheld --root "$OUT/kitti" --sequences 02 03 --style classic --frames "$FRAMES" --threads 2
uppnet-data indoor handheld --root "$OUT/kitti" --sequences 04 --style compact --frames "$FRAMES" --threads 2
uppnet-data indoor handheld --root "$OUT/kitti" --sequences 05 --style loft --frames "$FRAMES" --threads 2
for kind in local building; do
  range=150
  [ "$kind" = building ] && range="$FRAMES"
  uppnet-data kitti-upp --root "$OUT/kitti" --sequences 00 01 02 03 04 05 --split test --range "$range" --hop 10 \
      --map-voxel 0.05 --min-query-distance "$SPACING" --out "$OUT/$kind"
  uppnet-data negatives --index "$OUT/$kind/test/pairs.jsonl" --out "$OUT/$kind/test-negatives" --count 30 \
      --shares 1 0 0
  # every other pair (the README's bench rows)
  awk 'NR%2==1' "$OUT/$kind/test/pairs.jsonl" > "$OUT/$kind/test/pairs-half.jsonl"
  awk 'NR%2==1' "$OUT/$kind/test-negatives/pairs.jsonl" > "$OUT/$kind/test-negatives/pairs-half.jsonl"
done
