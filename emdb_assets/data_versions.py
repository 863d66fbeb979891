"""Data versions of assets whose inputs Dagster does not version on its own."""

import hashlib

import dagster as dg

from emdb_assets.dagster_internals import DATA_VERSION_TAG


def input_aware_version(context: dg.AssetExecutionContext, *raw_fingerprints: str) -> dg.DataVersion:
    """The data version of an asset that reads partitioned raw sources: its code version, the
    current data versions of its materialised inputs (same partition, or unpartitioned), the latest
    observed versions of its unpartitioned sources (the body model) and the raw inputs' fingerprints.
    Dagster 1.13 leaves observations of partitioned sources out of its own input versions, so
    without this a raw change would not reach anything downstream."""
    key = context.asset_key
    parts = [context.assets_def.code_versions_by_key.get(key) or ""]
    graph = context.job_def.asset_layer.asset_graph
    for dep in sorted(context.assets_def.asset_deps[key]):
        node = graph.get(dep)
        if node.is_external:  # partitioned raw sources come in as fingerprints; unpartitioned ones as observed
            if node.partitions_def is None:
                seen = context.instance.fetch_observations(dg.AssetRecordsFilter(asset_key=dep), limit=1).records
                parts.append(seen[0].asset_observation.tags.get(DATA_VERSION_TAG, "") if seen else "unobserved")
            continue
        partitions = [context.partition_key] if node.partitions_def is not None else None
        records = context.instance.fetch_materializations(
            dg.AssetRecordsFilter(asset_key=dep, asset_partitions=partitions), limit=1
        ).records
        parts.append(records[0].asset_materialization.tags.get(DATA_VERSION_TAG, "") if records else "missing")
    parts += raw_fingerprints
    return dg.DataVersion(hashlib.sha256("|".join(parts).encode()).hexdigest())
