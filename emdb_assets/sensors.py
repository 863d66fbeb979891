"""Sensors: register the subjects and sequences that appear under the raw root."""

import dagster as dg

from emdb_assets.partitions import discovered, register
from emdb_assets.resources import CaptureRoots


@dg.sensor(minimum_interval_seconds=60, default_status=dg.DefaultSensorStatus.RUNNING)
def raw_data_sensor(context: dg.SensorEvaluationContext, roots: CaptureRoots) -> dg.SkipReason:
    """Adds a partition for every new subject and sequence folder of the raw root; folders whose
    names are not valid keys are reported, not registered."""
    subjects, sequences = register(context.instance, roots.raw)
    rejected = discovered(roots.raw)[2]
    if rejected:
        context.log.warning(f"not registered, names outside the key patterns: {rejected}")
    return dg.SkipReason(f"registered {len(subjects)} new subjects and {len(sequences)} new sequences"
                         + (f"; rejected {rejected}" if rejected else ""))
