"""Where each partition's artefacts and inputs live, and small readers shared by the asset modules."""

import hashlib
from pathlib import Path

import dagster as dg
from dagster._core.definitions.data_version import DATA_VERSION_TAG
import numpy as np

from emdb_assets.io_managers import artefact_path
from emdb_assets.partitions import sequence_partitions
from emdb_assets.resources import CaptureRoots
from emdb_core.evaluation.smpl_sequence import SmplSequence
from emdb_core.fitting.result import BodyFit
from emdb_core.ingest.inventory import sequence_meta
from emdb_core.ingest.naming import split_sequence_key
from emdb_core.io.artefacts import read_arrays

# Calibration, sync, the fits, their evaluation and the accuracy report follow their inputs on
# their own whenever Dagster's automation sensor runs: new partitions (registered by
# ``raw_data_sensor``) and updated inputs are materialised. The release, the splits and the split
# evaluations are published by hand (or the nightly schedule).
EAGER = dg.AutomationCondition.eager()


def sequence_paths(roots: CaptureRoots, key: str) -> dict[str, Path]:
    """Paths of one sequence partition outside the IO managers' artefacts: its raw folder, its
    ground-truth pickle and its release folder."""
    subject, sequence = split_sequence_key(key)
    return {"raw": roots.raw / subject / sequence,
            "ground_truth": roots.ground_truth / subject / sequence / f"{subject}_{sequence}_data.pkl",
            "release": roots.release / subject / sequence}


def as_sequence(fit: BodyFit, gender: str) -> SmplSequence:
    return SmplSequence(fit.poses_root, fit.poses_body, fit.trans, fit.betas, gender, fit.frame)


def read_sequence_artefact(roots: CaptureRoots, name: str, key: str) -> dict[str, np.ndarray]:
    """The arrays of the array artefact ``name`` of sequence ``key``, read as the IO manager
    does, for dataset-level assets that need only some partitions."""
    return read_arrays(artefact_path(roots.outputs, name, key, "sequence", "npz"))


def fit_exists(roots: CaptureRoots, key: str, fit_name: str) -> bool:
    """Whether sequence ``key`` has the fit artefact ``fit_name``."""
    return artefact_path(roots.outputs, fit_name, key, "sequence", "npz").is_file()


def fit_sequence(roots: CaptureRoots, key: str, fit_name: str) -> SmplSequence:
    """A fit artefact of one sequence as an :class:`SmplSequence` with the subject's gender."""
    gender = str(read_sequence_artefact(roots, "subject_shape", key)["gender"])
    return as_sequence(BodyFit.from_arrays(read_sequence_artefact(roots, fit_name, key)), gender)


def sequence_keys(context: dg.AssetExecutionContext) -> list[str]:
    return sorted(context.instance.get_dynamic_partitions(sequence_partitions.name))


def location(roots: CaptureRoots, key: str) -> str:
    subject, sequence = split_sequence_key(key)
    return sequence_meta(roots.raw / subject / sequence)["location"]


def input_aware_version(context: dg.AssetExecutionContext, *raw_fingerprints: str) -> dg.DataVersion:
    """The data version of an asset that reads partitioned raw sources: its code version, the
    current data versions of its materialised inputs (same partition, or unpartitioned), the latest
    observed versions of its unpartitioned sources (the body model) and the raw inputs' fingerprints. Dagster 1.13 leaves observations of partitioned sources out of its
    own input versions, so without this a raw change would not reach anything downstream."""
    key = context.asset_key
    parts = [context.assets_def.code_versions_by_key.get(key) or ""]
    graph = context.job_def.asset_layer.asset_graph
    for dep in sorted(context.assets_def.asset_deps[key]):
        node = graph.get(dep)
        if node.is_external:  # partitioned raw sources come in as fingerprints; unpartitioned ones as observed
            if node.partitions_def is None:
                seen = context.instance.fetch_observations(dg.AssetRecordsFilter(asset_key=dep), limit=1).records
                parts.append(seen[0].asset_observation.tags.get(DATA_VERSION_TAG, "") if seen else "unobserved")
            continue
        partitions = [context.partition_key] if node.partitions_def is not None else None
        records = context.instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=dep, asset_partitions=partitions),
                                                          limit=1).records
        parts.append(records[0].asset_materialization.tags.get(DATA_VERSION_TAG, "") if records else "missing")
    parts += raw_fingerprints
    return dg.DataVersion(hashlib.sha256("|".join(parts).encode()).hexdigest())
