"""Asset definitions, one module per asset group, in pipeline order; ``ASSETS`` holds them all."""

import dagster as dg

from emdb_assets.assets import calibration, evaluation, ingest, raw, release, sync
from emdb_assets.assets.fitting import refinement, stages

ASSETS = dg.load_assets_from_modules([raw, ingest, calibration, sync, stages, refinement, evaluation, release])
