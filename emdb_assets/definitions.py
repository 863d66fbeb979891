"""The Dagster code location of emdb-pipeline."""

from __future__ import annotations

import dagster as dg

from emdb_assets.assets import calibration, evaluation, fitting, raw, release, sources
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_assets.schedules import nightly_reevaluation, nightly_reevaluation_job
from emdb_assets.sensors import raw_data_sensor

defs = dg.Definitions(
    assets=dg.load_assets_from_modules([sources, raw, calibration, fitting, evaluation, release]),
    sensors=[raw_data_sensor],
    schedules=[nightly_reevaluation],
    jobs=[nightly_reevaluation_job],
    resources={"roots": CaptureRoots(), "body_model": BodyModelResource()},
)
