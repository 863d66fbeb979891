#!/usr/bin/env bash
# Creates .venv and installs the project with its test extras (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then python3 -m venv .venv; fi
if ! .venv/bin/python -c "import emdb_core, dagster, distributed, dagster_postgres, smplx, pytest, playwright" 2>/dev/null; then
  .venv/bin/pip install -q -e '.[test]'
fi
