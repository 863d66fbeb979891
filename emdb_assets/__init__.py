"""Dagster definitions of emdb-pipeline: assets, resources, IO managers, checks, jobs, schedules
and sensors over :mod:`emdb_core`.

Dagster marks three features the pipeline relies on as beta or preview: observable source assets
(the raw data's versions), partitioned asset checks (a check's status per sequence) and sources in
an asset selection (the automation sensor observes them). The Dagster version is pinned
(``pyproject.toml``; ``tests/unit/test_dagster_internals.py`` fails on any other), so their warnings
are silenced here instead of printed by every command and step."""

import warnings

import dagster as dg

for _category, _message in ((dg.BetaWarning, "Function `observable_source_asset` is currently in beta"),
                            (dg.PreviewWarning, "Specifying a partitions_def on an AssetCheckSpec"),
                            (dg.BetaWarning, "Parameter `include_sources` of function `AssetSelection.all`")):
    warnings.filterwarnings("ignore", message=_message, category=_category)
