"""Materialisation metadata helpers shared by the asset modules: tables, pictures, fit overlays."""

import base64
from pathlib import Path

import dagster as dg
import numpy as np

from emdb_core.body.model import BodyModel
from emdb_core.ingest import layout
from emdb_core.io.images import encode_image
from emdb_core.io.record3d import R3DReader
from emdb_core.render.overlay import fit_still


def markdown_table(header: list[str], rows: list[list]) -> dg.MetadataValue:
    """A Markdown table (floats to 4 significant digits) for the UI."""
    def cell(x) -> str:
        return f"{x:.4g}" if isinstance(x, float) else str(x)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(x) for x in r) + " |" for r in rows]
    return dg.MetadataValue.md("\n".join(lines))


def png_md(png: bytes, alt: str) -> dg.MetadataValue:
    """A PNG shown inline in the UI."""
    return dg.MetadataValue.md(f"![{alt}](data:image/png;base64,{base64.b64encode(png).decode()})")


def overlay_md(seq_dir: Path, model: BodyModel, poses_root: np.ndarray, poses_body: np.ndarray, trans: np.ndarray,
               betas: np.ndarray, frame: int | None = None) -> dg.MetadataValue:
    """A still of a world-frame fit (T frames of SMPL parameters) over the phone's RGB of the
    sequence folder ``seq_dir``: ``frame`` (default the middle one), mesh and joints."""
    r3d = R3DReader(seq_dir / layout.PHONE_R3D)
    i = r3d.n_frames // 2 if frame is None else frame
    still = fit_still(
        r3d.rgb(i), model, poses_root[i], poses_body[i], trans[i], betas, r3d.T_cam_world()[i], r3d.meta.K
    )
    return png_md(encode_image(still), f"frame {i}: the fit's mesh and joints over the phone's RGB")
