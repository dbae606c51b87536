#!/usr/bin/env bash
# Training / validation / test data for the retraining on several world styles and LiDARs.
#
#   nice -n 10 bash scripts/make_generalisation_data.sh > data/make.log 2>&1 &
#
# Everything goes under ${DATA:-data}/generalisation:
#   sim/<sensor>/                 KITTI-layout roots, one per sensor (hdl64, vlp32, vlp16, vls128)
#   upp/<query>[-on-<map>]/<split>/pairs.jsonl   KITTI-UPP (range 300, hop 10) per sensor combination
#   index/train/pairs.jsonl       all training pairs (urban, suburban, rural, square; 4 sensors)
#   index/val/pairs.jsonl         validation pairs (suburban VLS-128, urban VLP-16 on HDL-64E maps)
#   index/test-industrial/pairs.jsonl            the held-out industrial style (never in training)
#   index/val-negatives/pairs.jsonl, index/test-industrial-negatives/pairs.jsonl   negative pairs
#
# TRAIN_SUBSET=1 builds index/train-subset/pairs.jsonl: four of the training sequences (u0 s0 q1
# on HDL-64E, r0 on VLP-32), same-sensor pairs (the short-range fine-tune's data, issue 30).
# TEST_ONLY=1 builds only the held-out industrial test pairs and negatives (a benchmark machine).
# VAL_ONLY=1 builds only the validation pairs and negatives (the calibration's data, e.g. on a
# machine that has the held-out test data but not the validation split); the same sequences,
# seeds and settings, so the same pairs.
#
# Every sequence has its own world (seed 0 + its name) and drive, FRAMES frames, realism "kitti"
# (ego shadow, usable range, far dropout). "q-on-m" pairs take the queries from sensor q and the
# maps from the same sequence simulated with sensor m (same world and drive, checked). Two lanes
# run in parallel (2 cores). Every step is resumable: re-running the script only does what is left.
set -euo pipefail
cd "$(dirname "$0")/.."

DATA=${DATA:-data}
OUT=$DATA/generalisation
FRAMES=${FRAMES:-600}
BLOCKS=${BLOCKS:-"4 4"}
VAL_NEGATIVES=${VAL_NEGATIVES:-120}
TEST_NEGATIVES=${TEST_NEGATIVES:-100}
SIM=$OUT/sim
UPP=$OUT/upp
INDEX=$OUT/index
mkdir -p "$OUT"

stamp() { echo "[$(date +%H:%M:%S)] $*"; }

# synth SENSOR STYLE SEQUENCE...
synth() {
    local sensor=$1 style=$2
    shift 2
    stamp "synth $sensor $style $*"
    # shellcheck disable=SC2086
    uppnet-data synth --root "$SIM/$sensor" --sequences "$@" --frames "$FRAMES" --sensor "$sensor" \
        --style "$style" --blocks $BLOCKS --realism kitti --seed 0
}

# upp SPLIT QUERY_SENSOR MAP_SENSOR SEQUENCE...   (MAP_SENSOR = QUERY_SENSOR: same-sensor maps)
upp() {
    local split=$1 query=$2 map=$3
    shift 3
    local name=$query extra=()
    if [ "$map" != "$query" ]; then
        name=$query-on-$map
        extra=(--map-root "$SIM/$map")
    fi
    stamp "kitti-upp $split $name $*"
    uppnet-data kitti-upp --root "$SIM/$query" "${extra[@]}" --range 300 --hop 10 --split "$split" \
        --sequences "$@" --out "$UPP/$name"
}

# Sequences (style, query sensor / map sensor):
#   train  u0 urban hdl64         u1 urban vlp32/hdl64      s0 suburban hdl64    s1 suburban vlp16/hdl64
#          r0 rural vlp32         r1 rural vls128/vlp32     q0 square vlp16/vlp32 q1 square hdl64
#   val    v0 suburban vls128     v1 urban vlp16/hdl64
#   test   i0 industrial hdl64    i1 industrial vlp32/hdl64 i2 industrial vlp16
lane_a() {
    synth hdl64 urban u0 u1 v1
    synth hdl64 suburban s0 s1
    synth hdl64 square q1
    synth hdl64 industrial i0 i1
    upp train hdl64 hdl64 u0 s0 q1
    upp test hdl64 hdl64 i0
}
lane_b() {
    synth vls128 suburban v0
    synth vlp32 rural r0 r1
    synth vlp32 square q0
    synth vls128 rural r1
    synth vlp16 square q0
    synth vlp32 urban u1
    synth vlp16 suburban s1
    synth vlp16 urban v1
    synth vlp32 industrial i1
    synth vlp16 industrial i2
    upp train vlp32 vlp32 r0
    upp train vls128 vlp32 r1
    upp train vlp16 vlp32 q0
    upp val vls128 vls128 v0
    upp test vlp16 vlp16 i2
}

# the held-out industrial pairs and their negatives
test_index() {
    uppnet-data merge --out "$INDEX/test-industrial/pairs.jsonl" \
        "$UPP/hdl64/test/pairs.jsonl" "$UPP/vlp32-on-hdl64/test/pairs.jsonl" "$UPP/vlp16/test/pairs.jsonl"
    uppnet-data negatives --index "$INDEX/test-industrial/pairs.jsonl" --count "$TEST_NEGATIVES" --seed 1 \
        --out "$INDEX/test-industrial-negatives"
}

val_index() {
    uppnet-data merge --out "$INDEX/val/pairs.jsonl" \
        "$UPP/vls128/val/pairs.jsonl" "$UPP/vlp16-on-hdl64/val/pairs.jsonl"
}

if [ "${TRAIN_SUBSET:-0}" = 1 ]; then
    # four of the eight training sequences (urban, suburban, square on HDL-64E; rural on VLP-32),
    # same-sensor pairs only: a fine-tune's data in about a quarter of the full build's time
    synth hdl64 urban u0 &
    pid_t=$!
    synth hdl64 suburban s0
    wait $pid_t
    synth hdl64 square q1 &
    pid_t=$!
    synth vlp32 rural r0
    wait $pid_t
    upp train hdl64 hdl64 u0 s0 q1 &
    pid_t=$!
    upp train vlp32 vlp32 r0
    wait $pid_t
    uppnet-data merge --out "$INDEX/train-subset/pairs.jsonl" \
        "$UPP/hdl64/train/pairs.jsonl" "$UPP/vlp32/train/pairs.jsonl"
    stamp "training subset done"
    exit 0
fi

if [ "${VAL_ONLY:-0}" = 1 ]; then
    synth vls128 suburban v0 &
    pid_v=$!
    synth hdl64 urban v1
    synth vlp16 urban v1
    wait $pid_v
    upp val vls128 vls128 v0 &
    pid_v=$!
    upp val vlp16 hdl64 v1
    wait $pid_v
    val_index
    uppnet-data negatives --index "$INDEX/val/pairs.jsonl" --count "$VAL_NEGATIVES" --out "$INDEX/val-negatives"
    stamp "validation split done"
    exit 0
fi

if [ "${TEST_ONLY:-0}" = 1 ]; then
    # the test parts of the two lanes side by side, then the pairs that need both roots
    (synth hdl64 industrial i0 i1 && upp test hdl64 hdl64 i0) > "$OUT/test_lane_a.log" 2>&1 &
    pid_t=$!
    synth vlp32 industrial i1
    synth vlp16 industrial i2
    upp test vlp16 vlp16 i2
    wait $pid_t || { stamp "the HDL-64E test lane failed (see $OUT/test_lane_a.log)"; exit 1; }
    upp test vlp32 hdl64 i1
    test_index
    stamp "held-out industrial test split done"
    exit 0
fi

start=$(date +%s)
stamp "start: $OUT, $FRAMES frames per sequence, blocks $BLOCKS"
lane_a > "$OUT/lane_a.log" 2>&1 &
pid_a=$!
lane_b > "$OUT/lane_b.log" 2>&1 &
pid_b=$!
status=0
wait $pid_a || status=1
wait $pid_b || status=1
tail -n 3 "$OUT/lane_a.log" "$OUT/lane_b.log"
if [ $status -ne 0 ]; then
    stamp "a lane failed (see $OUT/lane_a.log, $OUT/lane_b.log)"
    exit 1
fi
# these need the roots of both lanes
upp train vlp32 hdl64 u1 &
pid_c=$!
upp train vlp16 hdl64 s1
wait $pid_c
upp val vlp16 hdl64 v1 &
pid_c=$!
upp test vlp32 hdl64 i1
wait $pid_c
stamp "simulation and KITTI-UPP done after $(( $(date +%s) - start )) s"

uppnet-data merge --out "$INDEX/train/pairs.jsonl" \
    "$UPP/hdl64/train/pairs.jsonl" "$UPP/vlp32-on-hdl64/train/pairs.jsonl" "$UPP/vlp16-on-hdl64/train/pairs.jsonl" \
    "$UPP/vlp32/train/pairs.jsonl" "$UPP/vls128-on-vlp32/train/pairs.jsonl" "$UPP/vlp16-on-vlp32/train/pairs.jsonl"
val_index
uppnet-data negatives --index "$INDEX/val/pairs.jsonl" --count "$VAL_NEGATIVES" --out "$INDEX/val-negatives" &
pid_n=$!
test_index
wait $pid_n
stamp "negatives done after $(( $(date +%s) - start )) s"

for index in train val test-industrial val-negatives test-industrial-negatives; do
    # the summary and the first failures only; a failing pair does not stop the script
    (uppnet-data check "$INDEX/$index/pairs.jsonl" 2>/dev/null || true) | head -n 6
done

python - "$INDEX" <<'EOF'
import collections, sys
from pathlib import Path
from uppnet.data.pairs import load_pairs
for name in ("train", "val", "test-industrial", "val-negatives", "test-industrial-negatives"):
    records = load_pairs(Path(sys.argv[1]) / name / "pairs.jsonl")
    kinds = collections.Counter(r.extra.get("kind", "positive") for r in records)
    print(f"{name}: {len(records)} pairs {dict(kinds)}, sequences {sorted({r.sequence for r in records})}")
EOF
stamp "all done after $(( $(date +%s) - start )) s"
