#!/usr/bin/env bash
# Creates .venv and installs the project with its test extras (idempotent: reinstalls when
# pyproject.toml changed since the last install, so new dependencies and commands appear).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then python3 -m venv .venv; fi
stamp=.venv/.emdb-pyproject.sha256
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ] || \
   ! .venv/bin/python -c "import emdb_core, dagster, distributed, dagster_postgres, smplx, pytest, playwright" 2>/dev/null; then
  .venv/bin/pip install -q -e '.[test]'
  echo "$want" > "$stamp"
fi
# Byte-compile the project (up-to-date files are skipped): where PYTHONDONTWRITEBYTECODE is set, as on
# this project's machines, every process (each Dagster step is one) would otherwise compile it again on
# import, about 3 s of each step's start.
.venv/bin/python -m compileall -q -j 0 emdb_core emdb_assets > /dev/null
# Compile the stage 1 and stage 2 kernels into numba's cache (keyed by their sources): about a minute
# once, then about 1 s to load in each process that fits.
.venv/bin/python -c "import emdb_core.fitting.compiled"
