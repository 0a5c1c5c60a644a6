#!/usr/bin/env bash
# The same data as real-mesh-5cm (real scans of ../shared/assets, 4 kinect-v1 synthetic scenes,
# 4 synthetic scenes with real object meshes).
exec bash "$(dirname "$0")/../real-mesh-5cm/data.sh" "$@"
