#!/usr/bin/env bash
# Rebuilds this run's --data folder (deterministic): the data of real-mix-5cm (real scans of
# ../shared/assets, 4 kinect-v1 synthetic scenes) and 4 kinect-v1 synthetic scenes with real
# object meshes as furniture and clutter (seed 200), linked into one folder.
# Usage: bash data.sh RUNS   (RUNS: the folder of the runs' data, /work/runs by default)
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
runs="${1:-/work/runs}"
bash "$repo/training_runs/real-mix-5cm/data.sh" "$runs"
cd "$repo"
python3 cli.py synth "$runs/synth_meshes_s200" --scenes 4 --seed 200 --frames 1000 --sensor kinect-v1 \
  --object-meshes ../shared/assets/object_meshes --resume
mkdir -p "$runs/mesh_mix_train"
for d in "$runs"/mix_train/*/; do ln -sfn "$(readlink -f "$d")" "$runs/mesh_mix_train/$(basename "$d")"; done
for d in "$runs"/synth_meshes_s200/synth-*/; do ln -sfn "$d" "$runs/mesh_mix_train/meshes-s200-$(basename "$d")"; done
