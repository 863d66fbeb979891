#!/usr/bin/env bash
# One command: set up (if needed), lint and run the tests: the whole suite (`all`, the default, what
# CI runs) or the quick tier (`quick`: tests/unit, no simulated capture).
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-all}" in
  all) tests=tests ;;
  quick) tests=tests/unit ;;
  *) echo "scripts/test.sh: unknown tier ${1}: use all or quick" >&2; exit 2 ;;
esac
bash scripts/setup.sh
bash scripts/system-packages.sh
.venv/bin/ruff check .  # the lint rules in pyproject.toml
VIRTUAL_ENV="$PWD/.venv" .venv/bin/dg check defs  # Dagster's own check that the definitions load (in this venv)
.venv/bin/python -m pytest -q "$tests"
