"""The Dagster code location of emdb-pipeline."""

from __future__ import annotations

import dagster as dg

from emdb_assets.assets import raw
from emdb_assets.resources import BodyModelResource, CaptureRoots

defs = dg.Definitions(
    assets=dg.load_assets_from_modules([raw]),
    resources={"roots": CaptureRoots(), "body_model": BodyModelResource()},
)
