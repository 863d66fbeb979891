"""Schedules: at night, the EMDB1/EMDB2 evaluations of the external methods' predictions, when
there are new ones.

Everything else follows its inputs by itself (the run plan, eager automation): what changes without
the pipeline noticing is the predictions folder, where people drop their methods' results. The
schedule fingerprints it (:func:`emdb_assets.assets.raw.predictions_version`, cached per file, so
a tick costs a folder listing) and compares it with the latest observation of
``method_predictions``: only a changed folder gets a run, which observes it and scores it
(``nightly_reevaluation``); an unchanged one, or a capture not yet released, a skipped tick that
says why."""

import dagster as dg

from emdb_assets.assets.raw import method_predictions, predictions_version
from emdb_assets.jobs import nightly_reevaluation_job
from emdb_assets.resources import CaptureRoots

RELEASE = dg.AssetKey("emdb_release")  # what the split evaluations score the predictions against


def observed_version(instance: dg.DagsterInstance, key: dg.AssetKey) -> str | None:
    """The data version of the latest observation of the source ``key`` (``None``: never observed)."""
    records = instance.fetch_observations(dg.AssetRecordsFilter(asset_key=key), limit=1).records
    return records[0].asset_observation.data_version if records else None


@dg.schedule(job=nightly_reevaluation_job, cron_schedule="0 3 * * *", execution_timezone="UTC",
             default_status=dg.DefaultScheduleStatus.STOPPED)
def nightly_reevaluation(context: dg.ScheduleEvaluationContext, roots: CaptureRoots
                         ) -> dg.RunRequest | dg.SkipReason:
    """03:00 UTC: a run of ``nightly_reevaluation`` when the predictions under
    ``EMDB_PREDICTIONS_ROOT`` changed since their last observation (once per folder content: the
    run key is its fingerprint). Stopped by default; switch it on in the UI (Automation) or with
    ``dagster schedule start nightly_reevaluation``."""
    version = predictions_version(roots)
    if version == observed_version(context.instance, method_predictions.key):
        return dg.SkipReason(f"no new predictions under {roots.predictions} since their last observation")
    if not context.instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=RELEASE), limit=1).records:
        return dg.SkipReason(f"new predictions under {roots.predictions}, but no release to score them on yet "
                             "(the dataset level of emdb-run evaluates them)")
    return dg.RunRequest(run_key=f"predictions-{version}", tags={"emdb/predictions": version[:16]})
