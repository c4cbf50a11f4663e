#!/usr/bin/env bash
# Longer fuzzing of the cloud readers and the scan.toml loader than CI runs: random (not derandomised) cases.
# Usage: scripts/fuzz.sh [EXAMPLES_PER_TEST]   (default 20000)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python
LVLGPU_FUZZ_EXAMPLES=${1:-20000} exec "$PY" -m pytest tests/test_clouds_fuzz.py tests/test_scan_toml_fuzz.py -q \
  -p no:cacheprovider --timeout=3600 --hypothesis-show-statistics
