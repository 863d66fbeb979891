"""Jobs: one per level of the run plan, the observation of the raw sources and the body model, and
the nightly re-evaluation.

The levels, in the order the run plan takes them (each depends only on the levels before it):

- ``rig``: the rig and the raw inventory (unpartitioned ``ingest`` and ``calibration``);
- ``subjects``: per subject (the ``subject`` partitions);
- ``sequences``: a sequence's chain, calibration to evaluation, the refinement and EMP included (the
  ``sequence`` partitions outside the ``release`` group);
- ``reports``: the dataset-level reports and the EMDB1/EMDB2 splits (the unpartitioned rest);
- ``releases``: each sequence's release folder (the ``sequence`` partitions of ``release``);
- ``dataset``: the release and what evaluates it (everything downstream of the release folders).

Each is a Dagster job: the UI launches it for one partition or backfills it over many, a schedule
or sensor requests it, and ``emdb-run`` (:mod:`emdb_assets.emdb_run`) runs them in order.
"""

from __future__ import annotations

from dataclasses import dataclass

import dagster as dg

from emdb_assets.assets import ASSETS
from emdb_assets.assets.raw import (
    body_model_files,
    method_predictions,
    raw_ground_truth,
    raw_phone_tag,
    raw_rig_recording,
    raw_sequence,
    raw_subject_studio,
)
from emdb_assets.partitions import sequence_partitions, subject_partitions


def partitioned_by(partitions: dg.PartitionsDefinition | None) -> dg.AssetSelection:
    """The materialisable assets with exactly that partitioning (``None``: unpartitioned)."""
    return dg.AssetSelection.assets(*(key for a in ASSETS if isinstance(a, dg.AssetsDefinition) and a.is_materializable
                                      and a.partitions_def == partitions for key in a.keys))


@dataclass(frozen=True)
class Level:
    """A level of the run plan: its job and the partitions it runs over (``None``: one run)."""

    name: str
    job: dg.UnresolvedAssetJobDefinition
    partitions: dg.DynamicPartitionsDefinition | None


def _level(name: str, selection: dg.AssetSelection, partitions: dg.DynamicPartitionsDefinition | None,
           description: str) -> Level:
    return Level(name, dg.define_asset_job(name, selection=selection, description=description,
                                           tags={"emdb/level": name}), partitions)


_sequence_assets = partitioned_by(sequence_partitions)
_rig = dg.AssetSelection.groups("ingest", "calibration") & partitioned_by(None)
_releases = _sequence_assets & dg.AssetSelection.groups("release")
_dataset = _releases.downstream(include_self=False)
LEVELS = (
    _level("rig", _rig, None, "The raw inventory and the EM source's offsets to the phone tag (rig level, once)."),
    _level("subjects", partitioned_by(subject_partitions), subject_partitions,
           "Per subject: the phone-pose accuracy from the phone-with-tag recording."),
    _level("sequences", _sequence_assets - dg.AssetSelection.groups("release"), sequence_partitions,
           "A sequence's chain: shape, sensor offsets, sync, stages 1 and 2 (with the ablations on studio "
           "sequences), smoothing, the refinement (temporal or stage 3), EMP and the evaluation of every fit."),
    _level("reports", partitioned_by(None) - _rig - _dataset, None,
           "The accuracy report (Table 1) and the EMDB1/EMDB2 splits, from every sequence's evaluation."),
    _level("releases", _releases, sequence_partitions, "A sequence's folder of the release, from EMP's fit."),
    _level("dataset", _dataset, None, "The release's index and statistics and the evaluations on EMDB1/EMDB2."),
)

SPLIT_EVALUATIONS = ["baseline_evaluation", "global_evaluation"]
OBSERVE = "Observe the {}: a changed file or another EMDB_SMPL_DIR shows as a new data version, and exactly " \
          "what depends on it as stale. emdb-run runs it first."

# a job holds one partitioning (plus unpartitioned assets): the subject-level source has its own
observe_sources_job = dg.define_asset_job(
    "observe_sources", executor_def=dg.in_process_executor,  # hashing files: a step process costs more
    description=OBSERVE.format("body model, the rig, every sequence's raw files and the methods' predictions"),
    selection=dg.AssetSelection.assets(*(s.key for s in (body_model_files, raw_rig_recording, raw_subject_studio,
                                                         raw_sequence, raw_ground_truth, method_predictions))))
observe_subject_sources_job = dg.define_asset_job(
    "observe_subject_sources", executor_def=dg.in_process_executor,
    description=OBSERVE.format("subjects' phone-with-tag recordings"),
    selection=dg.AssetSelection.assets(raw_phone_tag.key))
OBSERVATIONS = (observe_sources_job, observe_subject_sources_job)

nightly_reevaluation_job = dg.define_asset_job(
    "nightly_reevaluation", selection=dg.AssetSelection.assets(method_predictions.key, *SPLIT_EVALUATIONS),
    description="Observe the methods' predictions under EMDB_PREDICTIONS_ROOT, then score them on EMDB1 and "
                "EMDB2 beside our fits (the nightly schedule requests it when the folder changed).")

JOBS = [*(level.job for level in LEVELS), *OBSERVATIONS, nightly_reevaluation_job]
