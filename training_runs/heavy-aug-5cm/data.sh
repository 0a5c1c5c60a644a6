#!/usr/bin/env bash
# Rebuilds this run's --data and --val-data folders: those of more-real-5cm.
# Usage: bash data.sh RUNS   (RUNS: the folder of the runs' data, /work/runs by default)
set -euo pipefail
bash "$(dirname "$0")/../more-real-5cm/data.sh" "${1:-/work/runs}"
