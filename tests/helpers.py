"""Helpers the test modules share: the session capture's sequence names and partition keys, a
small simulated capture, and readers of the instance, of metadata pictures and of Markdown tables."""

from __future__ import annotations

import base64
import re
from pathlib import Path

import cv2
import dagster as dg
import numpy as np

from emdb_assets.gallery import metadata_png
from emdb_assets.metadata import THUMBNAIL, THUMBNAIL_PX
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


def picture(meta: dict, entry: str) -> np.ndarray:
    """The picture (BGR) of metadata ``entry``, read from the file it names, after checking that
    its inline thumbnail is the same picture scaled to at most ``THUMBNAIL_PX``."""
    image = cv2.imdecode(np.frombuffer(metadata_png(meta, entry, entry), np.uint8), cv2.IMREAD_COLOR)
    inline = re.fullmatch(r"!\[[^\]]+\]\(data:image/jpeg;base64,([A-Za-z0-9+/=]+)\)", meta[entry + THUMBNAIL].value)
    assert image is not None and inline, entry
    small = cv2.imdecode(np.frombuffer(base64.b64decode(inline.group(1)), np.uint8), cv2.IMREAD_COLOR)
    scale = min(1.0, THUMBNAIL_PX / max(image.shape[:2]))
    assert max(small.shape[:2]) == round(scale * max(image.shape[:2])), (entry, small.shape, image.shape)
    expected = cv2.resize(image, small.shape[1::-1], interpolation=cv2.INTER_AREA)
    assert np.abs(small.astype(int) - expected).mean() < 8, entry  # JPEG's loss, not another picture
    return image


def table_column(value: dg.TableMetadataValue, column: str) -> list:
    """The cells of ``column`` of a metadata table, after checking every record has the schema's columns."""
    names = [c.name for c in value.schema.columns]
    assert all(list(r.data) == names for r in value.records), names
    return [r.data[column] for r in value.records]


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
