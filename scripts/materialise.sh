#!/usr/bin/env bash
# Materialises the whole pipeline with the Dagster CLI, one call per partition level: the rig and
# the raw inventory, each subject, each sequence's chain, the dataset-level reports and splits,
# each sequence's release folder, then the release and its evaluations.
# Reads DAGSTER_HOME, EMDB_RAW_ROOT, EMDB_OUTPUT_ROOT, EMDB_GT_ROOT and EMDB_EXECUTOR
# (emdb_assets/executors.py) from the environment; scripts/demo.sh sets them for the demo data.
set -euo pipefail
venv="$(cd "$(dirname "$0")/.." && pwd)/.venv/bin"
dagster=("$venv/dagster" asset materialize -m emdb_assets.definitions)
partitions=$("$venv/emdb-register-partitions")
subjects=$(sed -n 's/^subjects: //p' <<<"$partitions")
sequences=$(sed -n 's/^sequences: //p' <<<"$partitions")
"${dagster[@]}" --select 'raw_capture_inventory,demo_frame_preview,em_source_offsets'
for subject in $subjects; do
  "${dagster[@]}" --select 'phone_pose_accuracy' --partition "$subject"
done
per_sequence='subject_shape,skin_to_sensor_offsets,synced_streams,stage1_fit,stage2_fit,stage2_fit_no_rec'
per_sequence+=',stage2_fit_no_prior,stage2_smoothed,sequence_evaluation'
for sequence in $sequences; do
  "${dagster[@]}" --select "$per_sequence" --partition "$sequence"
done
"${dagster[@]}" --select 'accuracy_report,emdb1_split,emdb2_split'
for sequence in $sequences; do
  "${dagster[@]}" --select 'release_sequence' --partition "$sequence"
done
"${dagster[@]}" --select 'emdb_release,dataset_statistics,baseline_evaluation,global_evaluation'
