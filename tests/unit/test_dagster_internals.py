"""Dagster's private names are used in one module only, checked against the installed version."""

from __future__ import annotations

import ast
from pathlib import Path

import dagster

import emdb_assets
from emdb_assets import dagster_internals


def test_the_private_names_were_checked_against_the_installed_dagster():
    assert dagster.__version__ == dagster_internals.CHECKED_AGAINST, (
        f"Dagster {dagster.__version__} is installed; emdb_assets/dagster_internals.py was checked against "
        f"{dagster_internals.CHECKED_AGAINST}: check its names against the new version, then set CHECKED_AGAINST")
    assert all(getattr(dagster_internals, name) is not None for name in dagster_internals.__all__)


def test_no_other_module_imports_from_dagster_private_modules():
    root = Path(emdb_assets.__file__).parents[1]
    private = []
    for path in [*(root / "emdb_assets").rglob("*.py"), *(root / "emdb_core").rglob("*.py")]:
        if path.name == "dagster_internals.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                     else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            private += [f"{path.relative_to(root)}: {n}" for n in names if n.startswith("dagster._")]
    assert private == []
