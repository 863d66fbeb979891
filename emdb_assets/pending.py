"""``emdb-pending``: the assets of a selection that one partition still needs, by Dagster's own
state: those without a materialisation (a crash, a kill, a full disk), those Dagster calls stale
(changed code, raw files or body model, once ``observe_sources`` has observed them) and
everything of the selection downstream of either. ``scripts/materialise.sh`` runs only these, so
a second run does only the rest and switching ``EMDB_SMPL_DIR`` recomputes exactly what poses a
body.

What was materialised is kept: its artefacts are complete (written atomically, validated on read)
and its materialisation was recorded only after the write. ``EMDB_FORCE=1`` makes
``scripts/materialise.sh`` rematerialise everything.
"""

from __future__ import annotations

import argparse

import dagster as dg
from dagster._core.definitions.assets.graph.asset_graph import AssetGraph
from dagster._core.definitions.data_version import CachingStaleStatusResolver, StaleStatus
from dagster._core.definitions.temporal_context import TemporalContext
from dagster._core.asset_graph_view.asset_graph_view import AssetGraphView
from dagster._time import get_current_datetime


def outdated_assets(instance: dg.DagsterInstance, graph: AssetGraph, assets: list[str],
                    partition: str | None) -> list[str]:
    """The names in ``assets`` that are missing or stale for ``partition``, with every name of
    ``assets`` downstream of one of them (in the order of ``assets``)."""
    view = AssetGraphView(temporal_context=TemporalContext(effective_dt=get_current_datetime(), last_event_id=None),
                          instance=instance, asset_graph=graph)
    resolver = CachingStaleStatusResolver(instance=instance, asset_graph=graph, loading_context=view)
    keys = {dg.AssetKey(name) for name in assets}
    todo = {k for k in keys if resolver.get_status(k, partition) in (StaleStatus.MISSING, StaleStatus.STALE)}
    frontier = list(todo)
    while frontier:
        for child in graph.get(frontier.pop()).child_keys:
            if child in keys and child not in todo:
                todo.add(child)
                frontier.append(child)
    return [name for name in assets if dg.AssetKey(name) in todo]


def main(argv: list[str] | None = None) -> None:
    """Print the comma-separated assets of ``--select`` that ``--partition`` still needs."""
    ap = argparse.ArgumentParser(description=main.__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--select", required=True, help="comma-separated asset names")
    ap.add_argument("--partition", default=None, help="partition key (default: none, for unpartitioned assets)")
    a = ap.parse_args(argv)
    from emdb_assets.definitions import defs

    with dg.DagsterInstance.get() as instance:
        names = [s for s in a.select.split(",") if s]
        print(",".join(outdated_assets(instance, defs.resolve_asset_graph(), names, a.partition)))


if __name__ == "__main__":
    main()
