"""A fresh Dagster instance and output root for ``emdb-run`` on a simulated capture."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from emdb_core.synthetic.simulate import SimConfig

REPO = Path(__file__).resolve().parents[2]
EMDB_RUN = str(REPO / ".venv" / "bin" / "emdb-run")


def fresh_run_env(sim: SimConfig, home: Path, out: Path, predictions: Path, env: dict[str, str]) -> dict[str, str]:
    """The environment of ``emdb-run`` on ``sim``: ``home`` and ``out`` emptied, the project's
    instance settings (``dagster_home/dagster.yaml``) in ``home``, ``env`` on top."""
    for d in (home, out):
        shutil.rmtree(d, ignore_errors=True)
    home.mkdir(parents=True)
    shutil.copy(REPO / "dagster_home" / "dagster.yaml", home)
    return {**os.environ, "DAGSTER_HOME": str(home), "EMDB_RAW_ROOT": str(sim.out), "EMDB_OUTPUT_ROOT": str(out),
            "EMDB_GT_ROOT": str(sim.gt_out), "EMDB_PREDICTIONS_ROOT": str(predictions), **env}
