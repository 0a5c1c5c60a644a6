#!/usr/bin/env bash
# The same data as real-mix-5cm (this run is its ablation).
exec bash "$(dirname "$0")/../real-mix-5cm/data.sh" "$@"
