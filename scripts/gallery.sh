#!/usr/bin/env bash
# Regenerate the figure gallery (docs/gallery/, shown in docs/tutorial.md and the README) from the shipped cases:
#   bash scripts/gallery.sh
# Runs scoliosis (with --validate for Fig. 4) and healthy, then compares them with
# `exutorso report`, which re-solves nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
X=.venv/bin/exutorso
$X run cases/scoliosis.toml --out runs/scoliosis -q
$X run cases/healthy.toml --out runs/healthy -q
[ -f runs/scoliosis_validate/validation.csv ] || $X run cases/scoliosis.toml --out runs/scoliosis_validate --validate -q
$X report runs/scoliosis runs/healthy --out runs/compare/report.html -q
mkdir -p docs/gallery
for f in spine pressure displacement modes tolerances; do cp runs/compare/report_figures/$f.png docs/gallery/$f.png; done
cp runs/scoliosis/figures/convergence.png docs/gallery/convergence.png
cp runs/scoliosis_validate/figures/validation.png docs/gallery/validation.png
