"""Declarative automation: the one way the daemon keeps the pipeline up to date.

The raw sources and the body model are observed every quarter hour by the observation schedules
(:mod:`emdb_assets.schedules`: one run per job, whatever the number of partitions; the fingerprint
cache makes an observation of an EMDB-sized raw root cost seconds,
``benchmarks/results/raw_observation.md``). With the automation sensor on (``emdb_automation``,
Automation in the UI), calibration, sync, the fits, their evaluation and the accuracy report follow their inputs
(:data:`FOLLOWS_INPUTS`): new partitions (``raw_data_sensor`` registers them), changed raw files or
body model (a new data version) and changed code (a new code version) are materialised, as
``emdb-run`` would. The release, the splits and the split evaluations are published by hand, with
``emdb-run``, or (the methods' predictions) by the nightly schedule."""

import dagster as dg

AC = dg.AutomationCondition

# A code version that changed since the sensor's previous tick stales every partition of the asset:
# requested like an updated input, once its own inputs exist and no run of it is in flight. Never
# after an input whose latest blocking check failed: a fit re-materialised from the UI that fails
# its check stops there, as it does inside a run. An accepted failure (a warning) holds here too;
# emdb-run takes it through (docs/orchestration.md).
FOLLOWS_INPUTS = ((AC.eager() | (AC.code_version_changed() & ~AC.any_deps_missing() & ~AC.in_progress()))
                  & AC.all_deps_blocking_checks_passed())
