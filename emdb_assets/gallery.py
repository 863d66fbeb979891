"""``emdb-gallery``: the pictures of the latest materialisations written out as PNG files, for the
README's gallery: the clap alignment, an overlay of the released fit, the root trajectories against
the ground truth and the per-frame MPJPE-PA. They are the very images the Dagster UI shows in the
assets' metadata (copied from the files it names), so the README shows what the pipeline drew."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import dagster as dg

from emdb_assets.setup_check import dagster_home_problem
from emdb_core.atomic import atomic_write_bytes
from emdb_core.help_text import plain

# (file name, asset, metadata entry) of the gallery
PICTURES = [("clap_alignment.png", "synced_streams", "clap_alignment"),
            ("release_overlay.png", "release_sequence", "middle_frame"),
            ("emp_overlay.png", "emp_fit", "overlay"),
            ("root_trajectories.png", "sequence_evaluation", "root_trajectory_top_down"),
            ("mpjpe_pa_per_frame.png", "sequence_evaluation", "mpjpe_pa_per_frame"),
            ("stage2_terms_per_frame.png", "stage2_fit", "residuals_per_frame")]


def picture(instance: dg.DagsterInstance, asset: str, entry: str, partition: str) -> bytes:
    """The PNG in metadata ``entry`` of the latest materialisation of ``asset`` / ``partition``."""
    records = instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=dg.AssetKey(asset), asset_partitions=[partition]), limit=1).records
    if not records:
        raise LookupError(f"{asset} has no materialisation of {partition}")
    return metadata_png(records[0].asset_materialization.metadata, entry, f"{asset} {partition}")


def metadata_png(metadata: dict, entry: str, what: str) -> bytes:
    """The PNG bytes of the picture file that metadata ``entry`` of ``what`` names
    (:class:`emdb_assets.metadata.Pictures`)."""
    value = metadata.get(entry)
    path = Path(value.value) if isinstance(value, dg.PathMetadataValue) else None
    if path is None or not path.is_file():
        raise LookupError(f"{what}: metadata entry '{entry}' names no picture file"
                          + (f" ({path} is gone)" if path is not None else ""))
    return path.read_bytes()


def write_gallery(instance: dg.DagsterInstance, partition: str, out: Path) -> list[Path]:
    """Every picture of :data:`PICTURES` for sequence ``partition`` into ``out``; the paths."""
    paths = []
    for name, asset, entry in PICTURES:
        atomic_write_bytes(out / name, picture(instance, asset, entry, partition))
        paths.append(out / name)
    return paths


def main(argv: list[str] | None = None) -> None:
    """Write the gallery of one sequence's pictures from the Dagster instance at ``DAGSTER_HOME``."""
    ap = argparse.ArgumentParser(description=plain(main.__doc__),
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--partition", default="P0_00_arm_rotations", help="sequence key (a studio sequence: it has "
                                                                          "ground truth)")
    ap.add_argument("--out", type=Path, default=Path("data/pictures"), help="output folder")
    a = ap.parse_args(argv)
    problem = dagster_home_problem()
    if problem:
        ap.exit(2, f"emdb-gallery: {problem}\n")
    with dg.DagsterInstance.get() as instance:
        try:
            for path in write_gallery(instance, a.partition, a.out):
                print(path)
        except LookupError as exc:
            print(f"emdb-gallery: {exc}; materialise the pipeline first (emdb-run)", file=sys.stderr)
            raise SystemExit(2) from None


if __name__ == "__main__":
    main()
