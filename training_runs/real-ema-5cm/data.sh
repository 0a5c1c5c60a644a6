#!/usr/bin/env bash
# The same data as real-mix-5cm (real scans of ../shared/assets + 4 kinect-v1 synthetic scenes).
exec bash "$(dirname "$0")/../real-mix-5cm/data.sh" "$@"
