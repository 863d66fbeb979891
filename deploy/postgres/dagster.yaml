# Dagster instance on PostgreSQL (dagster-postgres): runs, event logs and schedules in one database.
# Use it by pointing DAGSTER_HOME at a folder holding this file, with EMDB_POSTGRES_URL set, e.g.
#   export EMDB_POSTGRES_URL=postgresql://user:password@127.0.0.1:5432/dagster
# Compute logs and local artefacts of the instance stay under DAGSTER_HOME. The pipeline's own
# artefacts stay under EMDB_OUTPUT_ROOT whatever the instance storage.
storage:
  postgres:
    postgres_url:
      env: EMDB_POSTGRES_URL
telemetry:
  enabled: false
# Run queue: on a shared server with the Dask executor several runs may share the workers; raise
# or lower this to the machine (one run per few cores).
concurrency:
  runs:
    max_concurrent_runs: 4
  # the "gpu" pool of the steps on EMDB_DEVICE=cuda: one at a time per GPU (as dagster_home/dagster.yaml);
  # with N GPU workers, `dagster instance concurrency set gpu N`
  pools:
    default_limit: 1
