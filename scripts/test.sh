#!/usr/bin/env bash
# One command: set up (if needed), lint and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/system-packages.sh
.venv/bin/ruff check .  # the lint rules in pyproject.toml
VIRTUAL_ENV="$PWD/.venv" .venv/bin/dg check defs  # Dagster's own check that the definitions load (in this venv)
.venv/bin/python -m pytest -q tests
