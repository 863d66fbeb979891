# Dagster instance configuration. Point DAGSTER_HOME at this folder (scripts/demo.sh does):
# run, event-log and schedule storage are SQLite databases under $DAGSTER_HOME (history/, storage/,
# schedules/) and compute logs go to $DAGSTER_HOME/storage, Dagster's defaults. Runtime files here
# are ignored by git.
telemetry:
  enabled: false
# Runs started from the UI, schedules, sensors and eager automation wait in Dagster's run queue and
# start one at a time: each run's multiprocess executor already gives its steps every core
# (EMDB_MAX_CONCURRENT), so a second run beside it would only oversubscribe the machine.
concurrency:
  runs:
    max_concurrent_runs: 1
