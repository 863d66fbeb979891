"""Helpers the test modules share: the session capture's sequence names and partition keys, a
small simulated capture, and readers of the instance and of Markdown tables."""

from __future__ import annotations

from pathlib import Path

import dagster as dg

from emdb_core.synthetic.simulate import SMALL_CAPTURE, SimConfig, simulate

SMALL = dict(SMALL_CAPTURE, subjects=1, sequences=2, seconds=5.0)
STUDIO, MOVING = "00_arm_rotations", "01_jog_circle"
KEYS = [f"P0_{STUDIO}", f"P0_{MOVING}"]


def run_sim(root: Path, **kw) -> SimConfig:
    cfg = SimConfig(out=root / "raw", gt_out=root / "ground_truth", **{**SMALL, **kw})
    for _ in simulate(cfg):
        pass
    return cfg


def missing_assets(instance: dg.DagsterInstance, assets: list[str], partition: str) -> list[str]:
    """The names in ``assets`` without a materialisation of ``partition``."""
    return [name for name in assets if not instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=dg.AssetKey(name), asset_partitions=[partition]), limit=1).records]


def table_rows(path: Path) -> list[str]:
    """The rows of the Markdown tables in ``path``, each table's header and separator left out."""
    lines = path.read_text().splitlines() + [""]
    rows, header = [], True
    for line in lines:
        if not line.startswith("|"):
            header = True
        elif header or set(line) <= set("|-: "):
            header = not set(line) <= set("|-: ")
        else:
            rows.append(line)
    return rows
