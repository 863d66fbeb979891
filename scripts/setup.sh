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
# The browser viewer's script (emdb_core/release/viewer.py): viewer/src bundled with three.js by esbuild,
# both from the npm registry at the versions viewer/package-lock.json pins; built again when either changed.
viewer_stamp=viewer/node_modules/.emdb-build.sha256
viewer_want=$(cat viewer/package-lock.json viewer/src/*.js | sha256sum | cut -d' ' -f1)
if [ ! -f emdb_core/release/web/viewer.min.js ] || [ "$(cat "$viewer_stamp" 2>/dev/null)" != "$viewer_want" ]; then
  (cd viewer && npm ci --no-audit --no-fund --loglevel=error && npm run --silent build)
  echo "$viewer_want" > "$viewer_stamp"
fi
# Byte-compile the project (up-to-date files are skipped): where PYTHONDONTWRITEBYTECODE is set, as on
# this project's machines, every process (each Dagster step is one) would otherwise compile it again on
# import, about 3 s of each step's start.
.venv/bin/python -m compileall -q -j 0 emdb_core emdb_assets > /dev/null
# Compile the stage 1 and stage 2 kernels into numba's cache (keyed by their sources): about a minute
# once, then about 1 s to load in each process that fits.
.venv/bin/python -c "import emdb_core.fitting.compiled"
