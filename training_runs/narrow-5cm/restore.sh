#!/usr/bin/env bash
# Rebuild what this training run needs on a fresh machine and put its saved state where
# `o3d-geotr train --resume` expects it:
#   1. the synthetic training data (deterministic: seeds 0 and 1, 6 scenes x 1000 frames each,
#      ~4.5 min per scene per core; resumable),
#   2. RUNS/synth_combined: one folder of links to those scenes (the run's --data),
#   3. RUNS/narrow-5cm: config.json, history.json, checkpoint.pth from this folder.
# Usage: bash training_runs/narrow-5cm/restore.sh [RUNS]   (RUNS defaults to /work/runs, the
# absolute data path recorded in config.json; resume refuses a different one).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
runs="${1:-/work/runs}"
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
mkdir -p "$runs/narrow-5cm"
for f in config.json history.json checkpoint.pth; do
  [ -f "$here/$f" ] && cp "$here/$f" "$runs/narrow-5cm/$f"
done
echo "resume with: cd $repo && python3 cli.py train --out $runs/narrow-5cm --resume --threads 2"
