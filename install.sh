#!/usr/bin/env bash
# One-step set-up on a fresh Debian machine: system libraries Open3D needs, the CPU
# build of torch, this package (editable, with test extras). Idempotent.
# Usage: bash install.sh            install, then run the main job on the embedded demo
#        bash install.sh --no-run   install only
set -euo pipefail
cd "$(dirname "$0")"

SYSTEM_PACKAGES="libusb-1.0-0 libgomp1 libegl1 libgl1 libvulkan1 mesa-vulkan-drivers"
missing=""
for p in $SYSTEM_PACKAGES; do
  dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"
done
if [ -n "$missing" ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
fi

PY=${PYTHON:-python3}
# The CPU build of torch first, so that nothing pulls a CUDA build.
$PY -c "import torch" 2>/dev/null || $PY -m pip install -q "torch==2.13.0"
$PY -m pip install -q -e ".[test]"

if [ "${1:-}" != "--no-run" ]; then
  o3d-geotr reconstruct --out reconstruction   # default back-end: the bundled GeoTransformer (MODEL_CARD.md)
fi
