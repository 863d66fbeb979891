"""Schedules: the nightly re-evaluation of the dataset-level reports from the current artefacts."""

import dagster as dg

REPORTS = ["accuracy_report", "baseline_evaluation", "global_evaluation", "dataset_statistics"]

nightly_reevaluation_job = dg.define_asset_job(
    "nightly_reevaluation", selection=dg.AssetSelection.assets(*REPORTS),
    description="Re-run the dataset-level evaluations and statistics (e.g. after new external predictions "
                "arrived under EMDB_PREDICTIONS_ROOT).")

nightly_reevaluation = dg.ScheduleDefinition(
    name="nightly_reevaluation", job=nightly_reevaluation_job, cron_schedule="0 3 * * *", execution_timezone="UTC",
    default_status=dg.DefaultScheduleStatus.STOPPED,
    description="03:00 UTC every night; stopped by default, switch it on in the UI (Automation) or with "
                "`dagster schedule start nightly_reevaluation`.")
