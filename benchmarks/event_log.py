"""The Dagster event log's size per sequence: what the materialisations' metadata adds to the
instance with each picture kept as a file and an inline thumbnail
(:class:`emdb_assets.metadata.Pictures`, after) against the full PNG inlined in Markdown (before).

Simulates one subject's studio sequence (it has every asset, the ablations and the evaluation
included) at a phone resolution, the rig and studio as small as the tests' capture, runs
``emdb-run`` on it with a fresh instance, then reads every
materialisation back: its size as the instance stores it (Dagster's serialisation of the event),
and the size the same event has with each picture's thumbnail replaced by its full PNG inline, as
the metadata held it before. Writes ``benchmarks/results/event_log.md``.

    .venv/bin/python benchmarks/event_log.py [--seconds 4] [--resolution 320x240] [--work DIR] [--out FILE]
"""

from __future__ import annotations

import argparse
import base64
import os
import subprocess
from pathlib import Path

import dagster as dg
from support.results import REPO, write_results
from support.runs import EMDB_RUN, fresh_run_env, scratch

from emdb_assets.definitions import defs
from emdb_assets.metadata import THUMBNAIL
from emdb_assets.partitions import sequence_partitions
from emdb_core.synthetic.simulate import SMALL_CAPTURE, SimConfig, simulate

EMDB_SEQUENCES = 81  # supplementary, Table 5
PASSES_PER_DAY = 1  # the nightly pass


def inline_png(path: Path, alt: str) -> dg.MetadataValue:
    """A picture as the metadata held it before: the whole PNG in a Markdown image."""
    return dg.MetadataValue.md(f"![{alt}](data:image/png;base64,{base64.b64encode(path.read_bytes()).decode()})")


def event_sizes(entry: dg.EventLogEntry) -> tuple[int, int, int]:
    """The event's stored size, its size with the pictures inlined, and its picture count."""
    metadata = entry.asset_materialization.metadata
    pictures = [k[: -len(THUMBNAIL)] for k in metadata if k.endswith(THUMBNAIL)]
    before = dict(metadata)
    for name in pictures:
        before.pop(name + THUMBNAIL)
        if isinstance(metadata[name], dg.PathMetadataValue):  # a Pictures entry (the preview's file is its own)
            before[name] = inline_png(Path(metadata[name].value), name)
    event = entry.dagster_event
    inlined = entry._replace(dagster_event=event._replace(event_specific_data=event.event_specific_data._replace(
        materialization=entry.asset_materialization._replace(metadata=before))))
    return len(dg.serialize_value(entry)), len(dg.serialize_value(inlined)), len(pictures)


def measure(instance: dg.DagsterInstance) -> list[tuple[str, str, int, int, int, int]]:
    """Per asset: name, partitioning, materialisations, pictures, bytes stored, bytes inlined."""
    graph = defs.resolve_asset_graph()
    rows = []
    for key in sorted(instance.get_asset_keys(), key=lambda k: k.to_user_string()):
        records = instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=key), limit=10_000).records
        if not records:
            continue
        sizes = [event_sizes(r.event_log_entry) for r in records]
        partitions = graph.get(key).partitions_def
        rows.append((key.to_user_string(), partitions.name if partitions else "none", len(records),
                     sum(s[2] for s in sizes), sum(s[0] for s in sizes), sum(s[1] for s in sizes)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="length of the sequence")
    ap.add_argument("--resolution", default="320x240", help="phone RGB WIDTHxHEIGHT")
    ap.add_argument("--work", type=Path, default=None, help="where the capture and the instance go (removed after)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "event_log.md")
    args = ap.parse_args()
    width, height = map(int, args.resolution.split("x"))
    with scratch(args.work, "event_log.") as work:
        sim = SimConfig(out=work / "raw", gt_out=work / "ground_truth", **{
            **SMALL_CAPTURE, "subjects": 1, "sequences": 1, "seconds": args.seconds, "width": width, "height": height})
        for _ in simulate(sim):
            pass
        env = fresh_run_env(sim, work / "home", work / "outputs", work / "predictions", {})
        with open(work / "emdb_run.log", "w") as log:
            if subprocess.run([EMDB_RUN], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT).returncode:
                raise SystemExit(f"emdb-run failed; see {work / 'emdb_run.log'}")
        os.environ["DAGSTER_HOME"] = env["DAGSTER_HOME"]
        with dg.DagsterInstance.get() as instance:
            rows = measure(instance)
        picture_bytes = sum(p.stat().st_size for p in (work / "outputs" / "pictures").rglob("*.png"))
    table = "\n".join(f"| {name} | {part} | {n} | {pics} | {after / 1e3:.1f} | {before / 1e3:.1f} |"
                      for name, part, n, pics, after, before in rows)
    per_sequence = [r for r in rows if r[1] == sequence_partitions.name]
    seq_after, seq_before = sum(r[4] for r in per_sequence), sum(r[5] for r in per_sequence)
    pictures = sum(r[3] for r in per_sequence)
    write_results(args.out, f"""The Dagster event log's materialisations of one simulated studio sequence \
({args.seconds:g} s at {width}×{height}, every asset of `emdb-run`'s default chain, a fresh instance): the bytes \
each asset's materialisation events take as stored (Dagster's serialisation), now (each picture a PNG file, the \
metadata its path and an inline JPEG thumbnail of at most 256 px) and before (the full PNG inlined).

| asset | partitions | materialisations | pictures | kB now | kB before |
|---|---|---|---|---|---|
{table}

Per sequence (the `sequence`-partitioned assets; the `subject` and unpartitioned ones are once per subject and per \
capture): {pictures} pictures, {seq_after / 1e3:.0f} kB of event log now \
against {seq_before / 1e3:.0f} kB before ({seq_before / max(seq_after, 1):.1f}×); the picture files themselves \
take {picture_bytes / 1e3:.0f} kB on disk, outside the instance. A full pass over EMDB's {EMDB_SEQUENCES} \
sequences at this resolution adds {EMDB_SEQUENCES * seq_after / 1e6:.1f} MB to the event log now against \
{EMDB_SEQUENCES * seq_before / 1e6:.1f} MB before; the overlays are photographs at the phone's resolution, so \
before they grow with its pixels (EMDB's 1440×1920 is 36× the demo's), now only the files do.
""")
    print(table)


if __name__ == "__main__":
    main()
