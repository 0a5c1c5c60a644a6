#!/usr/bin/env bash
# Rebuilds this run's --data folder (deterministic): the real training scenes of ../shared/assets
# and 4 synthetic scenes with the kinect-v1 sensor model (seed 100), linked into one folder.
# Usage: bash data.sh RUNS   (RUNS: the folder of the runs' data, /work/runs by default)
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
runs="${1:-/work/runs}"
cd "$repo"
python3 cli.py synth "$runs/real_train" --real-assets ../shared/assets
python3 cli.py synth "$runs/synth_kinect_s100" --scenes 4 --seed 100 --frames 1000 --sensor kinect-v1 --resume
mkdir -p "$runs/mix_train"
for d in "$runs"/real_train/*/; do ln -sfn "$d" "$runs/mix_train/$(basename "$d")"; done
for d in "$runs"/synth_kinect_s100/synth-*/; do ln -sfn "$d" "$runs/mix_train/kinect-s100-$(basename "$d")"; done
