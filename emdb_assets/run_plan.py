"""The run plan: what each level's job (:mod:`emdb_assets.jobs`) still has to do, by Dagster's own
state, and ``emdb-run``, which does it.

For every partition of a level, the plan selects the job's assets that have no materialisation (a
crash, a kill, a full disk), those Dagster calls stale (changed code, raw files or body model, as
the latest observation of the sources shows) and everything of the job downstream of either. What
was materialised is kept: its artefacts are whole (written atomically, validated on read) and its
materialisation is recorded only after the write. So a second ``emdb-run`` after a kill does only
the rest, and after switching ``EMDB_SMPL_DIR`` exactly what poses a body.

The same plan drives ``run_plan_sensor`` (:mod:`emdb_assets.sensors`) in the daemon.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import dagster as dg
from dagster._core.asset_graph_view.asset_graph_view import AssetGraphView
from dagster._core.definitions.assets.graph.asset_graph import AssetGraph
from dagster._core.definitions.data_version import CachingStaleStatusResolver, StaleStatus
from dagster._core.definitions.reconstruct import ReconstructableRepository
from dagster._core.definitions.temporal_context import TemporalContext
from dagster._time import get_current_datetime

from emdb_assets.executors import in_process_config
from emdb_assets.jobs import LEVELS, OBSERVATIONS, Level
from emdb_assets.partitions import register
from emdb_assets.resources import CaptureRoots
from emdb_assets.setup_check import setup_problem
from emdb_core.body.model import SMPL_DIR_ENV

PLAN_TAG = "emdb/run_plan"  # tags the runs the plan launched, with who launched them
DEFINITIONS = ("emdb_assets.definitions", "defs")


@dataclass(frozen=True)
class PlannedRun:
    """One run of a job (a level's, or an observation): its partition (``None`` when
    unpartitioned) and assets (none: all of the job's)."""

    job: str
    partition: str | None
    assets: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.job}{' ' + self.partition if self.partition else ''}"


def outdated_assets(instance: dg.DagsterInstance, graph: AssetGraph, assets: Sequence[dg.AssetKey],
                    partition: str | None) -> list[dg.AssetKey]:
    """The keys of ``assets`` missing or stale for ``partition``, with every key of ``assets``
    downstream of one of them (in the order of ``assets``)."""
    view = AssetGraphView(temporal_context=TemporalContext(effective_dt=get_current_datetime(), last_event_id=None),
                          instance=instance, asset_graph=graph)
    resolver = CachingStaleStatusResolver(instance=instance, asset_graph=graph, loading_context=view)
    keys = set(assets)
    todo = {k for k in keys if resolver.get_status(k, partition) in (StaleStatus.MISSING, StaleStatus.STALE)}
    frontier = list(todo)
    while frontier:
        for child in graph.get(frontier.pop()).child_keys:
            if child in keys and child not in todo:
                todo.add(child)
                frontier.append(child)
    return [k for k in assets if k in todo]


def level_runs(instance: dg.DagsterInstance, repo: dg.RepositoryDefinition, level: Level, force: bool = False
               ) -> list[PlannedRun]:
    """The runs ``level`` still needs, one per partition with something to do (every partition
    with all of the job's assets when ``force``)."""
    graph = repo.asset_graph
    order = {k: i for i, k in enumerate(graph.toposorted_asset_keys)}
    keys = sorted(repo.get_job(level.name).asset_layer.executable_asset_keys, key=order.__getitem__)
    partitions = [None] if level.partitions is None else instance.get_dynamic_partitions(level.partitions.name)
    runs = []
    for partition in partitions:
        todo = keys if force else outdated_assets(instance, graph, keys, partition)
        if todo:
            runs.append(PlannedRun(level.name, partition, tuple(k.to_user_string() for k in todo)))
    return runs


def partition_tags(run: PlannedRun) -> dict[str, str]:
    """Dagster's partition tag of ``run`` (none when unpartitioned)."""
    return {"dagster/partition": run.partition} if run.partition else {}


def run_tags(run: PlannedRun, launched_by: str) -> dict[str, str]:
    """The tags of a planned run: its partition and who planned it."""
    return {PLAN_TAG: launched_by, **partition_tags(run)}


def execute(run: PlannedRun, run_config: dict | None = None) -> tuple[bool, str]:
    """Execute ``run`` with ``run_config`` in this process as Dagster's CLI does (the job's
    executor runs the steps) on the instance of ``DAGSTER_HOME``; returns success and the run id."""
    job = ReconstructableRepository.for_module(*DEFINITIONS, working_directory=os.getcwd()) \
        .get_reconstructable_job(run.job)
    with dg.DagsterInstance.get() as instance:
        selection = [dg.AssetKey.from_user_string(a) for a in run.assets]
        with dg.execute_job(job, instance, run_config=run_config, tags=run_tags(run, "emdb-run"),
                            asset_selection=selection or None, raise_on_error=False) as result:
            return result.success, result.run_id


def steps_in_process(runs: list[PlannedRun]) -> bool:
    """Whether a level's ``runs`` each run their steps in their own process
    (:func:`emdb_assets.executors.in_process_config`): yes, unless the level is one sequence's or
    subject's run alone. Partitions side by side fill the cores and no step pays a process start
    (seconds of imports and resources each); an unpartitioned level is a short chain. A lone
    partition spreads its steps over the executor's processes: stage 2 beside its ablations,
    stage 3's chunks side by side."""
    return len(runs) > 1 or runs[0].partition is None


def _execute_all(runs: list[PlannedRun], parallel: int) -> list[PlannedRun]:
    """Execute ``runs``, ``parallel`` at a time in processes of their own (one at a time: in this
    process); returns the failed ones."""
    start = time.monotonic()
    config = in_process_config() if steps_in_process(runs) else {}

    def finished(run: PlannedRun, ok: bool, run_id: str) -> bool:
        print(f"emdb-run: {run}: {'done' if ok else 'FAILED'} after {time.monotonic() - start:.0f} s (run {run_id})",
              flush=True)
        if not ok:
            for line in failed_checks(run_id, run.partition):
                print(f"emdb-run: {run}: {line}", flush=True)
        return ok

    for run in runs:
        print(f"emdb-run: {run}: {', '.join(run.assets)}", flush=True)
    if parallel <= 1 or len(runs) <= 1:
        return [run for run in runs if not finished(run, *execute(run, config))]
    with ProcessPoolExecutor(max_workers=parallel, mp_context=get_context("spawn")) as pool:
        futures = [(run, pool.submit(execute, run, config)) for run in runs]
        return [run for run, future in futures if not finished(run, *future.result())]


def failed_checks(run_id: str, partition: str | None) -> list[str]:
    """One line per blocking check that failed in run ``run_id`` (of ``partition``): the asset, the
    check, its reason and the ``EMDB_ACCEPT_CHECKS`` entry that would accept it as a false alarm."""
    with dg.DagsterInstance.get() as instance:
        events = instance.all_logs(run_id, of_type=dg.DagsterEventType.ASSET_CHECK_EVALUATION)
    lines = []
    for record in events:
        evaluation = record.dagster_event.event_specific_data
        if evaluation.passed or evaluation.severity != dg.AssetCheckSeverity.ERROR:
            continue
        asset = evaluation.asset_key.to_user_string()
        reason = evaluation.metadata.get("reason")
        where = f"{partition}:" if partition else ""
        lines.append(f"check {asset} {evaluation.check_name} failed: {reason.value if reason else 'see the UI'} "
                     f"(a false alarm? EMDB_ACCEPT_CHECKS={where}{asset}:{evaluation.check_name})")
    return lines


def observe_sources() -> None:
    """Observe the raw sources and the body model (jobs ``observe_sources``, ``observe_subject_sources``)."""
    for job in OBSERVATIONS:
        ok, run_id = execute(PlannedRun(job.name, None, ()))
        if not ok:
            raise SystemExit(f"emdb-run: observing the sources failed (run {run_id}); see scripts/ui.sh")


def run_levels(levels: Iterable[Level], force: bool, parallel: int) -> int:
    """Plan and execute ``levels`` in order; stops after a level with a failed run. Returns the
    number of failed runs."""
    from emdb_assets.definitions import defs

    for level in levels:
        with dg.DagsterInstance.get() as instance:
            runs = level_runs(instance, defs.get_repository_def(), level, force)
        if not runs:
            print(f"emdb-run: {level.name}: up to date", flush=True)
            continue
        failed = _execute_all(runs, parallel)
        if failed:
            print(f"emdb-run: {len(failed)} run(s) of level {level.name} failed: {', '.join(map(str, failed))}; "
                  "the later levels did not run (see the runs in scripts/ui.sh)", file=sys.stderr)
            return len(failed)
    return 0


def main(argv: list[str] | None = None) -> None:
    """``emdb-run``: the whole pipeline, or the named levels, by the jobs of the run plan. Checks
    the set-up, registers the raw root's subjects and sequences, observes the sources, then runs
    each level's job for the partitions that still need it, with only what they need. The roots
    and the body model come from the environment, as for every step: ``EMDB_RAW_ROOT``,
    ``EMDB_OUTPUT_ROOT``, ``EMDB_GT_ROOT``, ``EMDB_SMPL_DIR``, ``EMDB_EXECUTOR``, ``DAGSTER_HOME``."""
    names = [level.name for level in LEVELS]
    ap = argparse.ArgumentParser(description=main.__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("levels", nargs="*", metavar="LEVEL", help=f"levels to run, in this order: {' '.join(names)} "
                    "(default: all)")
    ap.add_argument("--force", action="store_true", help="rematerialise every asset of the levels")
    ap.add_argument("--parallel", type=int, default=int(os.environ.get("EMDB_PARALLEL", "0")) or os.cpu_count(),
                    help="runs of a level at a time, each in one process (env EMDB_PARALLEL; default: the CPUs)")
    a = ap.parse_args(argv)
    unknown = [n for n in a.levels if n not in names]
    if unknown:
        ap.exit(2, f"emdb-run: unknown level {', '.join(unknown)}: use {' '.join(names)}\n")
    roots = CaptureRoots()  # the steps' roots: EMDB_RAW_ROOT, EMDB_OUTPUT_ROOT
    problem = setup_problem(roots.raw, roots.outputs, os.environ.get(SMPL_DIR_ENV))
    if problem:
        ap.exit(2, f"emdb-run: {problem}\n")
    with dg.DagsterInstance.get() as instance:
        register(instance, roots.raw)
    observe_sources()
    chosen = [level for level in LEVELS if not a.levels or level.name in a.levels]
    sys.exit(1 if run_levels(chosen, a.force, a.parallel) else 0)


if __name__ == "__main__":
    main()
