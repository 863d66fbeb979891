"""Raw-capture assets: the validated inventory of the raw root and a demo-frame preview."""


import json

import dagster as dg
import pandas as pd

from emdb_assets.assets.raw import raw_sequence
from emdb_assets.automation import FOLLOWS_INPUTS
from emdb_assets.metadata import THUMBNAIL, table, thumbnail
from emdb_assets.resources import CaptureRoots
from emdb_core.atomic import atomic_write_json
from emdb_core.ingest.inventory import inventory
from emdb_core.io.images import write_image
from emdb_core.render.preview import preview_frame

INVENTORY_FILE = "raw_capture_inventory.json"


@dg.asset(group_name="ingest", code_version="1", deps=[raw_sequence], automation_condition=FOLLOWS_INPUTS)
def raw_capture_inventory(context: dg.AssetExecutionContext, roots: CaptureRoots) -> dg.MaterializeResult:
    """Every sequence of the raw root, each file opened and validated by its reader."""
    rows = inventory(roots.raw)
    context.log.info(f"{len(rows)} sequences validated under {roots.raw}")
    atomic_write_json(roots.outputs / INVENTORY_FILE, rows)
    return dg.MaterializeResult(metadata={
        "sequences": len(rows),
        "frames": sum(r["n_frames"] for r in rows),
        "inventory": table(pd.DataFrame(rows)),
        "path": dg.MetadataValue.path(str(roots.outputs / INVENTORY_FILE)),
    })


@dg.asset(group_name="ingest", deps=[raw_capture_inventory], code_version="1", automation_condition=FOLLOWS_INPUTS)
def demo_frame_preview(context: dg.AssetExecutionContext, roots: CaptureRoots) -> dg.MaterializeResult:
    """RGB (with OpenPose keypoints) | depth | mask of frame 60 of the first sequence, as PNG."""
    rows = json.loads((roots.outputs / INVENTORY_FILE).read_text())
    if not rows:
        raise dg.Failure(f"no sequences under {roots.raw}")
    first = rows[0]
    seq_dir = roots.raw / first["subject"] / first["sequence"]
    frame = min(60, first["n_frames"] - 1)
    panel = preview_frame(seq_dir, None, frame)
    out = roots.outputs / "previews" / f"{first['subject']}_{first['sequence']}_{frame:05d}.png"
    write_image(out, panel)
    context.log.info(f"preview written to {out}")
    return dg.MaterializeResult(metadata={
        "preview": dg.MetadataValue.path(str(out)),
        "preview" + THUMBNAIL: thumbnail(out.read_bytes(), "preview"),
    })
