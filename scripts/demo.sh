#!/usr/bin/env bash
# One command: set up, simulate the embedded demo capture, materialise the pipeline's assets.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export DAGSTER_HOME="$PWD/dagster_home" EMDB_RAW_ROOT="$PWD/data/raw" EMDB_OUTPUT_ROOT="$PWD/data/outputs"
if [ ! -f data/raw/.complete ]; then
  rm -rf data/raw data/ground_truth
  .venv/bin/emdb-simulate --out data/raw --gt-out data/ground_truth --subjects 2 --sequences 2 --seconds 10 \
    --resolution 320x240 --seed 0 --profile paper
  touch data/raw/.complete
fi
.venv/bin/emdb-run  # the run plan: every level's job, for what Dagster says is missing or stale
.venv/bin/emdb-render-frame data/raw/P0/01_jog_circle \
  --gt data/ground_truth/P0/01_jog_circle/P0_01_jog_circle_data.pkl --frame 180 --out data/pictures/demo_frame.png
# the pictures of the README's gallery, from this run (the README shows copies kept in docs/gallery)
.venv/bin/emdb-gallery --partition P0_00_arm_rotations --out data/pictures
cat data/outputs/reports/accuracy_report.md
echo "demo done: artefacts under data/outputs (release in data/outputs/release, reports in data/outputs/reports),"
echo "pictures in data/pictures,"
echo "Dagster instance under dagster_home"
