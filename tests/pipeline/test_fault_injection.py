"""Fault injection: a process killed (SIGKILL) while writing an artefact, a write failing because
the disk is full (a run killed between and during steps: ``test_distributed.py``). Afterwards no
artefact is half-written or silently wrong (each is validated on read), and a re-run does only what
is missing."""

from __future__ import annotations

import errno
import signal
import subprocess
import sys
from pathlib import Path

import dagster as dg
import numpy as np
import pytest
from helpers import missing_assets

from emdb_assets.assets.sync import synced_streams
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import CaptureRoots
from emdb_core.io import artefacts
from emdb_core.io.artefacts import read_arrays, write_arrays

REPO = Path(__file__).resolve().parents[2]
OLD = {"x": np.arange(1000.0)}
NEW = {"x": np.arange(2_000_000.0)}

# Writes NEW to argv[1], killing itself with SIGKILL halfway through the file.
DYING_WRITER = """
import os, signal, sys
import numpy as np
from emdb_core.io import artefacts
real = np.savez
def dying(fh, **arrays):
    real(fh, **arrays)
    fh.flush()
    fh.truncate(fh.tell() // 2)
    os.kill(os.getpid(), signal.SIGKILL)
artefacts.np.savez = dying
artefacts.write_arrays(sys.argv[1], {"x": np.arange(2_000_000.0)})
"""


def _temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


@pytest.mark.parametrize("existing", [True, False])
def test_sigkill_during_an_artefact_write_leaves_the_old_file_or_none(tmp_path, existing):
    path = tmp_path / "fit.npz"
    if existing:
        write_arrays(path, OLD)
    done = subprocess.run([sys.executable, "-c", DYING_WRITER, str(path)], cwd=REPO, capture_output=True)
    assert done.returncode == -signal.SIGKILL
    if existing:
        assert np.array_equal(read_arrays(path)["x"], OLD["x"])  # the old artefact, whole
    else:
        assert not path.exists()
    assert len(_temporaries(tmp_path)) == 1  # the dead writer's hidden temporary, never read as an artefact
    write_arrays(path, NEW)  # the re-run
    assert np.array_equal(read_arrays(path)["x"], NEW["x"])


def _disk_full_after(n_bytes: int):
    real = artefacts.np.savez

    def savez(fh, **arrays):
        class Full:
            def write(self, data):
                if fh.tell() + len(data) > n_bytes:
                    raise OSError(errno.ENOSPC, "No space left on device")
                return fh.write(data)

            def __getattr__(self, name):
                return getattr(fh, name)

        real(Full(), **arrays)

    return savez


def test_disk_full_during_a_write_keeps_the_old_artefact_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "fit.npz"
    write_arrays(path, OLD)
    monkeypatch.setattr(artefacts.np, "savez", _disk_full_after(4096))
    with pytest.raises(OSError, match="No space left"):
        write_arrays(path, NEW)
    monkeypatch.undo()
    assert np.array_equal(read_arrays(path)["x"], OLD["x"]) and _temporaries(tmp_path) == []


def test_disk_full_fails_the_step_and_the_rerun_materialises(sim, tmp_path, monkeypatch):
    instance = dg.DagsterInstance.ephemeral()
    register(instance, sim.out)
    resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(tmp_path)))
    key, path = "P0_01_jog_circle", tmp_path / "P0" / "01_jog_circle" / "synced_streams.npz"
    monkeypatch.setattr(artefacts.np, "savez", _disk_full_after(10_000))
    result = dg.materialize([synced_streams], partition_key=key, resources=resources, instance=instance,
                            raise_on_error=False)
    assert not result.success
    failure = next(e for e in result.all_events if e.event_type == dg.DagsterEventType.STEP_FAILURE)
    assert "No space left on device" in str(failure.step_failure_data.error)
    assert not path.exists() and _temporaries(path.parent) == []
    assert missing_assets(instance, ["synced_streams"], key) == ["synced_streams"]
    monkeypatch.undo()
    assert dg.materialize([synced_streams], partition_key=key, resources=resources, instance=instance).success
    assert read_arrays(path)["p_em"].shape == (150, 12, 3) and missing_assets(instance, ["synced_streams"], key) == []
