"""Asset definitions, one module per pipeline step; ``ASSETS`` holds them all."""

import dagster as dg

from emdb_assets.assets import calibration, evaluation, fitting, raw, refinement, release, sources

ASSETS = dg.load_assets_from_modules([sources, raw, calibration, fitting, refinement, evaluation, release])
