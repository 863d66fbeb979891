"""Schedules: the nightly re-evaluation of the dataset-level reports from the current artefacts."""

import dagster as dg

from emdb_assets.jobs import nightly_reevaluation_job

nightly_reevaluation = dg.ScheduleDefinition(
    name="nightly_reevaluation", job=nightly_reevaluation_job, cron_schedule="0 3 * * *", execution_timezone="UTC",
    default_status=dg.DefaultScheduleStatus.STOPPED,
    description="03:00 UTC every night; stopped by default, switch it on in the UI (Automation) or with "
                "`dagster schedule start nightly_reevaluation`.")
