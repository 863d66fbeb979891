"""The benchmarks' results files (``benchmarks/results/*.md``), each stamped once at its top with
the commit, the date, the machine and the command that made it."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from emdb_core.atomic import atomic_write_bytes

REPO = Path(__file__).resolve().parents[2]


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.strip()


def stamp() -> str:
    """The commit (and whether the tree had uncommitted changes), the date, the machine and the
    command line of this process, as one line."""
    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = " with uncommitted changes" if _git("status", "--porcelain", "--untracked-files=no") else ""
    script = Path(sys.argv[0]).resolve()
    command = " ".join([str(script.relative_to(REPO)) if script.is_relative_to(REPO) else script.name,
                        *sys.argv[1:]])
    return (f"Measured at commit {commit}{dirty} on {time.strftime('%Y-%m-%d')}, {platform.machine()} with "
            f"{os.cpu_count()} CPUs, by `.venv/bin/python {command}`.")


def write_results(path: Path, markdown: str) -> None:
    """Write ``markdown`` to ``path`` atomically, below the :func:`stamp`."""
    atomic_write_bytes(path, f"{stamp()}\n\n{markdown.rstrip()}\n".encode())
