"""The set-up every command line entry checks before anything runs: ``DAGSTER_HOME``, the raw root,
the output root and the body model. A problem is one line for the user, not a traceback."""

from __future__ import annotations

import os
from pathlib import Path

from emdb_core.body.model import model_version
from emdb_core.body.model_files import ModelFileError


def dagster_home_problem() -> str | None:
    """What is wrong with ``DAGSTER_HOME`` (unset, relative, not a folder), in one line, or ``None``."""
    home = os.environ.get("DAGSTER_HOME", "")
    if not home:
        why = "is not set"
    elif not Path(home).is_absolute():
        why = f"{home} is a relative path; Dagster needs an absolute one ({Path(home).absolute()}?)"
    elif not Path(home).is_dir():
        why = f"{home} is not a folder"
    else:
        return None
    return f"DAGSTER_HOME {why}; point it at the instance folder (scripts/demo.sh uses dagster_home/)"


def setup_problem(raw_root: Path, output_root: Path | None, smpl_dir: str | None) -> str | None:
    """What is wrong with the set-up, in one line, or ``None``. A missing output root is created
    when its parent folder exists (a fresh clone has no ``data/outputs``)."""
    home = dagster_home_problem()
    if home:
        return home
    if not raw_root.is_dir():
        return f"raw root {raw_root} not found (EMDB_RAW_ROOT or --raw-root)"
    if output_root is not None and not output_root.is_dir():
        if not output_root.parent.is_dir():
            return f"output root {output_root}: its parent folder does not exist (EMDB_OUTPUT_ROOT or --output-root)"
        output_root.mkdir()
    if output_root is not None and not os.access(output_root, os.W_OK):
        return f"output root {output_root} is not writable (EMDB_OUTPUT_ROOT or --output-root)"
    try:
        model_version(smpl_dir or None)
    except ModelFileError as exc:
        return str(exc)
    return None
