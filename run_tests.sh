#!/usr/bin/env bash
# Installs what is missing (see install.sh), then runs the default test suite.
set -euo pipefail
cd "$(dirname "$0")"
bash install.sh --no-run
python3 -m pytest -q -m "not slow" "$@"
