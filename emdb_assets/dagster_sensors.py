"""Dagster sensors (not the EM sensors of :mod:`emdb_core.sensors`): register the subjects and sequences
that appear under the raw root; run the run plan in the daemon."""

import dagster as dg

from emdb_assets.jobs import LEVELS, OBSERVATIONS
from emdb_assets.partitions import discovered, sequence_partitions, subject_partitions, unregistered
from emdb_assets.planning import PLAN_TAG, PlannedRun, level_runs, partition_tags, run_config, run_tags
from emdb_assets.resources import CaptureRoots

SENSOR = "run_plan_sensor"


@dg.sensor(minimum_interval_seconds=60, default_status=dg.DefaultSensorStatus.RUNNING)
def raw_data_sensor(context: dg.SensorEvaluationContext, roots: CaptureRoots) -> dg.SensorResult:
    """Requests a partition for every new subject and sequence folder of the raw root, so each tick
    records what it added; folders whose names are not valid keys are reported, not registered."""
    subjects, sequences = unregistered(context.instance, roots.raw)
    rejected = discovered(roots.raw)[2]
    if rejected:
        context.log.warning(f"not registered, names outside the key patterns: {rejected}")
    requests = [definition.build_add_request(keys) for definition, keys in
                ((subject_partitions, subjects), (sequence_partitions, sequences)) if keys]
    if requests:
        return dg.SensorResult(dynamic_partitions_requests=requests)
    return dg.SensorResult(skip_reason="no new subjects or sequences" + (f"; rejected {rejected}" if rejected else ""))


IN_FLIGHT = [dg.DagsterRunStatus.QUEUED, dg.DagsterRunStatus.NOT_STARTED, dg.DagsterRunStatus.STARTING,
             dg.DagsterRunStatus.STARTED]


def _failed_last_time(instance: dg.DagsterInstance, run: PlannedRun) -> bool:
    """Whether the latest run of ``run``'s level and partition failed."""
    tags = {"emdb/level": run.job, **partition_tags(run)}
    latest = instance.get_runs(dg.RunsFilter(tags=tags), limit=1)
    return bool(latest) and latest[0].status == dg.DagsterRunStatus.FAILURE


@dg.sensor(jobs=[*(level.job for level in LEVELS), *OBSERVATIONS], minimum_interval_seconds=120,
           default_status=dg.DefaultSensorStatus.STOPPED)
def run_plan_sensor(context: dg.SensorEvaluationContext) -> dg.SensorResult | dg.SkipReason:
    """``emdb-run`` in the daemon: once the runs it requested have finished, it requests the
    observation of the sources, and on its next tick the runs of the first level that has work
    left (:mod:`emdb_assets.planning`), with the run config ``emdb-run`` gives them. A partition whose
    latest run of the level failed is not retried: the level waits for a person to look (rerun it
    from the UI). Stopped by default."""
    in_flight = context.instance.get_runs_count(dg.RunsFilter(tags={PLAN_TAG: SENSOR}, statuses=IN_FLIGHT))
    if in_flight:
        return dg.SkipReason(f"{in_flight} planned run(s) in flight")
    if context.cursor != "observed":
        return dg.SensorResult(run_requests=[dg.RunRequest(job_name=job.name, tags={PLAN_TAG: SENSOR})
                                             for job in OBSERVATIONS], cursor="observed")
    for level in LEVELS:
        runs = level_runs(context.instance, context.repository_def, level)
        if not runs:
            continue
        failed = [str(r) for r in runs if _failed_last_time(context.instance, r)]
        if failed:
            return dg.SensorResult(skip_reason=f"{', '.join(failed)} failed last time; rerun from the UI",
                                   cursor="planned")
        config = run_config(runs)
        return dg.SensorResult(cursor="planned", run_requests=[
            dg.RunRequest(job_name=level.name, partition_key=r.partition, tags=run_tags(r, SENSOR), run_config=config,
                          asset_selection=[dg.AssetKey.from_user_string(a) for a in r.assets]) for r in runs])
    return dg.SensorResult(skip_reason="every level is up to date", cursor="planned")
