#!/usr/bin/env bash
# Rebuild what a training run needs on a fresh machine and put its saved state where
# `o3d-geotr train --resume` expects it:
#   1. the synthetic training data (deterministic: seeds 0 and 1, 6 scenes x 1000 frames each,
#      ~4.5 min per scene per core; resumable, skipped when already there),
#   2. RUNS/synth_combined: one folder of links to those scenes (the runs' --data),
#   3. RUNS/RUN: config.json, history.json, checkpoint.pth from training_runs/RUN.
# Usage: bash training_runs/restore.sh RUN [RUNS]   (RUNS defaults to /work/runs, the absolute
# data path recorded in the runs' config.json; resume refuses a different one).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/.." && pwd)"
run="${1:?usage: restore.sh RUN [RUNS], RUN one of: $(cd "$here" && ls -d */ | tr -d / | tr '\n' ' ')}"
runs="${2:-/work/runs}"
[ -d "$here/$run" ] || { echo "no training run $here/$run" >&2; exit 2; }
mkdir -p "$runs/synth_combined"
pids=()
for seed in 0 1; do
  (cd "$repo" && python3 cli.py synth "$runs/synth_s$seed" --scenes 6 --seed "$seed" --frames 1000 --resume) &
  pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
for seed in 0 1; do
  for scene in "$runs/synth_s$seed"/synth-*; do
    ln -sfn "$scene" "$runs/synth_combined/s$seed-$(basename "$scene")"
  done
done
mkdir -p "$runs/$run"
for f in config.json history.json checkpoint.pth; do
  [ -f "$here/$run/$f" ] && cp "$here/$run/$f" "$runs/$run/$f"
done
echo "resume with: cd $repo && python3 cli.py train --out $runs/$run --resume --threads 2"
