# Instance configuration: sqlite storage and compute logs under dagster_home/ (set DAGSTER_HOME to
# this folder's absolute path; scripts/demo.sh does). Runtime files here are ignored by git.
storage:
  sqlite:
    base_dir: storage
compute_logs:
  module: dagster.core.storage.local_compute_log_manager
  class: LocalComputeLogManager
  config:
    base_dir: logs
telemetry:
  enabled: false
