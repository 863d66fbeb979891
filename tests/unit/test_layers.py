"""The layering of ``emdb_core`` (``docs/architecture.md``): a package imports only packages of
lower layers, the core never imports Dagster, and no pipeline package imports the simulator; and
no module of either package imports itself back through others."""

import ast
import graphlib
import subprocess
import sys
from pathlib import Path

import emdb_core

REPO = Path(emdb_core.__file__).parents[1]
PACKAGES = ("emdb_core", "emdb_assets")
LAYER = {"atomic": 0, "help_text": 0, "geometry": 0, "io": 1, "ingest": 2, "body": 3, "sensors": 4, "render": 4,
         "sync": 4, "calibration": 5, "fitting": 6, "evaluation": 6, "release": 7}
# the simulator sits beside the pipeline: it may draw on bodies, sensors, geometry, rendering and the writers
SIMULATOR_USES = {"atomic", "help_text", "geometry", "io", "ingest", "body", "sensors", "render"}


def _modules() -> dict[str, Path]:
    """Every module of :data:`PACKAGES` by dotted name (a package by its ``__init__``)."""
    found = {}
    for package in PACKAGES:
        for f in (REPO / package).rglob("*.py"):
            parts = f.relative_to(REPO).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return found


def _imported_names(name: str, path: Path) -> set[str]:
    """The dotted names module ``name`` imports anywhere in its body (inside functions too), relative
    imports resolved; ``from a import b`` gives ``a`` and ``a.b``."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = name.split(".")[:len(name.split(".")) - node.level + (path.name == "__init__.py")]
            module = ".".join(base + [node.module] if node.level else [node.module]) if node.module else ".".join(base)
            names |= {module} | {f"{module}.{a.name}" for a in node.names}
    return names


def _imports() -> dict[str, set[str]]:
    """Top-level package of ``emdb_core`` -> the top-level modules it imports from (``emdb_core.x`` as ``x``)."""
    found: dict[str, set[str]] = {}
    for name, path in _modules().items():
        if not name.startswith("emdb_core."):
            continue
        deps = found.setdefault(name.split(".")[1], set())
        for imported in _imported_names(name, path):
            parts = imported.split(".")
            deps.add(parts[1] if parts[0] == "emdb_core" and len(parts) > 1 else parts[0])
    return found


def test_core_packages_import_only_lower_layers():
    imports = _imports()
    assert set(LAYER) | {"synthetic"} >= {p for p in imports}, "a package without a layer"
    wrong = {(pkg, dep) for pkg, deps in imports.items() if pkg in LAYER
             for dep in deps & set(LAYER) if dep != pkg and LAYER[dep] >= LAYER[pkg]}
    assert wrong == set()
    assert all("synthetic" not in deps for pkg, deps in imports.items() if pkg != "synthetic")
    assert imports["synthetic"] & set(LAYER) <= SIMULATOR_USES
    assert all(not {"dagster", "emdb_assets"} & deps for deps in imports.values())


def test_no_module_imports_itself_back():
    """The graph of which module imports which, every import statement counted (those inside
    functions too, which hide a cycle from the interpreter), has no cycle: graphlib names one if
    there is."""
    modules = _modules()

    def owner(imported: str) -> str | None:  # the module of ours an imported name lives in
        while imported and imported not in modules:
            imported = imported.rpartition(".")[0]
        return imported or None

    graph = {name: {m for m in map(owner, _imported_names(name, path)) if m and m != name}
             for name, path in modules.items()}
    graphlib.TopologicalSorter(graph).prepare()  # raises CycleError with the cycle
    assert len(graph) > 140 and "emdb_assets.definitions" in graph["emdb_assets.emdb_run"]


def test_every_module_imports_in_a_fresh_interpreter():
    """Every module of both packages imports in one fresh interpreter, in name order: one whose
    import fails, or whose cycle breaks it halfway, fails here."""
    script = "import importlib, sys\nfor name in sys.argv[1:]:\n    importlib.import_module(name)\n"
    done = subprocess.run([sys.executable, "-c", script, *sorted(_modules())], cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
