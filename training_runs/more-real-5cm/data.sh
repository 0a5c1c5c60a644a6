#!/usr/bin/env bash
# Rebuilds this run's --data folder (deterministic): the data of diverse-mesh-5cm and three
# more real scenes, the slab pairs of PCL's two laser scans of a hall (room-sized windows)
# and of UW RGB-D Scenes v2's scene 03, linked into one folder; the held-out scene of
# diverse-mesh-5cm (tum-fr3-cabinet) goes into a validation folder of its own (--val-data), as
# uw-scene03 would sort after it and be held out instead.
# Usage: bash data.sh RUNS   (RUNS: the folder of the runs' data, /work/runs by default)
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
runs="${1:-/work/runs}"
bash "$repo/training_runs/diverse-mesh-5cm/data.sh" "$runs"
cd "$repo"
python3 cli.py synth "$runs/real_train" --real-assets ../shared/assets
data="$runs/more_real_train"
mkdir -p "$data"
mkdir -p "$runs/more_real_val"
for d in "$runs"/diverse_train/*/; do ln -sfn "$(readlink -f "$d")" "$data/$(basename "$d")"; done
mv -f "$data/tum-fr3-cabinet" "$runs/more_real_val/"
for scene in pcl-room-scan1 pcl-room-scan2 uw-scene03; do
  ln -sfn "$runs/real_train/$scene" "$data/$scene"
done
