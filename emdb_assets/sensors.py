"""Sensors: register the subjects and sequences that appear under the raw root."""

import dagster as dg

from emdb_assets.partitions import register
from emdb_assets.resources import CaptureRoots


@dg.sensor(minimum_interval_seconds=60, default_status=dg.DefaultSensorStatus.RUNNING)
def raw_data_sensor(context: dg.SensorEvaluationContext, roots: CaptureRoots) -> dg.SkipReason:
    """Adds a partition for every new subject and sequence folder of the raw root."""
    subjects, sequences = register(context.instance, roots.raw)
    return dg.SkipReason(f"registered {len(subjects)} new subjects and {len(sequences)} new sequences")
