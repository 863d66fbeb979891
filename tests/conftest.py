"""Shared fixtures: one small simulated capture (paper noise) for the whole session."""

from __future__ import annotations

from pathlib import Path

import pytest

from emdb_core.synthetic.simulate import SimConfig, simulate

SMALL = dict(studio_cameras=4, subjects=1, sequences=2, seconds=5.0, width=160, height=120, apriltag_seconds=3.0, studio_fps=10.0,
             calibration_fps=10.0)


def run_sim(root: Path, **kw) -> SimConfig:
    cfg = SimConfig(out=root / "raw", gt_out=root / "ground_truth", **{**SMALL, **kw})
    for _ in simulate(cfg):
        pass
    return cfg


@pytest.fixture(scope="session")
def sim(tmp_path_factory) -> SimConfig:
    return run_sim(tmp_path_factory.mktemp("sim"))
