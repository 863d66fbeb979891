"""Dagster resources: where raw data and outputs live, and which body model to use."""

from __future__ import annotations

import os
from pathlib import Path

import dagster as dg

from emdb_core.body.model import SMPL_DIR_ENV, BodyModel


class CaptureRoots(dg.ConfigurableResource):
    """Raw capture root (read-only to the pipeline) and the output root for artefacts."""

    raw_root: str = os.environ.get("EMDB_RAW_ROOT", "data/raw")
    output_root: str = os.environ.get("EMDB_OUTPUT_ROOT", "data/outputs")

    @property
    def raw(self) -> Path:
        return Path(self.raw_root)

    @property
    def outputs(self) -> Path:
        return Path(self.output_root)


class BodyModelResource(dg.ConfigurableResource):
    """Body model: real SMPL files from ``smpl_dir`` (or env ``EMDB_SMPL_DIR``), else the embedded
    procedural model. ``device`` is ``cpu`` or ``cuda``."""

    smpl_dir: str = os.environ.get(SMPL_DIR_ENV, "")
    device: str = os.environ.get("EMDB_DEVICE", "cpu")

    def load(self, gender: str = "neutral") -> BodyModel:
        return BodyModel(gender, self.smpl_dir or None, self.device)
