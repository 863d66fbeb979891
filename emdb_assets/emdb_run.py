"""``emdb-run``: the pipeline from the command line, level by level, by the run plan
(:mod:`emdb_assets.planning`): each level's job for the partitions that still need it, with only
the assets they need, in processes of its own beside each other."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import dagster as dg
import pydantic

from emdb_assets.definitions import defs
from emdb_assets.jobs import LEVELS, OBSERVATIONS, Level
from emdb_assets.partitions import register, sequence_partitions
from emdb_assets.planning import Accepts, PlannedRun, level_runs, run_config, run_tags
from emdb_assets.resources import CaptureRoots, unknown_accepted
from emdb_assets.setup_check import setup_problem
from emdb_core.body.model import SMPL_DIR_ENV
from emdb_core.help_text import plain


def execute(run: PlannedRun, run_config: dict | None = None) -> tuple[bool, str]:
    """Execute ``run`` with ``run_config`` in this process as Dagster's CLI does (the job's
    executor runs the steps) on the instance of ``DAGSTER_HOME``; returns success and the run id."""
    job = dg.build_reconstructable_job("emdb_assets.definitions", "resolved_job", (run.job,),
                                       reconstructor_working_directory=os.getcwd())
    with dg.DagsterInstance.get() as instance:
        selection = [dg.AssetKey.from_user_string(a) for a in run.assets]
        with dg.execute_job(job, instance, run_config=run_config, tags=run_tags(run, "emdb-run"),
                            asset_selection=selection or None, raise_on_error=False) as result:
            return result.success, result.run_id


def _execute_all(runs: list[PlannedRun], parallel: int) -> list[PlannedRun]:
    """Execute ``runs``, ``parallel`` at a time in processes of their own (one at a time: in this
    process); returns the failed ones."""
    start = time.monotonic()
    config = run_config(runs)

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


def run_levels(levels: Iterable[Level], force: bool, parallel: int, accepts: Accepts) -> int:
    """Plan and execute ``levels`` in order. A partition whose run failed, or which a failed
    blocking check holds (:class:`~emdb_assets.planning.Blocked`, not ``accepts``-ed), goes no
    further; the others go on through the later levels, and the dataset's aggregates name what
    they leave out. A failed run of an unpartitioned level (the rig, the reports) stops the later
    levels, which all read it. Returns the number of failed runs and blocked partitions."""
    stopped: set[str] = set()  # partitions that failed or are blocked, in this invocation
    failures = 0
    for level in levels:
        with dg.DagsterInstance.get() as instance:
            runs, blocked = level_runs(instance, defs.get_repository_def(), level, force, accepts)
        for b in blocked:
            if b.partition not in stopped:
                print(f"emdb-run: {level.name}: {b}", file=sys.stderr, flush=True)
                stopped.add(b.partition)
                failures += 1
        runs = [run for run in runs if run.partition not in stopped]
        if not runs:
            print(f"emdb-run: {level.name}: {'up to date' if not blocked else 'nothing else to run'}", flush=True)
            continue
        failed = _execute_all(runs, parallel)
        failures += len(failed)
        stopped |= {run.partition for run in failed}
        if failed and level.partitions is None:
            print(f"emdb-run: level {level.name} failed; the later levels did not run (see the runs in scripts/ui.sh)",
                  file=sys.stderr)
            return failures
        if failed:
            print(f"emdb-run: {len(failed)} run(s) of level {level.name} failed: {', '.join(map(str, failed))}; "
                  "their partitions go no further, the others go on", file=sys.stderr)
    return failures


def main(argv: list[str] | None = None) -> None:
    """``emdb-run``: the whole pipeline, or the named levels, by the jobs of the run plan. Checks
    the set-up, registers the raw root's subjects and sequences, observes the sources, then runs
    each level's job for the partitions that still need it, with only what they need. The roots
    and the body model come from the environment, as for every step: ``EMDB_RAW_ROOT``,
    ``EMDB_OUTPUT_ROOT``, ``EMDB_GT_ROOT``, ``EMDB_SMPL_DIR``, ``EMDB_EXECUTOR``, ``DAGSTER_HOME``."""
    names = [level.name for level in LEVELS]
    ap = argparse.ArgumentParser(description=plain(main.__doc__),
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("levels", nargs="*", metavar="LEVEL", help=f"levels to run, in this order: {' '.join(names)} "
                    "(default: all)")
    ap.add_argument("--force", action="store_true", help="rematerialise every asset of the levels")
    ap.add_argument("--parallel", type=int, default=int(os.environ.get("EMDB_PARALLEL", "0")) or os.cpu_count(),
                    help="runs of a level at a time, each in one process (env EMDB_PARALLEL; default: the CPUs)")
    a = ap.parse_args(argv)
    unknown = [n for n in a.levels if n not in names]
    if unknown:
        ap.exit(2, f"emdb-run: unknown level {', '.join(unknown)}: use {' '.join(names)}\n")
    try:
        roots = CaptureRoots()  # the steps' roots: EMDB_RAW_ROOT, EMDB_OUTPUT_ROOT; the accepted checks
    except pydantic.ValidationError as exc:
        ap.exit(2, f"emdb-run: {exc.errors()[0]['msg'].removeprefix('Value error, ')}\n")
    problem = setup_problem(roots.raw, roots.outputs, os.environ.get(SMPL_DIR_ENV))
    if problem:
        ap.exit(2, f"emdb-run: {problem}\n")
    with dg.DagsterInstance.get() as instance:
        register(instance, roots.raw)
        sequences = set(instance.get_dynamic_partitions(sequence_partitions.name))
    graph = defs.resolve_asset_graph()
    blocking = {(key.asset_key.to_user_string(), key.name) for key in graph.asset_check_keys
                if graph.get_check_spec(key).blocking}
    problem = unknown_accepted(roots.accepted_checks, blocking, sequences)
    if problem:
        ap.exit(2, f"emdb-run: {problem}\n")
    observe_sources()
    chosen = [level for level in LEVELS if not a.levels or level.name in a.levels]
    sys.exit(1 if run_levels(chosen, a.force, a.parallel, roots.accepts) else 0)


if __name__ == "__main__":
    main()
