#!/usr/bin/env bash
# The Dagster web UI (and daemon: sensors, schedules, automation) on the demo instance, bound to
# loopback: http://127.0.0.1:${EMDB_UI_PORT:-3000}. Set EMDB_UI_HOST to listen elsewhere.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export DAGSTER_HOME="${DAGSTER_HOME:-$PWD/dagster_home}" EMDB_RAW_ROOT="${EMDB_RAW_ROOT:-$PWD/data/raw}"
export EMDB_OUTPUT_ROOT="${EMDB_OUTPUT_ROOT:-$PWD/data/outputs}"
exec .venv/bin/dagster dev -w workspace.yaml -h "${EMDB_UI_HOST:-127.0.0.1}" -p "${EMDB_UI_PORT:-3000}"
