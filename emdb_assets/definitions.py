"""The Dagster code location of emdb-pipeline.

Every process that loads it (a run, each step process, each Dask worker's step) computes with
``EMDB_BLAS_THREADS`` BLAS/OpenMP threads (default 1) and the ``body_model`` resource's
``torch_threads`` (default 1), whatever threads the machine or the executor would give: steps run
side by side without oversubscribing the cores, and equal inputs give equal bytes on every
executor (numerical libraries reduce in a different order with a different thread count).
"""

import os

import dagster as dg
from threadpoolctl import threadpool_limits

from emdb_assets.assets import ASSETS
from emdb_assets.dagster_sensors import automation_sensor, raw_data_sensor
from emdb_assets.executors import pipeline_executor
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.jobs import JOBS
from emdb_assets.schedules import SCHEDULES

threadpool_limits(int(os.environ.get("EMDB_BLAS_THREADS", "1")))

defs = dg.Definitions(
    assets=ASSETS,
    sensors=[raw_data_sensor, automation_sensor],
    schedules=SCHEDULES,
    jobs=JOBS,
    resources=pipeline_resources(),
    executor=pipeline_executor(),
)


def resolved_job(name: str) -> dg.JobDefinition:
    """The job ``name`` of :data:`defs`; ``emdb-run`` reconstructs its jobs from it in each run's
    process (``dg.build_reconstructable_job``)."""
    return defs.resolve_job_def(name)
