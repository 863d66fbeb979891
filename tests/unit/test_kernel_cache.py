"""numba's cache of the compiled kernels follows their sources: an edit of a helper module is
picked up by the kernels that call it, which numba's own per-file cache does not do."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

HELPER = "from numba import njit\n\n\n@njit(cache=True)\ndef scale():\n    return {}\n"
KERNEL = ("from numba import njit\n\nfrom {0}.helpers import scale\n\n\n"
          "@njit(cache=True)\ndef kern(x):\n    return x * scale()\n")
KEYED_INIT = textwrap.dedent("""\
    from pathlib import Path

    from emdb_core.fitting.compiled.cache import source_keyed_cache

    with source_keyed_cache(Path(__file__).parent):
        from {0} import kernel
""")


def _package(root: Path, name: str, keyed: bool) -> Path:
    folder = root / name
    folder.mkdir()
    (folder / "__init__.py").write_text(KEYED_INIT.format(name) if keyed else f"from {name} import kernel\n")
    (folder / "helpers.py").write_text(HELPER.format("2.0"))
    (folder / "kernel.py").write_text(KERNEL.format(name))
    return folder


def _kernel_value(root: Path, name: str) -> float:
    out = subprocess.run([sys.executable, "-c", f"import {name}; print({name}.kernel.kern(1.0))"], cwd=root,
                         capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


def test_an_edited_helper_recompiles_the_kernels_that_use_it(tmp_path):
    keyed, plain = _package(tmp_path, "keyed", True), _package(tmp_path, "plain", False)
    assert _kernel_value(tmp_path, "keyed") == _kernel_value(tmp_path, "plain") == 2.0
    assert _kernel_value(tmp_path, "keyed") == 2.0  # loaded from the cache
    for folder in (keyed, plain):
        (folder / "helpers.py").write_text(HELPER.format("3.0"))
    assert _kernel_value(tmp_path, "plain") == 2.0  # numba's own cache: the kernel keeps the old helper
    assert _kernel_value(tmp_path, "keyed") == 3.0
    assert len(list((keyed / "__pycache__").glob("numba-keyed-*"))) == 1  # the old sources' cache is gone


def test_the_stage_kernels_are_cached_under_their_sources_key():
    from emdb_core.fitting.compiled import cache, sensor, world

    key = cache.source_key(Path(sensor.__file__).parent)
    for kernel in (sensor._energy_grad, world._energy_grad):
        assert f"numba-compiled-{key}" in Path(kernel.stats.cache_path).parts[-2]
