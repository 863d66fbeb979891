"""Which engine runs the steps of a run, chosen from the environment when the code location loads.

``EMDB_EXECUTOR``:

- ``multiprocess`` (default): one process per step on this machine, at most
  ``EMDB_MAX_CONCURRENT`` at a time (default: the number of CPUs); or, with the run config
  :data:`IN_PROCESS` (``execution: config: in_process: true``), every step in the run's own
  process, which ``emdb-run`` chooses for every run but a lone partition's
  (:func:`emdb_assets.planning.steps_in_process`): a step process costs seconds of start, imports
  and resources before its first line of work.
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
IN_PROCESS = {"execution": {"config": {"in_process": True}}}  # the run config of multiprocess's in-process mode


def in_process_config(env: Mapping[str, str] = os.environ) -> dict:
    """The run config that keeps a run's steps in its own process under the executor ``env`` asks
    for: :data:`IN_PROCESS` for ``multiprocess``, nothing for the others (``in_process`` already
    does; ``dask`` spreads steps over its workers, which is what it is for)."""
    return IN_PROCESS if env.get("EMDB_EXECUTOR", "multiprocess") == "multiprocess" else {}


def pipeline_executor(env: Mapping[str, str] = os.environ) -> dg.ExecutorDefinition:
    """The executor that ``env`` asks for (see the module docstring)."""
    kind = env.get("EMDB_EXECUTOR", "multiprocess")
    if kind == "multiprocess":
        limit = int(env.get("EMDB_MAX_CONCURRENT", "0")) or os.cpu_count() or 1
        return dg.multi_or_in_process_executor.configured(
            lambda c: {"in_process": {}} if c["in_process"] else {"multiprocess": {"max_concurrent": limit}},
            config_schema={"in_process": dg.Field(bool, default_value=False)}, name="multiprocess")
    if kind == "in_process":
        return dg.in_process_executor
    if kind == "dask":
        config = {"n_workers": int(env.get("EMDB_DASK_WORKERS", "2")),
                  "max_concurrent": int(env.get("EMDB_MAX_CONCURRENT", "0"))}
        if env.get("EMDB_DASK_ADDRESS"):
            config["address"] = env["EMDB_DASK_ADDRESS"]
        return dask_steps_executor.configured(config, name="dask")
    raise ValueError(f"EMDB_EXECUTOR={kind!r}: expected one of {', '.join(EXECUTORS)}")
