"""The layering of ``emdb_core`` (``../shared/architecture.md``): a package imports only packages of
lower layers, the core never imports Dagster, and no pipeline package imports the simulator."""

import ast
from pathlib import Path

import emdb_core

LAYER = {"atomic": 0, "geometry": 0, "io": 1, "ingest": 2, "body": 3, "sensors": 4, "render": 4, "sync": 4,
         "calibration": 5, "fitting": 6, "evaluation": 6, "release": 7}
# the simulator sits beside the pipeline: it may draw on bodies, sensors, geometry, rendering and the writers
SIMULATOR_USES = {"atomic", "geometry", "io", "ingest", "body", "sensors", "render"}


def _imports() -> dict[str, set[str]]:
    """Top-level package of ``emdb_core`` -> the top-level modules it imports from (``emdb_core.x`` as ``x``)."""
    root = Path(emdb_core.__file__).parent
    found: dict[str, set[str]] = {}
    for f in root.rglob("*.py"):
        pkg = f.relative_to(root).parts[0].removesuffix(".py")
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            names = [node.module] if isinstance(node, ast.ImportFrom) and node.module else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            for name in names:
                parts = name.split(".")
                found.setdefault(pkg, set()).add(parts[1] if parts[0] == "emdb_core" and len(parts) > 1 else parts[0])
    return found


def test_core_packages_import_only_lower_layers():
    imports = _imports()
    assert set(LAYER) | {"synthetic", "__init__"} >= {p for p in imports}, "a package without a layer"
    wrong = {(pkg, dep) for pkg, deps in imports.items() if pkg in LAYER
             for dep in deps & set(LAYER) if dep != pkg and LAYER[dep] >= LAYER[pkg]}
    assert wrong == set()
    assert all("synthetic" not in deps for pkg, deps in imports.items() if pkg != "synthetic")
    assert imports["synthetic"] & set(LAYER) <= SIMULATOR_USES
    assert all(not {"dagster", "emdb_assets"} & deps for deps in imports.values())
