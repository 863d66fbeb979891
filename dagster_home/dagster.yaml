# Dagster instance configuration. Point DAGSTER_HOME at this folder (scripts/demo.sh does):
# run, event-log and schedule storage are SQLite databases under $DAGSTER_HOME (history/, storage/,
# schedules/) and compute logs go to $DAGSTER_HOME/storage, Dagster's defaults. Runtime files here
# are ignored by git.
telemetry:
  enabled: false
# Runs started from the UI, the schedule, the sensors and declarative automation wait in Dagster's run
# queue. Each runs its steps in its own process (the executor's default, emdb_assets/executors.py), so
# as many runs side by side as the machine has cores fill it without oversubscribing: the layout
# emdb-run measured fastest (docs/orchestration.md, 401 s -> 105 s on the tests' capture). Set this
# to your machine's cores (2: this project's CI machine); GPU steps are limited apart, by the "gpu" pool.
concurrency:
  runs:
    max_concurrent_runs: 2
  # the "gpu" pool of the steps on EMDB_DEVICE=cuda (emdb_assets/resources.py: device_pool): one at a
  # time on the one GPU; raise it with more GPUs (`dagster instance concurrency set gpu N`)
  pools:
    default_limit: 1
# A run whose worker died (SIGKILL, the out-of-memory killer, a reboot) would stay "Started" for ever,
# holding its pool slots and its assets from automation. The daemon's run monitoring asks the launcher
# (emdb_assets/run_launcher.py: Dagster's default launcher, which also checks the worker's pid) every
# 15 s, marks a dead run failed, and frees what it held in the pools 15 s later: a killed run is
# failed and its slot free within about 30-45 s (benchmarks/results/automation_daemon.md).
run_launcher:
  module: emdb_assets.run_launcher
  class: MonitoredRunLauncher
run_monitoring:
  enabled: true
  poll_interval_seconds: 15
  start_timeout_seconds: 300
  max_resume_run_attempts: 0
  free_slots_after_run_end_seconds: 15
# A run whose worker died is retried once (a re-run resumes where the killed one stopped); a run
# that failed in an asset or a blocking check is not: the same inputs would fail the same way.
run_retries:
  enabled: true
  max_retries: 1
  retry_on_asset_or_op_failure: false
