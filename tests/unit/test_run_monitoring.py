"""Run monitoring on the project's instance: the run launcher says a run is dead exactly when its
worker process is gone (``emdb_assets/run_launcher.py``)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import dagster as dg
import psutil

from emdb_assets.dagster_internals import WorkerStatus
from emdb_assets.run_launcher import MonitoredRunLauncher, worker_health

REPO = Path(__file__).resolve().parents[2]

_SLOW_JOB = '''
import time, dagster as dg

@dg.asset
def slow():
    time.sleep(120)

def job():
    graph = dg.Definitions(assets=[slow]).resolve_asset_graph()
    return dg.define_asset_job("slow_job", [slow], executor_def=dg.in_process_executor).resolve(asset_graph=graph)

if __name__ == "__main__":
    with dg.DagsterInstance.get() as instance:
        dg.execute_job(dg.reconstructable(job), instance)
'''


def test_a_killed_run_worker_is_reported_dead_and_a_live_one_running(tmp_path):
    (tmp_path / "dagster.yaml").write_text((REPO / "dagster_home" / "dagster.yaml").read_text())
    (tmp_path / "slow_job.py").write_text(_SLOW_JOB)
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path)}
    worker = subprocess.Popen([sys.executable, "slow_job.py"], cwd=tmp_path, env=env, start_new_session=True)
    try:
        with dg.DagsterInstance.from_config(str(tmp_path)) as instance:
            launcher = instance.run_launcher
            assert isinstance(launcher, MonitoredRunLauncher) and launcher.supports_check_run_worker_health
            assert instance.run_monitoring_enabled
            assert instance.run_monitoring_settings["free_slots_after_run_end_seconds"] > 0
            # a dead worker's run is retried once; one that failed in an asset or a check is not
            assert instance.run_retries_enabled and instance.run_retries_max_retries == 1
            assert not instance.run_retries_retry_on_asset_or_op_failure
            deadline = time.monotonic() + 60
            while not (runs := instance.get_runs()) or runs[0].status != dg.DagsterRunStatus.STARTED:
                assert time.monotonic() < deadline, "the run did not start"
                time.sleep(0.2)
            assert launcher.check_run_worker_health(runs[0]).status == WorkerStatus.RUNNING
            worker.send_signal(signal.SIGKILL)
            worker.wait(10)
            run = instance.get_run_by_id(runs[0].run_id)
            assert run.status == dg.DagsterRunStatus.STARTED  # nobody told the instance
            health = launcher.check_run_worker_health(run)
            assert health.status == WorkerStatus.FAILED and f"pid {worker.pid}" in health.msg
    finally:  # whatever the worker left behind
        with contextlib.suppress(ProcessLookupError):
            os.killpg(worker.pid, signal.SIGKILL)


def test_a_reused_pid_is_not_the_run_worker():
    me = psutil.Process()
    assert worker_health(me.pid, me.create_time() + 5).status == WorkerStatus.RUNNING
    assert worker_health(me.pid, me.create_time() - 5).status == WorkerStatus.FAILED  # started after the run
