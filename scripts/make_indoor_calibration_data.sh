#!/usr/bin/env bash
# Indoor pairs to calibrate the indoor model's decision on (issue 29): scenes of the training
# styles (modern, classic, compact) that no model trained on (scene numbers from START, new
# worlds), every scene a validation scene, ScanNet-style positives and negatives (a frame of one
# scene against the map of another). The held-out style loft stays out: it is the test.
#
#   nice -n 15 bash scripts/make_indoor_calibration_data.sh > data/make_indoor_calibration.log 2>&1 &
#
# Writes ${DATA:-data}/indoor-calib/{scenes,splits.json} and
# ${DATA:-data}/indoor-calib-pairs/{val,val-negatives}/pairs.jsonl. Knobs: SCENES (per style),
# START, FRAMES, QUERY_EVERY, NEGATIVES, PAIRS (the pairs folder). Resumable like scripts/make_indoor_data.sh.
set -euo pipefail
cd "$(dirname "$0")/.."

DATA=${DATA:-data}
ROOT=$DATA/indoor-calib
PAIRS=${PAIRS:-$DATA/indoor-calib-pairs}
SCENES=${SCENES:-2}
START=${START:-20}
FRAMES=${FRAMES:-120}
QUERY_EVERY=${QUERY_EVERY:-10}
NEGATIVES=${NEGATIVES:-60}
BIN=${BIN:-.venv/bin}

stamp() { echo "[$(date -u +%H:%M:%S)] $*"; }
start=$(date +%s)
for style in modern classic compact; do
    t=$(date +%s)
    "$BIN/uppnet-data" indoor scenes --out "$ROOT" --style "$style" --scenes "$SCENES" --start "$START" \
        --frames "$FRAMES" --seed 0
    stamp "scenes $style ($SCENES from $START): $(( $(date +%s) - t )) s"
done
"$BIN/uppnet-data" indoor split --root "$ROOT" --ratio 0 1 0
if [ ! -s "$PAIRS/val/pairs.jsonl" ]; then
    t=$(date +%s)
    "$BIN/uppnet-data" indoor scannet-pairs --root "$ROOT" --out "$PAIRS" --split val \
        --query-every "$QUERY_EVERY" --negatives "$NEGATIVES"
    stamp "scannet-pairs val: $(( $(date +%s) - t )) s"
fi
for index in val val-negatives; do
    ("$BIN/uppnet-data" check "$PAIRS/$index/pairs.jsonl" 2>/dev/null || true) | head -n 3
    echo "$PAIRS/$index/pairs.jsonl: $(wc -l < "$PAIRS/$index/pairs.jsonl") pairs"
done
stamp "all done after $(( $(date +%s) - start )) s"
