"""Asset definitions, one module per asset group, in pipeline order; ``ASSETS`` holds them all."""

import dagster as dg

from emdb_assets.assets import calibration, evaluation, ingest, raw, release, sync
from emdb_assets.assets.fitting import refinement, stages

# the refinement module defines both refinements; only the chosen one and EMP built on it are loaded
# (the modules that import them list them too: each key is taken once)
_loaded = dg.load_assets_from_modules([raw, ingest, calibration, sync, stages, evaluation, release])
_keys = {k for a in _loaded for k in (a.keys if isinstance(a, dg.AssetsDefinition) else {a.key})}
ASSETS = [*_loaded, *(a for a in refinement.REFINEMENT_ASSETS if a.key not in _keys)]
