"""Where each sequence partition's inputs and artefacts live, and readers of single artefacts for
the dataset-level assets that need only some partitions."""

from pathlib import Path

import numpy as np

from emdb_assets.io_managers import artefact_path
from emdb_assets.resources import CaptureRoots
from emdb_core.body.sequence import SmplSequence
from emdb_core.ingest.inventory import sequence_meta
from emdb_core.ingest.layout import split_sequence_key
from emdb_core.io.artefacts import read_arrays, read_artefact
from emdb_core.io.emdb_pickle import release_pickle


def sequence_paths(roots: CaptureRoots, key: str) -> dict[str, Path]:
    """Paths of one sequence partition outside the IO managers' artefacts: its raw folder, its
    ground-truth pickle and its release folder."""
    subject, sequence = split_sequence_key(key)
    return {"raw": roots.raw / subject / sequence,
            "ground_truth": release_pickle(roots.ground_truth / subject / sequence),
            "release": roots.release / subject / sequence}


def read_sequence_artefact(roots: CaptureRoots, name: str, key: str) -> dict[str, np.ndarray]:
    """The arrays of the array artefact ``name`` of sequence ``key``, read as the IO manager does."""
    return read_arrays(artefact_path(roots.outputs, name, key, "sequence", "npz"))


def fit_exists(roots: CaptureRoots, key: str, fit_name: str) -> bool:
    """Whether sequence ``key`` has the fit artefact ``fit_name``."""
    return artefact_path(roots.outputs, fit_name, key, "sequence", "npz").is_file()


def fit_sequence(roots: CaptureRoots, key: str, fit_name: str) -> SmplSequence:
    """The fit artefact ``fit_name`` of sequence ``key`` (a bad one is refused with its file named)."""
    return read_artefact(artefact_path(roots.outputs, fit_name, key, "sequence", "npz"), SmplSequence)


def location(roots: CaptureRoots, key: str) -> str:
    """Where sequence ``key`` was recorded (its raw metadata): "MVS" for the studio, else the place."""
    subject, sequence = split_sequence_key(key)
    return sequence_meta(roots.raw / subject / sequence)["location"]
