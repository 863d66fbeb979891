"""Schedules: the raw sources observed every quarter hour, and at night the EMDB1/EMDB2 evaluations
of the external methods' predictions when there are new ones.

Observation (:func:`observation_schedule`, every quarter hour or ``EMDB_OBSERVATION_CRON``):
one run of each observation job per tick, each run observing every partition (an observation run
per partition would be ~90 runs a tick at EMDB's size, against a run queue of two). On by default,
as ``raw_data_sensor`` is: it only reads the raw root (the fingerprint cache makes a tick cost
seconds), and it keeps the UI's stale status and the automation sensor up to date with the raw
files.

Re-evaluation: everything else follows its inputs by itself (the run plan, eager automation); what
changes without the pipeline noticing is the predictions folder, where people drop their methods'
results. The schedule fingerprints it (:func:`emdb_assets.assets.raw.predictions_version`, cached
per file, so a tick costs a folder listing) and compares it with what both split evaluations last
*scored* (their ``predictions`` metadata): a folder they have not scored gets a run, which observes
it and scores it (``nightly_reevaluation``), again the next night if that run failed; a scored
one, one being scored, or a capture not yet released, a skipped tick that says why."""

from __future__ import annotations

import dagster as dg

from emdb_assets.assets.raw import predictions_version
from emdb_assets.jobs import OBSERVATIONS, SPLIT_EVALUATIONS, nightly_reevaluation_job
from emdb_assets.resources import CaptureRoots
from emdb_assets.settings import SETTINGS

RELEASE = dg.AssetKey("emdb_release")  # what the split evaluations score the predictions against
PREDICTIONS_TAG = "emdb/predictions"
IN_FLIGHT = [dg.DagsterRunStatus.QUEUED, dg.DagsterRunStatus.NOT_STARTED, dg.DagsterRunStatus.STARTING,
             dg.DagsterRunStatus.STARTED]


def in_flight(instance: dg.DagsterInstance, job: str, tags: dict[str, str] | None = None) -> bool:
    """Whether a run of ``job`` (with ``tags``) is queued or running."""
    return bool(instance.get_run_records(dg.RunsFilter(job_name=job, statuses=IN_FLIGHT, tags=tags or {}), limit=1))


def observation_schedule(job: dg.UnresolvedAssetJobDefinition) -> dg.ScheduleDefinition:
    """Every quarter hour, one run of the observation ``job``; a tick while the last one still
    runs (a slow raw root) is skipped rather than queued behind it."""

    @dg.schedule(name=f"{job.name}_schedule", job=job, cron_schedule=SETTINGS.observation_cron,
                 execution_timezone="UTC", default_status=dg.DefaultScheduleStatus.RUNNING,
                 description=f"{job.description} On EMDB_OBSERVATION_CRON: one run, every partition.")
    def _observe(context: dg.ScheduleEvaluationContext) -> dg.RunRequest | dg.SkipReason:
        if in_flight(context.instance, job.name):
            return dg.SkipReason(f"the previous {job.name} run is still in flight")
        return dg.RunRequest()

    return _observe


def scored_version(instance: dg.DagsterInstance) -> str | None:
    """The predictions version both split evaluations last scored (``None``: they differ or never did)."""
    versions = set()
    for name in SPLIT_EVALUATIONS:
        records = instance.fetch_materializations(dg.AssetKey(name), limit=1).records
        scored = records[0].asset_materialization.metadata.get("predictions") if records else None
        versions.add(scored.value if scored is not None else None)
    return versions.pop() if len(versions) == 1 else None


@dg.schedule(job=nightly_reevaluation_job, cron_schedule="0 3 * * *", execution_timezone="UTC",
             default_status=dg.DefaultScheduleStatus.STOPPED)
def nightly_reevaluation(context: dg.ScheduleEvaluationContext, roots: CaptureRoots
                         ) -> dg.RunRequest | dg.SkipReason:
    """03:00 UTC: a run of ``nightly_reevaluation`` when the predictions under
    ``EMDB_PREDICTIONS_ROOT`` are not the ones the split evaluations last scored (see the module).
    Stopped by default; switch it on in the UI (Automation) or with
    ``dagster schedule start nightly_reevaluation``."""
    version = predictions_version(roots)
    if version == scored_version(context.instance):
        return dg.SkipReason(f"the predictions under {roots.predictions} are scored already")
    tags = {PREDICTIONS_TAG: version[:16]}  # a tag value is short; 16 hex digits tell folders apart
    if in_flight(context.instance, nightly_reevaluation_job.name, tags):
        return dg.SkipReason(f"the predictions under {roots.predictions} are being scored")
    if not context.instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=RELEASE), limit=1).records:
        return dg.SkipReason(f"new predictions under {roots.predictions}, but no release to score them on yet "
                             "(the dataset level of emdb-run evaluates them)")
    return dg.RunRequest(tags=tags)


SCHEDULES = [*(observation_schedule(job) for job in OBSERVATIONS), nightly_reevaluation]
