"""What the benchmarks share: a scratch folder, a fresh Dagster instance and output root for
``emdb-run`` on a simulated capture, and example recorded-motion files to simulate from."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from emdb_core.synthetic.recorded_motion import write_example_amass
from emdb_core.synthetic.simulate import SimConfig
from support.results import REPO

EMDB_RUN = str(REPO / ".venv" / "bin" / "emdb-run")


@contextmanager
def scratch(parent: Path | None, prefix: str) -> Iterator[Path]:
    """A new folder under ``parent`` (made if missing; default the system's temporary folder),
    removed with what it holds afterwards."""
    if parent is not None:
        parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=parent, prefix=prefix))
    try:
        yield work
    finally:
        shutil.rmtree(work, ignore_errors=True)


def fresh_run_env(sim: SimConfig, home: Path, out: Path, predictions: Path, env: dict[str, str]) -> dict[str, str]:
    """The environment of ``emdb-run`` on ``sim``: ``home`` and ``out`` emptied, the project's
    instance settings (``dagster_home/dagster.yaml``) in ``home``, ``env`` on top."""
    for d in (home, out):
        shutil.rmtree(d, ignore_errors=True)
    home.mkdir(parents=True)
    shutil.copy(REPO / "dagster_home" / "dagster.yaml", home)
    return {**os.environ, "DAGSTER_HOME": str(home), "EMDB_RAW_ROOT": str(sim.out), "EMDB_OUTPUT_ROOT": str(out),
            "EMDB_GT_ROOT": str(sim.gt_out), "EMDB_PREDICTIONS_ROOT": str(predictions), **env}


def recorded_capture(work: Path, activities: tuple[str, ...], seconds: float, seed: int) -> list[Path]:
    """Example AMASS-layout files of ``activities``, genders alternating, betas drawn N(0, 1)."""
    rng = np.random.default_rng(seed)
    folder = work / "motions"
    shutil.rmtree(folder, ignore_errors=True)
    return [write_example_amass(folder / f"example_{a}.npz", a, seconds, ("female", "male")[i % 2],
                                betas=rng.normal(0, 1, 10).clip(-2.5, 2.5), seed=seed + i)
            for i, a in enumerate(activities)]
