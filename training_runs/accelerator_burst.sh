#!/usr/bin/env bash
# A training burst on an accelerator, as one command of the device tool's `run` (from the
# repository root, with `carry: ["carry"]`):
#   bash training_runs/accelerator_burst.sh RECIPE INIT SECONDS [DEVICE]
# Before it, here: python -m pipelines.training.carry DATA carry/train --voxel 0.05 and the
# same for the validation pairs into carry/val (carry/ is ignored by git). It fine-tunes
# INIT with RECIPE on carry/train for SECONDS, stops with a checkpoint as Ctrl-C does, and
# writes the exported weights, config.json and history.json into $OUT (what comes back).
set -euo pipefail
recipe=$1; init=$2; seconds=$3; device=${4:-cuda}
data=${CARRY:-carry}
run=$(mktemp -d)/burst
status=0
timeout -s INT "$seconds" python -m pipelines.training.cli --config "$recipe" --data "$data/train" \
    --val-data "$data/val" --input-voxel-size 0 --init "$init" --out "$run" --device "$device" \
    --steps 1000000 --val-every 2000 --quiet || status=$?
[ "$status" -eq 0 ] || [ "$status" -eq 124 ] || exit "$status"
python -c "import sys; from pipelines.training.export import export_weights; export_weights(sys.argv[1], sys.argv[2])" \
    "$run" "$OUT/weights.pth"
cp "$run/config.json" "$run/history.json" "$OUT/"
