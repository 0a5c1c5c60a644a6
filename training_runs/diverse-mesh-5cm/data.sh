#!/usr/bin/env bash
# Rebuilds this run's --data folder (deterministic): the synthetic scenes of real-mesh-5cm's
# data (4 kinect-v1 scenes, seed 100; 4 scenes with real object meshes, seed 200), 6 more
# scenes with real object meshes (seed 300), and of the real scans one view set per scene
# (TUM fr1/rpy without its re-windowed copies, TUM fr3/cabinet, PCL office1, table-mug and
# the first of the five PCL room captures), linked into one folder.
# Usage: bash data.sh RUNS   (RUNS: the folder of the runs' data, /work/runs by default)
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
runs="${1:-/work/runs}"
bash "$repo/training_runs/real-mesh-5cm/data.sh" "$runs"
cd "$repo"
python3 cli.py synth "$runs/synth_meshes_s300" --scenes 6 --seed 300 --frames 1000 --sensor kinect-v1 \
  --object-meshes ../shared/assets/object_meshes --resume
data="$runs/diverse_train"
mkdir -p "$data"
for d in "$runs"/synth_kinect_s100/synth-*/; do ln -sfn "$d" "$data/kinect-s100-$(basename "$d")"; done
for seed in 200 300; do
  for d in "$runs"/synth_meshes_s$seed/synth-*/; do ln -sfn "$d" "$data/meshes-s$seed-$(basename "$d")"; done
done
for scene in tum-fr1-rpy tum-fr3-cabinet pcl-office1 pcl-table-mug pcl-capture1; do
  ln -sfn "$runs/real_train/$scene" "$data/$scene"
done
