#!/usr/bin/env bash
# Rebuilds this run's --data folder (deterministic): the real training scenes of ../shared/assets.
# Usage: bash data.sh RUNS   (RUNS: the folder of the runs' data, /work/runs by default)
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
runs="${1:-/work/runs}"
cd "$repo" && python3 cli.py synth "$runs/real_train" --real-assets ../shared/assets
