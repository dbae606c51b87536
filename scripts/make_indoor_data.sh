#!/usr/bin/env bash
# A small indoor data set for the first indoor model (issue 29): three styles for training and
# validation (modern, classic, compact), the held-out style loft for test only.
#
#   nice -n 15 bash scripts/make_indoor_data.sh > data/make_indoor.log 2>&1 &
#
# Everything goes under ${DATA:-data}:
#   indoor/scenes/STYLE_LAYOUT_NNN/        ScanNet-layout scenes (depth, pose, intrinsic, mesh.ply)
#   indoor/splits.json                     train / val by scene (12 : 2), every loft scene test
#   indoor-scannet/<split>/pairs.jsonl     ScanNet-style pairs: one depth frame vs the scene's fused map
#   indoor-scannet/<split>-negatives/      a frame of one scene vs the map of another (val, test;
#                                          only for a split of two scenes or more)
#   indoor-3dmatch/test/{3dmatch,3dlomatch}/pairs.jsonl   fragment pairs of the held-out style
#   indoor-fragtest/, indoor-3dmatch-long/test/...         the same loft scenes walked longer:
#                                          the fragment test set of >= 100 pairs a row
#
# One process at a time (the machine has 2 shared cores). Scenes are resumable (a scene already
# written with the same settings is kept); re-running from scratch: rm -rf data/indoor*.
# Knobs: SCENES (per training style), TEST_SCENES (loft), FRAMES (per scene), QUERY_EVERY_TRAIN,
# QUERY_EVERY_VAL, QUERY_EVERY_TEST (a query every N frames), FRAGMENTS=0 to skip fragments,
# EXTRA_SCENES / EXTRA_START (more training scenes, below).
# The defaults give 132 train, 6 val and 117 test pairs (8 loft scenes, a query every 8 frames:
# session 15 grew the test set from 3 scenes to these; the first 3 loft scenes are unchanged).
set -euo pipefail
cd "$(dirname "$0")/.."

DATA=${DATA:-data}
ROOT=$DATA/indoor
PAIRS=$DATA/indoor-scannet
FRAGS=$DATA/indoor-3dmatch
SCENES=${SCENES:-4}
TEST_SCENES=${TEST_SCENES:-8}
FRAMES=${FRAMES:-120}
QUERY_EVERY_TRAIN=${QUERY_EVERY_TRAIN:-10}
QUERY_EVERY_VAL=${QUERY_EVERY_VAL:-20}
QUERY_EVERY_TEST=${QUERY_EVERY_TEST:-8}
FRAGMENTS=${FRAGMENTS:-1}
BIN=${BIN:-.venv/bin}
mkdir -p "$ROOT"

stamp() { echo "[$(date -u +%H:%M:%S)] $*"; }
start=$(date +%s)
stamp "start: $ROOT, $SCENES scenes per training style, $TEST_SCENES loft, $FRAMES frames per scene"

# the held-out style last, so that training data is complete first
for style in modern classic compact loft; do
    count=$SCENES
    [ "$style" = loft ] && count=$TEST_SCENES
    t=$(date +%s)
    "$BIN/uppnet-data" indoor scenes --out "$ROOT" --style "$style" --scenes "$count" --frames "$FRAMES" --seed 0
    stamp "scenes $style ($count): $(( $(date +%s) - t )) s"
done

"$BIN/uppnet-data" indoor split --root "$ROOT" --holdout-style loft
cat "$ROOT/splits.json"; echo

# pairs SPLIT QUERY_EVERY: ScanNet-style pairs of a split (kept when already written), with
# NEGATIVES negatives (a frame of another scene) when the split has at least two scenes
pairs() {
    local split=$1 every=$2 negatives=$3 extra=()
    if [ -s "$PAIRS/$split/pairs.jsonl" ]; then
        stamp "scannet-pairs $split: kept"
        return
    fi
    local scenes
    scenes=$("$BIN/python" -c "import json, sys; print(len(json.load(open(sys.argv[1]))[sys.argv[2]]))" "$ROOT/splits.json" "$split")
    if [ "$negatives" -gt 0 ] && [ "$scenes" -ge 2 ]; then extra=(--negatives "$negatives"); fi
    local t
    t=$(date +%s)
    "$BIN/uppnet-data" indoor scannet-pairs --root "$ROOT" --out "$PAIRS" --split "$split" --query-every "$every" "${extra[@]}"
    stamp "scannet-pairs $split ($scenes scenes): $(( $(date +%s) - t )) s"
}
pairs train "$QUERY_EVERY_TRAIN" 0
pairs val "$QUERY_EVERY_VAL" 20
pairs test "$QUERY_EVERY_TEST" 20

for index in train val test val-negatives test-negatives; do
    [ -s "$PAIRS/$index/pairs.jsonl" ] || continue
    # the summary and the first failures only; a failing pair does not stop the script
    ("$BIN/uppnet-data" check "$PAIRS/$index/pairs.jsonl" 2>/dev/null || true) | head -n 6
done

# More training scenes (session 22): EXTRA_SCENES per training style in a second root, numbered
# from EXTRA_START (after the first root's scenes; the calibration scenes are 20-21), every one a
# training scene; their pairs and the first root's training pairs merged into
# indoor-scannet/train-all/pairs.jsonl. EXTRA_SCENES=8 doubles the training set again (24 scenes,
# about 12 minutes of ray casting and 3 of pairs). EXTRA_SCENES=0 (the default) skips it.
EXTRA_SCENES=${EXTRA_SCENES:-0}
EXTRA_START=${EXTRA_START:-8}
if [ "$EXTRA_SCENES" != 0 ]; then
    t=$(date +%s)
    for style in modern classic compact; do
        "$BIN/uppnet-data" indoor scenes --out "$DATA/indoor-extra" --style "$style" --scenes "$EXTRA_SCENES" \
            --start "$EXTRA_START" --frames "$FRAMES" --seed 0
    done
    [ -s "$DATA/indoor-scannet-extra/all/pairs.jsonl" ] || "$BIN/uppnet-data" indoor scannet-pairs \
        --root "$DATA/indoor-extra" --out "$DATA/indoor-scannet-extra" --split all --query-every "$QUERY_EVERY_TRAIN"
    "$BIN/uppnet-data" merge --out "$PAIRS/train-all/pairs.jsonl" "$PAIRS/train/pairs.jsonl" \
        "$DATA/indoor-scannet-extra/all/pairs.jsonl"
    stamp "extra training scenes ($EXTRA_SCENES per style from $EXTRA_START): $(( $(date +%s) - t )) s"
fi

if [ "$FRAGMENTS" != 0 ]; then
    t=$(date +%s)
    "$BIN/uppnet-data" indoor fragments --root "$ROOT" --out "$FRAGS" --split test --frames-per-fragment 25
    stamp "fragments test: $(( $(date +%s) - t )) s"
fi

# The fragment test set of the paper's size: the same 8 loft scenes walked for LONG_FRAMES frames
# (16 fragments each instead of 4-5), 210 3DMatch-style and 143 3DLoMatch-style pairs (session
# 20: 41 min of ray casting and 14 min of fragments beside other work). LONG_FRAMES=0 skips it.
LONG_FRAMES=${LONG_FRAMES:-400}
if [ "$FRAGMENTS" != 0 ] && [ "$LONG_FRAMES" != 0 ]; then
    t=$(date +%s)
    "$BIN/uppnet-data" indoor scenes --out "$DATA/indoor-fragtest" --style loft --scenes "$TEST_SCENES" \
        --frames "$LONG_FRAMES" --seed 0
    "$BIN/uppnet-data" indoor split --root "$DATA/indoor-fragtest" --holdout-style loft
    "$BIN/uppnet-data" indoor fragments --root "$DATA/indoor-fragtest" --out "$DATA/indoor-3dmatch-long" \
        --split test --frames-per-fragment 25
    stamp "long fragment test set: $(( $(date +%s) - t )) s"
fi

"$BIN/python" - "$PAIRS" "$FRAGS" "$DATA/indoor-3dmatch-long" <<'EOF'
import collections, sys
from pathlib import Path
from uppnet.data.pairs import load_pairs
for root, names in ((sys.argv[1], ("train", "train-all", "val", "test", "val-negatives", "test-negatives")),
                    (sys.argv[2], ("test/3dmatch", "test/3dlomatch")),
                    (sys.argv[3], ("test/3dmatch", "test/3dlomatch"))):
    for name in names:
        path = Path(root) / name / "pairs.jsonl"
        if not path.exists():
            continue
        records = load_pairs(path)
        kinds = collections.Counter(r.extra.get("kind", "positive") for r in records)
        print(f"{path}: {len(records)} pairs {dict(kinds)}, scenes {len({r.sequence for r in records})}")
EOF
du -sh "$ROOT" "$PAIRS" "$FRAGS" 2>/dev/null || true
stamp "all done after $(( $(date +%s) - start )) s"
