#!/usr/bin/env bash
# Set up a fresh machine and run the main job on the shipped scoliosis case:
#   bash scripts/setup.sh
# Creates .venv (Python >= 3.11), installs exutorso with its test, carve and docs extras and (when missing,
# through apt-get) the chromium package for the browser test of the report, then runs
#   exutorso run cases/scoliosis.toml --out runs/scoliosis
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -c 'import sys; assert sys.version_info >= (3, 11), "exutorso needs Python >= 3.11"'
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test,carve,docs]"
# a headless browser for the report test (tests/e2e/test_report.py): Debian's chromium package
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1; then
        SUDO=""
        [ "$(id -u)" -eq 0 ] || SUDO="sudo"
        $SUDO apt-get update -q
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q chromium
    else
        echo "setup: no apt-get; install Chromium by hand for the report test" >&2
    fi
fi
.venv/bin/exutorso run cases/scoliosis.toml --out runs/scoliosis
