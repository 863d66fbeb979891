"""Which engine runs the steps of a run, chosen from the environment when the code location loads.

``EMDB_EXECUTOR``:

- ``multiprocess`` (default): by default every step in the run's own process (run config
  ``execution: config: in_process: true``), as many runs side by side as the run queue allows
  (``dagster_home/dagster.yaml``: the cores); with ``in_process: false``, one process per step on
  this machine, at most ``EMDB_MAX_CONCURRENT`` at a time (default: the number of CPUs), which
  ``emdb-run`` chooses for a lone partition's run only
  (:func:`emdb_assets.planning.steps_in_process`): a step process costs seconds of start, imports
  and resources before its first line of work, so whole partitions side by side fill the cores
  sooner. Runs launched by the UI, the automation sensor and the schedule take the default.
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


def steps_config(in_process: bool, env: Mapping[str, str] = os.environ) -> dict:
    """The run config that puts a run's steps in its own process (``in_process``) or in a process
    each, under the executor ``env`` asks for: ``multiprocess`` chooses; the others have one way
    (``in_process`` keeps them, ``dask`` spreads them over its workers, which is what it is for)."""
    if env.get("EMDB_EXECUTOR", "multiprocess") != "multiprocess":
        return {}
    return {"execution": {"config": {"in_process": in_process}}}


def pipeline_executor(env: Mapping[str, str] = os.environ) -> dg.ExecutorDefinition:
    """The executor that ``env`` asks for (see the module docstring)."""
    kind = env.get("EMDB_EXECUTOR", "multiprocess")
    if kind == "multiprocess":
        limit = int(env.get("EMDB_MAX_CONCURRENT", "0")) or os.cpu_count() or 1
        return dg.multi_or_in_process_executor.configured(
            lambda c: {"in_process": {}} if c["in_process"] else {"multiprocess": {"max_concurrent": limit}},
            config_schema={"in_process": dg.Field(bool, default_value=True)}, name="multiprocess")
    if kind == "in_process":
        return dg.in_process_executor
    if kind == "dask":
        config = {"n_workers": int(env.get("EMDB_DASK_WORKERS", "2")),
                  "max_concurrent": int(env.get("EMDB_MAX_CONCURRENT", "0"))}
        if env.get("EMDB_DASK_ADDRESS"):
            config["address"] = env["EMDB_DASK_ADDRESS"]
        return dask_steps_executor.configured(config, name="dask")
    raise ValueError(f"EMDB_EXECUTOR={kind!r}: expected one of {', '.join(EXECUTORS)}")
