# Dagster instance configuration. Point DAGSTER_HOME at this folder (scripts/demo.sh does):
# run, event-log and schedule storage are SQLite databases under $DAGSTER_HOME (history/, storage/,
# schedules/) and compute logs go to $DAGSTER_HOME/storage, Dagster's defaults. Runtime files here
# are ignored by git.
telemetry:
  enabled: false
