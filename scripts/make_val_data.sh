#!/usr/bin/env bash
# The validation pairs and negatives of scripts/make_generalisation_data.sh alone (the
# calibration's data: uppnet-train calibrate --positives .../val --negatives .../val-negatives),
# for a machine that has the held-out test data but not the validation split.
#
#   nice -n 10 bash scripts/make_val_data.sh > data/make_val.log 2>&1 &
#
# Same sequences, seeds, sensors and settings as the full script (v0 suburban VLS-128; v1 urban
# VLP-16 on HDL-64E maps), so the pairs are the same ones. Resumable like it.
set -euo pipefail
cd "$(dirname "$0")/.."

DATA=${DATA:-data}
OUT=$DATA/generalisation
FRAMES=${FRAMES:-600}
BLOCKS=${BLOCKS:-"4 4"}
VAL_NEGATIVES=${VAL_NEGATIVES:-120}
SIM=$OUT/sim
UPP=$OUT/upp
INDEX=$OUT/index
stamp() { echo "[$(date +%H:%M:%S)] $*"; }

synth() {   # synth SENSOR STYLE SEQUENCE
    stamp "synth $*"
    # shellcheck disable=SC2086
    uppnet-data synth --root "$SIM/$1" --sequences "$3" --frames "$FRAMES" --sensor "$1" \
        --style "$2" --blocks $BLOCKS --realism kitti --seed 0
}

synth vls128 suburban v0 &
pid=$!
synth hdl64 urban v1
synth vlp16 urban v1
wait $pid
stamp "kitti-upp val"
uppnet-data kitti-upp --root "$SIM/vls128" --range 300 --hop 10 --split val --sequences v0 \
    --out "$UPP/vls128" &
pid=$!
uppnet-data kitti-upp --root "$SIM/vlp16" --map-root "$SIM/hdl64" --range 300 --hop 10 \
    --split val --sequences v1 --out "$UPP/vlp16-on-hdl64"
wait $pid
uppnet-data merge --out "$INDEX/val/pairs.jsonl" \
    "$UPP/vls128/val/pairs.jsonl" "$UPP/vlp16-on-hdl64/val/pairs.jsonl"
uppnet-data negatives --index "$INDEX/val/pairs.jsonl" --count "$VAL_NEGATIVES" \
    --out "$INDEX/val-negatives"
stamp "val done"
