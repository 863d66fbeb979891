"""Which assets follow their inputs on their own.

Calibration, sync, the fits, their evaluation and the accuracy report follow their inputs
whenever Dagster's automation sensor runs: new partitions (registered by ``raw_data_sensor``) and
updated inputs are materialised. The release, the splits and the split evaluations are published
by hand (or the nightly schedule)."""

import dagster as dg

EAGER = dg.AutomationCondition.eager()
