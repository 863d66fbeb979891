#!/usr/bin/env bash
# Materialises the whole pipeline with the Dagster CLI, one call per partition level: the rig and
# the raw inventory, each subject, each sequence's chain, the dataset-level reports and splits,
# each sequence's release folder, then the release and its evaluations. Arguments pick levels
# (rig subjects sequences reports releases dataset; default: all, in that order). A sequence's
# chain runs through stage 3 and EMP (the stage 3 preset follows EMDB_DEVICE: "cpu" or "full").
# It first observes the raw sources and the body model (jobs observe_sources, observe_subject_sources),
# then each call selects only what Dagster says is missing or stale, with what follows it
# (emdb-pending): after a crash or a kill a second run does only the rest, and after a change of
# raw files, code or EMDB_SMPL_DIR exactly what depends on it. EMDB_FORCE=1 rematerialises everything.
# A bad set-up (DAGSTER_HOME, raw root, SMPL folder) stops it before anything runs, exit code 2.
# EMDB_PARALLEL=N runs N partitions of a level at a time (default 1), each its own Dagster run.
# Reads DAGSTER_HOME, EMDB_RAW_ROOT, EMDB_OUTPUT_ROOT, EMDB_GT_ROOT and EMDB_EXECUTOR
# (emdb_assets/executors.py) from the environment; scripts/demo.sh sets them for the demo data.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.venv/bin"
cd "$root"  # dg finds the project (pyproject.toml) from here

materialise() {  # materialise SELECTION [PARTITION]
  local select=$1 partition=${2:-}
  if [ "${EMDB_FORCE:-0}" != 1 ]; then
    select=$("$venv/emdb-pending" --select "$select" ${partition:+--partition "$partition"})
  fi
  if [ -z "$select" ]; then
    echo "up to date: $1 ${partition}"
    return 0
  fi
  "$venv/dg" launch --assets "$select" ${partition:+--partition "$partition"}
}

each() {  # each SELECTION KEY...: materialise SELECTION for every partition KEY, EMDB_PARALLEL runs at a time
  local select=$1 key pid pids=()
  shift
  for key in "$@"; do
    materialise "$select" "$key" &
    pids+=($!)
    if [ ${#pids[@]} -ge "${EMDB_PARALLEL:-1}" ]; then
      wait "${pids[0]}"
      pids=("${pids[@]:1}")
    fi
  done
  for pid in "${pids[@]}"; do wait "$pid"; done
}

partitions=$("$venv/emdb-register-partitions")
subjects=$(sed -n 's/^subjects: //p' <<<"$partitions")
sequences=$(sed -n 's/^sequences: //p' <<<"$partitions")
for job in observe_sources observe_subject_sources; do "$venv/dg" launch --job "$job"; done
per_sequence='subject_shape,skin_to_sensor_offsets,synced_streams,stage1_fit,stage2_fit,stage2_fit_no_rec'
per_sequence+=',stage2_fit_no_prior,stage2_smoothed,stage3_fit,emp_fit,sequence_evaluation'
for level in ${*:-rig subjects sequences reports releases dataset}; do
  case $level in
    rig) materialise 'raw_capture_inventory,demo_frame_preview,em_source_offsets' ;;
    subjects) each 'phone_pose_accuracy' $subjects ;;
    sequences) each "$per_sequence" $sequences ;;
    reports) materialise 'accuracy_report,emdb1_split,emdb2_split' ;;
    releases) each 'release_sequence' $sequences ;;
    dataset) materialise 'emdb_release,dataset_statistics,baseline_evaluation,global_evaluation' ;;
    *) echo "unknown level '$level': use rig subjects sequences reports releases dataset" >&2; exit 2 ;;
  esac
done
