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
