"""Dagster sensors (not the EM sensors of :mod:`emdb_core.sensors`): register the subjects and sequences
that appear under the raw root; evaluate the assets' automation conditions in the daemon."""

import dagster as dg

from emdb_assets.partitions import discovered, sequence_partitions, subject_partitions, unregistered
from emdb_assets.planning import PLAN_TAG
from emdb_assets.resources import CaptureRoots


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


automation_sensor = dg.AutomationConditionSensorDefinition(
    "emdb_automation", target=dg.AssetSelection.all(), minimum_interval_seconds=60,
    run_tags={PLAN_TAG: "emdb_automation"}, default_status=dg.DefaultSensorStatus.STOPPED,
    description="Declarative automation (emdb_assets/automation.py): materialises what follows from new "
                "partitions, changed inputs (the observation schedules see raw changes every quarter hour) and "
                "changed code, as emdb-run would. Stopped by default: switch it on under Automation.")
