"""What made a release: the code version of this checkout, recorded in ``release.json``."""

from __future__ import annotations

import subprocess
from pathlib import Path

import emdb_core

REPO = Path(emdb_core.__file__).resolve().parent.parent


def code_version() -> str:
    """``{package version}+g{commit}`` (``.dirty`` with uncommitted changes) in a git checkout,
    the package version alone elsewhere."""
    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(REPO), *args], capture_output=True, text=True, check=True
        ).stdout.strip()

    try:
        commit, changes = git("rev-parse", "--short=12", "HEAD"), git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return emdb_core.__version__
    return f"{emdb_core.__version__}+g{commit}" + (".dirty" if changes else "")
