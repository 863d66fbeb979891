"""Which engine runs the steps of a run, chosen from the environment when the code location loads.

``EMDB_EXECUTOR``:

- ``multiprocess`` (default): one process per step on this machine, at most
  ``EMDB_MAX_CONCURRENT`` at a time (default: the number of CPUs).
- ``in_process``: every step in the run's own process (debugging).
- ``dask``: each step is a process on a Dask worker (:mod:`emdb_assets.dask_steps`): the
  scheduler at ``EMDB_DASK_ADDRESS`` (``tcp://host:8786``) if set, else a
  ``distributed.LocalCluster`` on loopback started for the run with ``EMDB_DASK_WORKERS``
  single-threaded worker processes (default 2). Workers load this code location and need the same
  raw and output roots (a shared file system) and a persistent Dagster instance (sqlite on a
  shared disk or PostgreSQL, see ``deploy/``).
"""

import os
from collections.abc import Mapping

import dagster as dg

from emdb_assets.dask_steps import dask_steps_executor

EXECUTORS = ("multiprocess", "in_process", "dask")


def pipeline_executor(env: Mapping[str, str] = os.environ) -> dg.ExecutorDefinition:
    """The executor that ``env`` asks for (see the module docstring)."""
    kind = env.get("EMDB_EXECUTOR", "multiprocess")
    if kind == "multiprocess":
        limit = int(env.get("EMDB_MAX_CONCURRENT", "0")) or os.cpu_count() or 1
        return dg.multiprocess_executor.configured({"max_concurrent": limit}, name="multiprocess")
    if kind == "in_process":
        return dg.in_process_executor
    if kind == "dask":
        config = {"n_workers": int(env.get("EMDB_DASK_WORKERS", "2")),
                  "max_concurrent": int(env.get("EMDB_MAX_CONCURRENT", "0"))}
        if env.get("EMDB_DASK_ADDRESS"):
            config["address"] = env["EMDB_DASK_ADDRESS"]
        return dask_steps_executor.configured(config, name="dask")
    raise ValueError(f"EMDB_EXECUTOR={kind!r}: expected one of {', '.join(EXECUTORS)}")
