"""Jobs: observing the raw sources and the body model, and the nightly re-evaluation."""

import dagster as dg

from emdb_assets.assets.sources import (body_model_files, raw_ground_truth, raw_phone_tag, raw_rig_recording,
                                        raw_sequence, raw_subject_studio)

REPORTS = ["accuracy_report", "baseline_evaluation", "global_evaluation", "dataset_statistics"]
OBSERVE = "Observe the {}: a changed file or another EMDB_SMPL_DIR shows as a new data version, and exactly " \
          "what depends on it as stale. scripts/materialise.sh runs it first."

# a job holds one partitioning (plus unpartitioned assets): the subject-level source has its own
observe_sources_job = dg.define_asset_job(
    "observe_sources", description=OBSERVE.format("body model, the rig and every sequence's raw files"),
    selection=dg.AssetSelection.assets(*(s.key for s in (body_model_files, raw_rig_recording, raw_subject_studio,
                                                         raw_sequence, raw_ground_truth))))
observe_subject_sources_job = dg.define_asset_job(
    "observe_subject_sources", description=OBSERVE.format("subjects' phone-with-tag recordings"),
    selection=dg.AssetSelection.assets(raw_phone_tag.key))

nightly_reevaluation_job = dg.define_asset_job(
    "nightly_reevaluation", selection=dg.AssetSelection.assets(*REPORTS),
    description="Re-run the dataset-level evaluations and statistics (e.g. after new external predictions "
                "arrived under EMDB_PREDICTIONS_ROOT).")
