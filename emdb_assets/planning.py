"""The run plan: what each level's job (:mod:`emdb_assets.jobs`) still has to do, by Dagster's own
state, and the run config its runs get, for ``emdb-run`` (:mod:`emdb_assets.emdb_run`). In the
daemon, declarative automation (:mod:`emdb_assets.automation`) follows the same stale status.

For every partition of a level, the plan selects the job's assets that have no materialisation (a
crash, a kill, a full disk), those Dagster calls stale (changed code, raw files or body model, as
the latest observation of the sources shows) and everything of the job downstream of either. What
was materialised is kept: its artefacts are whole (written atomically, validated on read) and its
materialisation is recorded only after the write. So a second ``emdb-run`` after a kill does only
the rest, and after switching ``EMDB_SMPL_DIR`` exactly what poses a body.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime

import dagster as dg

from emdb_assets.dagster_internals import (
    AssetGraph,
    AssetGraphView,
    CachingStaleStatusResolver,
    StaleStatus,
    TemporalContext,
)
from emdb_assets.executors import steps_config
from emdb_assets.fit_checks import recorded_checks
from emdb_assets.jobs import Level

PLAN_TAG = "emdb/run_plan"  # tags the runs the plan launched, with who launched them


@dataclass(frozen=True)
class PlannedRun:
    """One run of a job (a level's, or an observation): its partition (``None`` when
    unpartitioned) and assets (none: all of the job's)."""

    job: str
    partition: str | None
    assets: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.job}{' ' + self.partition if self.partition else ''}"


def _downstream(graph: AssetGraph, roots: set[dg.AssetKey]) -> set[dg.AssetKey]:
    """``roots`` and every asset downstream of one of them."""
    seen, frontier = set(roots), list(roots)
    while frontier:
        for child in graph.get(frontier.pop()).child_keys:
            if child not in seen:
                seen.add(child)
                frontier.append(child)
    return seen


def outdated_assets(instance: dg.DagsterInstance, graph: AssetGraph, assets: Sequence[dg.AssetKey],
                    partition: str | None) -> list[dg.AssetKey]:
    """The keys of ``assets`` missing or stale for ``partition``, with every key of ``assets``
    downstream of one of them (in the order of ``assets``)."""
    view = AssetGraphView(temporal_context=TemporalContext(effective_dt=datetime.now(UTC), last_event_id=None),
                          instance=instance, asset_graph=graph)
    resolver = CachingStaleStatusResolver(instance=instance, asset_graph=graph, loading_context=view)
    todo = _downstream(graph, {k for k in assets
                               if resolver.get_status(k, partition) in (StaleStatus.MISSING, StaleStatus.STALE)})
    return [k for k in assets if k in todo]


Accepts = Callable[[str | None, str, str], bool]  # (partition, asset, check): accepted as a false alarm?


@dataclass(frozen=True)
class Blocked:
    """A partition a level does not run: ``asset``'s latest materialisation failed the blocking
    ``checks``, and nothing of the level downstream of it runs until they pass or are accepted."""

    partition: str | None
    asset: str
    checks: tuple[str, ...]
    asset_partition: str | None  # the asset's own (None: unpartitioned, as the rig's), which an override names

    def __str__(self) -> str:
        where = f"{self.asset_partition}:" if self.asset_partition else ""
        return (f"{self.partition or 'the dataset'} is blocked: {self.asset} failed {', '.join(self.checks)} "
                f"(a false alarm? EMDB_ACCEPT_CHECKS={','.join(f'{where}{self.asset}:{c}' for c in self.checks)})")


def failed_checks(instance: dg.DagsterInstance, graph: AssetGraph, partitions: dg.PartitionsDefinition | None,
                  partition: str | None) -> dict[dg.AssetKey, tuple[str, ...]]:
    """The assets with blocking checks whose latest materialisation for ``partition`` (for an
    unpartitioned asset: its only one) failed some (:func:`~emdb_assets.fit_checks.recorded_checks`)."""
    failed = {}
    for key in {check.asset_key for check in graph.asset_check_keys if graph.get_check_spec(check).blocking}:
        own = graph.get(key).partitions_def
        if own is not None and (own != partitions or partition is None):
            continue
        checks = recorded_checks(instance, key, partition if own is not None else None)[0]
        if checks:
            failed[key] = checks
    return failed


def level_runs(instance: dg.DagsterInstance, repo: dg.RepositoryDefinition, level: Level, force: bool = False,
               accepts: Accepts = lambda *_: False) -> tuple[list[PlannedRun], list[Blocked]]:
    """The runs ``level`` still needs, one per partition with something to do (every partition
    with all of the job's assets when ``force``), and the partitions it leaves blocked.

    A failed blocking check holds beyond the run it failed in: an asset whose latest
    materialisation failed one that ``accepts`` does not accept, and is not itself to run again,
    blocks what the level holds downstream of it. One whose failures are all accepted now runs
    again, with what follows it, so its check records the acceptance that the release reads."""
    graph = repo.asset_graph
    order = {k: i for i, k in enumerate(graph.toposorted_asset_keys)}
    keys = sorted(repo.get_job(level.name).asset_layer.executable_asset_keys, key=order.__getitem__)
    partitions = [None] if level.partitions is None else instance.get_dynamic_partitions(level.partitions.name)
    runs, blocked = [], []
    for partition in partitions:
        todo = set(keys if force else outdated_assets(instance, graph, keys, partition))
        failed = failed_checks(instance, graph, level.partitions, partition)
        name = {k: k.to_user_string() for k in failed}
        own = {k: partition if graph.get(k).partitions_def is not None else None for k in failed}
        cleared = {k for k, checks in failed.items() if all(accepts(own[k], name[k], c) for c in checks)}
        todo |= _downstream(graph, cleared & set(keys)) & set(keys)
        blockers = sorted((k for k in failed.keys() - cleared - todo if (_downstream(graph, {k}) - {k}) & set(keys)),
                          key=order.__getitem__)
        for k in blockers:
            blocked.append(Blocked(partition, name[k], failed[k], own[k]))
            todo -= _downstream(graph, {k})
        if todo:
            runs.append(PlannedRun(level.name, partition, tuple(k.to_user_string() for k in keys if k in todo)))
    return runs, blocked


def run_tags(run: PlannedRun, launched_by: str) -> dict[str, str]:
    """The tags of a planned run: its partition and who planned it."""
    return {PLAN_TAG: launched_by, **({"dagster/partition": run.partition} if run.partition else {})}


def steps_in_process(runs: list[PlannedRun]) -> bool:
    """Whether a level's ``runs`` each run their steps in their own process: yes, unless the level
    is one sequence's or subject's run alone. Partitions side by side fill the cores and no step
    pays a process start (seconds of imports and resources each); an unpartitioned level is a short
    chain. A lone partition spreads its steps over the executor's processes: stage 2 beside its
    ablations, stage 3's chunks side by side."""
    return len(runs) > 1 or runs[0].partition is None


def run_config(runs: list[PlannedRun], env: Mapping[str, str] = os.environ) -> dict:
    """The run config of a level's ``runs``: their steps in each run's process where
    :func:`steps_in_process`, else a process each (:func:`emdb_assets.executors.steps_config`)."""
    return steps_config(not runs or steps_in_process(runs), env)
