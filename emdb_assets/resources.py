"""Dagster resources: where raw data and outputs live, and which body model to use."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import dagster as dg
import pydantic
import torch

from emdb_assets.settings import SETTINGS, Settings
from emdb_core.body.model import SMPL_DIR_ENV, BodyModel, model_version, smpl_files
from emdb_core.fitting.stage3.config import Stage3Config, preset
from emdb_core.ingest.fingerprint import FingerprintCache

GPU_POOL = "gpu"


def device_pool(settings: Settings) -> str | None:
    """The Dagster pool of the steps that compute on the body model's device (the fits, stage 3's
    chunks): :data:`GPU_POOL` when ``EMDB_DEVICE`` is ``cuda``, whose limit in the instance
    (``dagster_home/dagster.yaml``: 1) keeps two of them off one GPU whichever run, executor or
    Dask worker they are in; none on the CPU, where the run queue and the executor share the cores."""
    return GPU_POOL if settings.gpu else None


DEVICE_POOL = device_pool(SETTINGS)  # chosen when the definitions load, as the body model's device is


def accepted_entries(accepted: str) -> list[tuple[str | None, str, str]]:
    """The ``(sequence or None, asset, check)`` of each comma-separated ``ASSET:CHECK`` or
    ``SEQUENCE:ASSET:CHECK`` of ``accepted`` (``EMDB_ACCEPT_CHECKS``); a malformed entry raises
    ``ValueError`` naming it."""
    entries = []
    for entry in (e.strip() for e in accepted.split(",")):
        if not entry:
            continue
        parts = entry.split(":")
        if len(parts) not in (2, 3) or not all(p.strip() for p in parts):
            raise ValueError(f"EMDB_ACCEPT_CHECKS entry {entry!r} is not ASSET:CHECK or SEQUENCE:ASSET:CHECK")
        parts = [p.strip() for p in parts]
        entries.append((parts[0] if len(parts) == 3 else None, parts[-2], parts[-1]))
    return entries


def unknown_accepted(accepted: str, checks: set[tuple[str, str]], sequences: set[str]) -> str | None:
    """What in ``accepted`` (``EMDB_ACCEPT_CHECKS``) names no blocking check of the definitions
    (``checks``: ``(asset, check)``) or no registered sequence, in one line; ``None`` if all do."""
    try:
        entries = accepted_entries(accepted)
    except ValueError as exc:
        return str(exc)
    for sequence, asset, check in entries:
        if (asset, check) not in checks:
            known = ", ".join(sorted(f"{a}:{c}" for a, c in checks))
            return f"EMDB_ACCEPT_CHECKS names {asset}:{check}, which is no blocking check (those are: {known})"
        if sequence is not None and sequence not in sequences:
            return f"EMDB_ACCEPT_CHECKS names sequence {sequence!r}, which the raw root does not hold"
    return None


class CaptureRoots(dg.ConfigurableResource):
    """Raw capture root (read-only to the pipeline), the output root for artefacts, the studio
    ground truth in EMDB pickle format (the simulator's, standing in for the multi-view studio;
    sequences without one are not evaluated against it) and external methods' predictions.

    ``accepted_checks`` (env ``EMDB_ACCEPT_CHECKS``): the blocking checks a person judged false
    alarms for this capture, comma-separated ``ASSET:CHECK`` (every sequence) or
    ``SEQUENCE:ASSET:CHECK`` (one), e.g. ``P0_01_jog:stage1_fit:within_joint_limits``. An accepted
    check still runs and reports its failure, as a warning that blocks nothing; the materialisation
    and ``release.json`` record the override."""

    raw_root: str = os.environ.get("EMDB_RAW_ROOT", "data/raw")
    output_root: str = os.environ.get("EMDB_OUTPUT_ROOT", "data/outputs")
    ground_truth_root: str = os.environ.get("EMDB_GT_ROOT", "data/ground_truth")
    predictions_root: str = os.environ.get("EMDB_PREDICTIONS_ROOT", "data/predictions")
    accepted_checks: str = os.environ.get("EMDB_ACCEPT_CHECKS", "")

    @pydantic.field_validator("accepted_checks")
    @classmethod
    def _entries_parse(cls, value: str) -> str:
        accepted_entries(value)
        return value

    def accepts(self, partition: str | None, asset: str, check: str) -> bool:
        """Whether check ``check`` of ``asset`` is accepted for ``partition`` (see the class)."""
        return any(a == asset and c == check and s in (None, partition) for s, a, c in
                   accepted_entries(self.accepted_checks))

    @property
    def raw(self) -> Path:
        """The raw capture, laid out as :mod:`emdb_core.ingest.layout` says."""
        return Path(self.raw_root)

    @property
    def outputs(self) -> Path:
        return Path(self.output_root)

    @property
    def ground_truth(self) -> Path:
        """The studio reference (MVS; the simulator's ground truth) in the EMDB release layout."""
        return Path(self.ground_truth_root)

    @property
    def predictions(self) -> Path:
        return Path(self.predictions_root)

    @property
    def release(self) -> Path:
        """The published dataset in the EMDB layout."""
        return self.outputs / "release"

    @property
    def reports(self) -> Path:
        return self.outputs / "reports"

    def fingerprint(self, folder: Path) -> str:
        """The content fingerprint of a raw (or reference) ``folder``, hashed again only where its
        files changed (:class:`~emdb_core.ingest.fingerprint.FingerprintCache`, kept under the outputs:
        raw data is never written)."""
        return FingerprintCache(self.outputs / "cache" / "raw_fingerprints.sqlite").fingerprint(folder)


class BodyModelResource(dg.ConfigurableResource):
    """Body model: real SMPL files from ``smpl_dir`` (or env ``EMDB_SMPL_DIR``), else the embedded
    procedural model. ``device`` is ``cpu`` or ``cuda`` (default: ``EMDB_DEVICE``, a setting in
    the versions of what it changes, :mod:`emdb_assets.settings`). ``torch_threads`` CPU threads per step
    (default 1: the multiprocess executor runs steps side by side, and two multi-threaded steps on
    the same cores slow each other down many times over; 0 leaves torch's default)."""

    smpl_dir: str = os.environ.get(SMPL_DIR_ENV, "")
    device: str = SETTINGS.device
    torch_threads: int = int(os.environ.get("EMDB_TORCH_THREADS", "1"))

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        """Refuse a folder without SMPL files before the step computes anything."""
        if self.smpl_dir:
            smpl_files(self.smpl_dir)

    def version(self) -> str:
        """The model's identity for data versions (:func:`~emdb_core.body.model.model_version`);
        validates the SMPL files."""
        return model_version(self.smpl_dir or None)

    def describe(self) -> str:
        """The model's identity and what it is, for reports: "procedural-v1 (the embedded ...)"."""
        what = f"SMPL files in {self.smpl_dir}" if self.smpl_dir else "the embedded procedural SMPL-format model"
        return f"{self.version()} ({what})"

    def load(self, gender: str = "neutral") -> BodyModel:
        if self.torch_threads > 0:
            torch.set_num_threads(self.torch_threads)
        return BodyModel(gender, self.smpl_dir or None, self.device)

    def loader(self) -> Callable[[str], BodyModel]:
        """``gender -> BodyModel``, each model loaded once."""
        return functools.lru_cache(maxsize=None)(self.load)


class Stage3Resource(dg.ConfigurableResource):
    """Stage 3 settings: ``preset`` ("cpu" or "full"; empty: "full" on a GPU, "cpu" on the CPU)
    and overrides of its ``epochs`` and ``chunk_frames`` (0: the preset's). Defaults: the settings
    ``EMDB_STAGE3_PRESET``, ``EMDB_STAGE3_EPOCHS``, ``EMDB_STAGE3_CHUNK_FRAMES``, in stage 3's
    code version (:mod:`emdb_assets.settings`)."""

    preset: Literal["", "cpu", "full"] = SETTINGS.stage3_preset  # type: ignore[assignment]
    epochs: int = SETTINGS.stage3_epochs
    chunk_frames: int = SETTINGS.stage3_chunk_frames

    def preset_name(self, device: str) -> str:
        """The preset used on ``device`` ("cpu" or "cuda")."""
        return self.preset or ("full" if device.startswith("cuda") else "cpu")

    def overrides(self) -> dict[str, int]:
        """The preset's settings this resource overrides."""
        return {k: v for k, v in (("epochs", self.epochs), ("chunk_frames", self.chunk_frames)) if v}

    def describe(self, device: str) -> str:
        """The preset and its overrides, as recorded with the fits: "cpu", "full (epochs 50)"."""
        extra = ", ".join(f"{k} {v}" for k, v in self.overrides().items())
        return self.preset_name(device) + (f" ({extra})" if extra else "")

    def config(self, device: str) -> Stage3Config:
        """The settings for ``device``."""
        return preset(self.preset_name(device), device=device, **self.overrides())
