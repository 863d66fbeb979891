"""The automation on a running daemon: ``dagster-daemon`` with the project's instance settings
(``dagster_home/dagster.yaml``) and code location, on a simulated capture of ``--subjects`` ×
``--sequences`` short sequences that ``emdb-run`` has brought up to date first.

With the observation schedules on a one-minute cron (``EMDB_OBSERVATION_CRON``; a quarter hour
by default) and ``emdb_automation`` switched on, it measures:

1. **quiet ticks**: the runs launched per observation tick while nothing changes (the
   observation runs, at most one per job; no materialisation);
2. **a raw change of one sequence** (a file added to its folder): what the automation
   materialises until it is quiet again (that sequence's chain, and the dataset-level
   aggregates that read every sequence);
3. **a check that fails**: the studio missed one subject's arms (its scan cut 20 cm either side of
   the midline), so its re-registered shape fails ``fits_scan``; nothing after the shape follows;
4. **a killed run**: a run of the ``sequences`` job launched as the UI launches it (queued,
   started by the daemon), SIGKILLed while it holds a slot of the ``gpu`` pool (claimed for it as
   its GPU step would; the CPU machine's steps are in no pool): its worker alone (its parent, the
   code server, reports it), then its worker with the code server (a crash of the UI's process, or
   the out-of-memory killer taking both: only run monitoring can tell); the time until the run is
   marked failed and by whom, until the slot is free, and until the run is retried (once: its
   worker died, no asset failed).

Writes ``benchmarks/results/automation_daemon.md``.

    .venv/bin/python benchmarks/automation_daemon.py [--subjects 2] [--sequences 10] [--seconds 2]
        [--ticks 4] [--work DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import time
import uuid
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path

import dagster as dg
import numpy as np
import pandas as pd
import psutil
from support.results import REPO, write_results
from support.runs import EMDB_RUN, fresh_run_env, scratch

from emdb_assets.planning import PLAN_TAG
from emdb_assets.resources import GPU_POOL
from emdb_assets.run_launcher import worker_pid
from emdb_assets.schedules import IN_FLIGHT
from emdb_core.io.studio import read_mesh, write_mesh
from emdb_core.synthetic.simulate import SMALL_CAPTURE, SimConfig, simulate

BIN = REPO / ".venv" / "bin"
SCHEDULE_TAG, SENSOR_TAG = "dagster/schedule_name", "dagster/sensor_name"
TICK_TAG = ".dagster/scheduled_execution_time"  # a scheduled run's tick
SETTLED_S = 180  # no automation run for longer than an observation tick and two automation ticks: settled


def kind(run: dg.DagsterRun) -> str:
    """Who launched ``run``: an observation schedule, the automation, or something else."""
    if SCHEDULE_TAG in run.tags:
        return "observation"
    if run.tags.get(PLAN_TAG) == "emdb_automation":
        return "automation"
    return run.tags.get(SENSOR_TAG, "other")


def runs_since(instance: dg.DagsterInstance, t0: float) -> list[dg.RunRecord]:
    return list(instance.get_run_records(dg.RunsFilter(created_after=datetime.fromtimestamp(t0, UTC))))


def materialised_since(instance: dg.DagsterInstance, t0: float) -> Counter:
    """(asset, partition) -> materialisations after ``t0`` (epoch s)."""
    events = instance.get_event_records(dg.EventRecordsFilter(event_type=dg.DagsterEventType.ASSET_MATERIALIZATION,
                                                              after_timestamp=t0), limit=100_000)
    return Counter((e.asset_key.to_user_string(), e.partition_key) for e in events)


def settle(instance: dg.DagsterInstance, t0: float, timeout_s: float) -> float:
    """Wait until no run but the observations is in flight and none ended for :data:`SETTLED_S`;
    the time (s after ``t0``) the last one ended."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        records = [r for r in runs_since(instance, t0) if kind(r.dagster_run) != "observation"]
        busy = any(r.dagster_run.status in IN_FLIGHT for r in records)
        last = max([r.end_time or time.time() for r in records], default=t0)
        if not busy and time.time() - last > SETTLED_S:
            return last - t0
        time.sleep(5)
    raise SystemExit(f"automation_daemon: not settled after {timeout_s:.0f} s")


def cut_the_arms(scan_path: Path) -> None:
    """The scan with everything farther than 20 cm from the body's midline removed."""
    scan = read_mesh(scan_path)
    v, faces = np.asarray(scan.vertices), np.asarray(scan.faces)
    kept = np.abs(v[:, 0] - np.median(v[:, 0])) < 0.2
    faces = faces[kept[faces].all(axis=1)]
    write_mesh(scan_path, v[kept], (np.cumsum(kept) - 1)[faces])


def chain_summary(made: Counter) -> str:
    """``asset (partitions)`` of what was materialised, partitions named by sequence."""
    by_asset: dict[str, list[str]] = {}
    for (asset, partition), _ in sorted(made.items(), key=lambda kv: (kv[0][0], kv[0][1] or "")):
        by_asset.setdefault(asset, []).append(partition or "-")
    return "; ".join(f"{a} ({', '.join(p)})" for a, p in by_asset.items())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", type=int, default=2)
    ap.add_argument("--sequences", type=int, default=10, help="per subject")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--ticks", type=int, default=4, help="quiet observation ticks to count")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "automation_daemon.md")
    a = ap.parse_args()
    with scratch(a.work, "automation-") as work:
        cfg = SimConfig(out=work / "raw", gt_out=work / "ground_truth", subjects=a.subjects, sequences=a.sequences,
                        seconds=a.seconds, **SMALL_CAPTURE)
        for _ in simulate(cfg):
            pass
        env = fresh_run_env(cfg, work / "home", work / "out", work / "predictions",
                            {"EMDB_OBSERVATION_CRON": "* * * * *"})
        t = time.time()
        done = subprocess.run([EMDB_RUN, "rig", "subjects", "sequences", "reports"], cwd=REPO, env=env,
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"emdb-run failed:\n{done.stderr[-3000:]}")
        up_to_date_s = time.time() - t
        print(f"emdb-run: up to date in {up_to_date_s:.0f} s", flush=True)
        daemon = subprocess.Popen([BIN / "dagster-daemon", "run", "-w", str(REPO / "workspace.yaml")], cwd=REPO,
                                  env=env, stdout=open(work / "daemon.log", "w"), stderr=subprocess.STDOUT)
        rows = []
        try:
            subprocess.run([BIN / "dagster", "sensor", "start", "emdb_automation", "-w", str(REPO / "workspace.yaml")],
                           cwd=REPO, env=env, check=True, capture_output=True)
            with dg.DagsterInstance.from_config(str(work / "home")) as instance:
                sequences = sorted(instance.get_dynamic_partitions("sequence"))
                rows += quiet_ticks(instance, a.ticks)
                rows.append(raw_change(instance, cfg, sequences))
                rows.append(failing_check(instance, cfg, sequences))
                rows.append(killed_run(instance, env, sequences[-1], with_code_server=False))
                rows.append(killed_run(instance, env, sequences[-2], with_code_server=True))
        finally:
            daemon.send_signal(signal.SIGINT)
            try:
                daemon.wait(60)
            except subprocess.TimeoutExpired:
                daemon.kill()
        table = pd.DataFrame(rows, columns=["what", "measured"]).to_markdown(index=False)
        write_results(a.out, f"""# The automation on a running daemon

`dagster-daemon run` on the project's instance settings and code location; a simulated capture of
{a.subjects} subjects × {a.sequences} sequences ({len(sequences)} sequence partitions, {a.seconds:g} s each),
brought up to date by `emdb-run rig subjects sequences reports` first ({up_to_date_s:.0f} s).
The observation schedules on a one-minute cron (`EMDB_OBSERVATION_CRON="* * * * *"`, a quarter hour
by default), `emdb_automation` on, run queue of two (`max_concurrent_runs: 2`). Run monitoring
polls every 15 s and frees a dead run's slots 15 s after it ended.

{table}
""")
        print(table)


def quiet_ticks(instance: dg.DagsterInstance, ticks: int) -> list[tuple[str, str]]:
    """Runs per observation tick while nothing changes."""
    t0 = time.time()
    while True:
        runs = [r.dagster_run for r in runs_since(instance, t0)]
        observed = {r.tags.get(TICK_TAG) for r in runs if kind(r) == "observation"}
        if len(observed) > ticks and not any(r.status in IN_FLIGHT for r in runs):
            break
        time.sleep(5)
    runs = [r.dagster_run for r in runs_since(instance, t0)]
    per_tick = Counter(r.tags.get(TICK_TAG) for r in runs if kind(r) == "observation")
    complete = sorted(per_tick)[:ticks]
    made = materialised_since(instance, t0)
    return [(f"quiet: observation runs per tick ({ticks} ticks)", ", ".join(str(per_tick[k]) for k in complete)),
            ("quiet: other runs, materialisations", f"{sum(kind(r) != 'observation' for r in runs)} runs, "
                                                    f"{sum(made.values())} materialisations")]


def raw_change(instance: dg.DagsterInstance, cfg: SimConfig, sequences: list[str]) -> tuple[str, str]:
    """A file added to one sequence's raw folder: what follows."""
    changed = sequences[-1]
    subject, sequence = changed.split("_", 1)
    t0 = time.time()
    (cfg.out / subject / sequence / "operator_notes.txt").write_text("re-exported from the phone\n")
    took = settle(instance, t0, 1800)
    made = materialised_since(instance, t0)
    others = sorted({p for _, p in made if p not in (changed, None)})
    return (f"raw change of {changed}: materialised until quiet ({took:.0f} s)",
            f"{chain_summary(made)}; other sequences' partitions: {others or 'none'}")


def failing_check(instance: dg.DagsterInstance, cfg: SimConfig, sequences: list[str]) -> tuple[str, str]:
    """One subject's scan without arms: its shapes fail fits_scan, and nothing after them follows."""
    subject = sequences[0].split("_")[0]
    t0 = time.time()
    cut_the_arms(cfg.out / subject / "studio" / "scan.ply")
    took = settle(instance, t0, 1800)
    made = materialised_since(instance, t0)
    failed = [e for e in instance.get_event_records(dg.EventRecordsFilter(
        event_type=dg.DagsterEventType.ASSET_CHECK_EVALUATION, after_timestamp=t0), limit=10_000)
        if not e.event_log_entry.dagster_event.event_specific_data.passed]
    after_shape = sorted({a for a, p in made if p and p.startswith(subject) and a != "subject_shape"})
    return (f"{subject}'s scan without arms: materialised until quiet ({took:.0f} s)",
            f"{chain_summary(made)}; failed checks: {len(failed)}; "
            f"after the shape, of {subject}: {after_shape or 'nothing'}")


def who_failed(instance: dg.DagsterInstance, run_id: str) -> str:
    """Who marked ``run_id`` failed, from its event log: the code server or run monitoring."""
    messages = [r.dagster_event.message or "" for r in instance.all_logs(run_id)
                if r.dagster_event is not None and r.dagster_event.event_type in
                (dg.DagsterEventType.ENGINE_EVENT, dg.DagsterEventType.RUN_FAILURE)]
    if any("Detected run worker status" in m for m in messages):
        return "run monitoring (emdb_assets/run_launcher.py)"
    if any(m.startswith("Run execution process for") or "terminated unexpectedly" in m for m in messages):
        return "the code server, the worker's parent"  # after the run started, or while it started
    return "unknown"


def killed_run(instance: dg.DagsterInstance, env: dict[str, str], sequence: str, with_code_server: bool
               ) -> tuple[str, str]:
    """A queued run of the sequences job, SIGKILLed once started (with its code server: as a crash
    of the UI's process or the out-of-memory killer taking both would): the time until it is
    marked failed (and by whom), until its slot is free, and until it is retried."""
    instance.event_log_storage.set_concurrency_slots(GPU_POOL, 1)
    run_id = str(uuid.uuid4())
    subprocess.run([BIN / "dagster", "job", "launch", "-j", "sequences", "-w", str(REPO / "workspace.yaml"),
                    "--run-id", run_id, "--tags", json.dumps({"dagster/partition": sequence})],
                   cwd=REPO, env=env, check=True, capture_output=True)
    deadline = time.time() + 600
    while (said := worker_pid(instance, run_id)) is None:
        if time.time() > deadline:
            raise SystemExit("automation_daemon: the launched run never started")
        time.sleep(0.5)
    claimed = instance.event_log_storage.claim_concurrency_slot(GPU_POOL, run_id, "stage1_fit")
    assert claimed.is_claimed, claimed
    worker = psutil.Process(said[0])
    victims = [worker.parent(), worker] if with_code_server else [worker]  # the parent first: it reports its child
    for process in victims:
        process.send_signal(signal.SIGKILL)
    killed = time.time()
    failed_after = freed_after = None
    while freed_after is None and time.time() < killed + 600:
        run = instance.get_run_by_id(run_id)
        if failed_after is None and run.status == dg.DagsterRunStatus.FAILURE:
            failed_after = time.time() - killed
        if failed_after is not None and not instance.event_log_storage.get_concurrency_info(GPU_POOL).claimed_slots:
            freed_after = time.time() - killed
        time.sleep(0.5)
    what = ("a started run SIGKILLed with its code server" if with_code_server
            else "a started run's worker SIGKILLed") + " (holding the gpu slot)"
    if freed_after is None:
        return what, f"slot not freed within 600 s (marked failed after {failed_after})"
    retried = None
    while retried is None and time.time() < killed + 300:
        children = instance.get_runs(dg.RunsFilter(tags={"dagster/parent_run_id": run_id}))
        retried = time.time() - killed if children else None
        time.sleep(1)
    return what, (f"marked failed after {failed_after:.0f} s by {who_failed(instance, run_id)}, slot free after "
                  f"{freed_after:.0f} s, " + (f"retried after {retried:.0f} s" if retried is not None
                                              else "not retried within 300 s"))


if __name__ == "__main__":
    main()
