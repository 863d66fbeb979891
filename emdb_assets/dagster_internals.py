"""Every name the project takes from Dagster's private modules (``dagster._…``), in one place.

Dagster exports no public equivalent of these; each is used as its own docstring in Dagster's
source describes, checked against Dagster :data:`CHECKED_AGAINST` (the version ``pyproject.toml``
pins). ``tests/unit/test_dagster_internals.py`` fails on any other installed version, so an upgrade
starts here: check each name below against the new version's source, then set the version.

- ``DATA_VERSION_TAG``: the tag under which a materialisation or observation records its data
  version (:mod:`emdb_assets.data_versions`).
- ``AssetGraph``, ``AssetGraphView``, ``TemporalContext``, ``CachingStaleStatusResolver``,
  ``StaleStatus``: the stale status of an asset partition as the UI shows it, for the run plan
  (:mod:`emdb_assets.planning`).
- ``StepDelegatingExecutor``, ``StepHandler``, ``StepHandlerContext``, ``CheckStepHealthResult``,
  ``RetryMode``, ``DagsterEvent``, ``EngineEventData``: the step-delegating executor interface
  the Dask executor implements (:mod:`emdb_assets.dask_steps`), as Dagster's own k8s and Docker
  executors do.
- ``GRPC_INFO_TAG``, ``CheckRunHealthResult``, ``WorkerStatus``: the run tag naming a run's code
  server and the answer a run launcher gives run monitoring (:mod:`emdb_assets.run_launcher`).
- ``is_valid_cron_string``: whether a schedule would take a cron string, to refuse a bad
  ``EMDB_OBSERVATION_CRON`` in one line (:mod:`emdb_assets.settings`).
"""

from __future__ import annotations

from dagster._core.asset_graph_view.asset_graph_view import AssetGraphView
from dagster._core.definitions.assets.graph.asset_graph import AssetGraph
from dagster._core.definitions.data_version import DATA_VERSION_TAG, CachingStaleStatusResolver, StaleStatus
from dagster._core.definitions.temporal_context import TemporalContext
from dagster._core.events import DagsterEvent, EngineEventData
from dagster._core.execution.retries import RetryMode
from dagster._core.executor.step_delegating import (
    CheckStepHealthResult,
    StepDelegatingExecutor,
    StepHandler,
    StepHandlerContext,
)
from dagster._core.launcher.base import CheckRunHealthResult, WorkerStatus
from dagster._core.storage.tags import GRPC_INFO_TAG
from dagster._utils.schedules import is_valid_cron_string

CHECKED_AGAINST = "1.13.27"

__all__ = ["DATA_VERSION_TAG", "GRPC_INFO_TAG", "AssetGraph", "AssetGraphView", "CachingStaleStatusResolver",
           "CheckRunHealthResult", "CheckStepHealthResult", "DagsterEvent", "EngineEventData", "RetryMode",
           "StaleStatus", "StepDelegatingExecutor", "StepHandler", "StepHandlerContext", "TemporalContext",
           "WorkerStatus", "is_valid_cron_string"]
