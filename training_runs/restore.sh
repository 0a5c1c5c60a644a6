#!/usr/bin/env bash
# Rebuild what a training run needs on a fresh machine and put its saved state where
# `o3d-geotr train --resume` expects it:
#   0. runs with a data.sh (real scans, other sensors) rebuild their data with it; else
#   1. the synthetic training data of the run's seeds (training_runs/RUN/seeds; deterministic,
#      6 scenes x 1000 frames per seed, ~4.5 min per scene per core; resumable, skipped when
#      already there),
#   2. the run's --data folder (named in its config.json): links to those scenes,
#   3. RUNS/RUN: config.json, history.json, checkpoint.pth from training_runs/RUN.
# Usage: bash training_runs/restore.sh RUN [RUNS]   (RUNS defaults to /work/runs, the absolute
# data path recorded in the runs' config.json; resume refuses a different one).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/.." && pwd)"
run="${1:?usage: restore.sh RUN [RUNS], RUN one of: $(cd "$here" && ls -d */ | tr -d / | tr '\n' ' ')}"
runs="${2:-/work/runs}"
[ -d "$here/$run" ] || { echo "no training run $here/$run" >&2; exit 2; }
if [ -f "$here/$run/data.sh" ]; then      # runs on other data than the synthetic seeds
  bash "$here/$run/data.sh" "$runs"
  mkdir -p "$runs/$run"
  for f in config.json history.json checkpoint.pth; do
    [ -f "$here/$run/$f" ] && cp "$here/$run/$f" "$runs/$run/$f"
  done
  echo "resume with: cd $repo && python3 cli.py train --out $runs/$run --resume --threads 1"
  exit 0
fi
read -r -a seeds < "$here/$run/seeds"
data="$runs/$(python3 -c 'import json, sys, os; print(os.path.basename(json.load(open(sys.argv[1]))["data"]["data"]))' "$here/$run/config.json")"
pids=()
for seed in "${seeds[@]}"; do
  (cd "$repo" && python3 cli.py synth "$runs/synth_s$seed" --scenes 6 --seed "$seed" --frames 1000 --resume) &
  pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
mkdir -p "$data"
for seed in "${seeds[@]}"; do
  for scene in "$runs/synth_s$seed"/synth-*; do
    ln -sfn "$scene" "$data/s$seed-$(basename "$scene")"
  done
done
mkdir -p "$runs/$run"
for f in config.json history.json checkpoint.pth; do
  [ -f "$here/$run/$f" ] && cp "$here/$run/$f" "$runs/$run/$f"
done
echo "resume with: cd $repo && python3 cli.py train --out $runs/$run --resume --threads 2"
