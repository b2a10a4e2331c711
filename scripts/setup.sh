#!/usr/bin/env bash
# Set up a fresh machine and run the main job on the shipped scoliosis case:
#   bash scripts/setup.sh
# Creates .venv (Python >= 3.11), installs exutorso with its test extras, then runs
#   exutorso run cases/scoliosis.toml --out runs/scoliosis
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -c 'import sys; assert sys.version_info >= (3, 11), "exutorso needs Python >= 3.11"'
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test,fast]"
.venv/bin/exutorso run cases/scoliosis.toml --out runs/scoliosis
