"""The instance's run launcher: Dagster's default one, which also tells run monitoring whether a
run's worker process is alive.

A code server fails a run whose worker process it started dies, but when the code server dies
too (a crash of the UI's process, the out-of-memory killer taking both, a reboot), or for the runs
``emdb-run`` executes, nobody does: Dagster's ``DefaultRunLauncher`` cannot say whether a run's
worker still lives, so such a run stays "Started" for ever, automation never requests its assets
again, and its steps keep their pool slots (the one ``gpu`` slot). :class:`MonitoredRunLauncher`
answers Dagster's run monitoring (``run_monitoring`` in ``dagster_home/dagster.yaml``) from the
process table: the run's start event carries its worker's pid (whoever launched it: a code
server, ``emdb-run``), and a run is dead when that pid is gone, or now belongs to a process
started after the run (a reused pid). The daemon then marks the run failed, and frees its slots
``free_slots_after_run_end_seconds`` later. This holds where the run worker shares the daemon's
machine (the default launcher's code server; ``dagster dev``, ``scripts/ui.sh``, ``emdb-run``);
elsewhere a run is reported running, as Dagster's launcher does."""

from __future__ import annotations

import json
import socket

import dagster as dg
import psutil

from emdb_assets.dagster_internals import GRPC_INFO_TAG, CheckRunHealthResult, WorkerStatus

LOCAL_HOSTS = {"localhost", "127.0.0.1", "::1", socket.gethostname()}
CLOCK_SLACK_S = 1.0  # the event is written after the process starts; rounding of both clocks


def worker_pid(instance: dg.DagsterInstance, run_id: str) -> tuple[int, float] | None:
    """The pid of ``run_id``'s run worker (the process of its ``RUN_START`` event) and when it
    started the run (s, epoch); ``None`` before it has."""
    for record in instance.all_logs(run_id, of_type=dg.DagsterEventType.RUN_START):
        if record.dagster_event is not None and record.dagster_event.pid is not None:
            return record.dagster_event.pid, record.timestamp
    return None


def worker_health(pid: int, said_at: float) -> CheckRunHealthResult:
    """Whether the process ``pid``, which logged its pid at ``said_at`` (epoch s), still runs."""
    try:
        started = psutil.Process(pid).create_time()
    except psutil.NoSuchProcess:
        return CheckRunHealthResult(WorkerStatus.FAILED, f"the run worker (pid {pid}) is gone")
    except psutil.Error as exc:  # e.g. no right to read another user's process: say nothing about it
        return CheckRunHealthResult(WorkerStatus.RUNNING, f"pid {pid} could not be read ({exc})", transient=True)
    if started > said_at + CLOCK_SLACK_S:
        return CheckRunHealthResult(WorkerStatus.FAILED,
                                    f"the run worker (pid {pid}) is gone; the pid now belongs to a newer process")
    return CheckRunHealthResult(WorkerStatus.RUNNING, f"the run worker (pid {pid}) runs")


def local_run(run: dg.DagsterRun) -> bool:
    """Whether ``run``'s code server (and so its worker) is on this machine."""
    info = run.tags.get(GRPC_INFO_TAG)
    if info is None:  # launched without a code server: emdb-run's own processes on this machine
        return True
    try:
        server = json.loads(info)
    except ValueError:
        return False
    return "socket" in server or server.get("host", "localhost") in LOCAL_HOSTS  # a socket is local


class MonitoredRunLauncher(dg.DefaultRunLauncher):
    """Dagster's default run launcher, with the health check run monitoring asks for (see the module)."""

    @property
    def supports_check_run_worker_health(self) -> bool:
        return True

    def check_run_worker_health(self, run: dg.DagsterRun) -> CheckRunHealthResult:
        if not local_run(run):
            return CheckRunHealthResult(WorkerStatus.RUNNING, "the run worker is on another machine: not checked")
        said = worker_pid(self._instance, run.run_id)
        if said is None:  # not yet logged: run monitoring's start timeout covers a run that never starts
            return CheckRunHealthResult(WorkerStatus.RUNNING, "the run worker has not started the run yet")
        return worker_health(*said)
