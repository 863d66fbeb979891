"""``emdb-pending``: the assets of a selection that have no materialisation yet for one
partition, so that ``scripts/materialise.sh`` resumes after a crash, a kill or a full disk.

What was materialised is kept: its artefacts are complete (written atomically, validated on read)
and its materialisation was recorded only after the write. Only the rest runs again. Assets made
stale by changed code or inputs are Dagster's to show (UI, stale status) and the eager automation's
to rerun; ``EMDB_FORCE=1`` makes ``scripts/materialise.sh`` rematerialise everything.
"""

import argparse

import dagster as dg


def missing_assets(instance: dg.DagsterInstance, assets: list[str], partition: str | None) -> list[str]:
    """The names in ``assets`` without a materialisation of ``partition`` (None: unpartitioned)."""
    partitions = [partition] if partition else None
    return [name for name in assets if not instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=dg.AssetKey(name), asset_partitions=partitions), limit=1).records]


def main(argv: list[str] | None = None) -> None:
    """Print the comma-separated assets of ``--select`` still missing for ``--partition``."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--select", required=True, help="comma-separated asset names")
    ap.add_argument("--partition", default=None)
    a = ap.parse_args(argv)
    with dg.DagsterInstance.get() as instance:
        print(",".join(missing_assets(instance, [s for s in a.select.split(",") if s], a.partition)))


if __name__ == "__main__":
    main()
