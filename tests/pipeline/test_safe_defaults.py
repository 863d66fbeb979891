"""Safe defaults: the pickles the project reads (EMDB release records, SMPL model files) cannot run
code; nothing connects beyond loopback at run time (no downloads); services the project starts
bind to loopback (the web UI: tests/system/test_web_ui.py; the Dask cluster: here)."""

from __future__ import annotations

import os
import pickle
import shutil
import socket

import dagster as dg
import pytest
from helpers import STUDIO

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape
from emdb_assets.assets.evaluation import sequence_evaluation
from emdb_assets.assets.fitting.stages import FIT_ASSETS, stage1_fit
from emdb_assets.assets.sync import synced_streams
from emdb_assets.dask_steps import DaskStepHandler
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.body.model_files import ModelFileError, load_model_dict
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.io.errors import InputFileError


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("reader, error", [(read_emdb_pickle, InputFileError), (load_model_dict, ModelFileError)])
def test_a_malicious_pickle_cannot_run_code(tmp_path, reader, error):
    marker = tmp_path / "pwned"
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Exploit(marker)}, protocol=2))
    with pytest.raises(error, match="posix.system' is not allowed|os.system' is not allowed"):
        reader(path)
    assert not marker.exists()


@pytest.fixture()
def no_network(monkeypatch):
    """Refuses (and records) every connection or name lookup beyond loopback and Unix sockets."""
    attempts = []
    real_connect, real_connect_ex, real_getaddrinfo = (
        socket.socket.connect,
        socket.socket.connect_ex,
        socket.getaddrinfo,
    )

    def local(address) -> bool:
        return not isinstance(address, tuple) or address[0] in ("127.0.0.1", "::1", "localhost")

    def guard(real):
        def connect(self, address):
            if not local(address):
                attempts.append(address)
                raise OSError(f"test: no network beyond loopback ({address})")
            return real(self, address)
        return connect

    def getaddrinfo(host, *args, **kwargs):
        if host not in (None, "127.0.0.1", "::1", "localhost"):
            attempts.append(host)
            raise socket.gaierror(f"test: no name lookups ({host})")
        return real_getaddrinfo(host, *args, **kwargs)

    monkeypatch.setattr(socket.socket, "connect", guard(real_connect))
    monkeypatch.setattr(socket.socket, "connect_ex", guard(real_connect_ex))
    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    return attempts


def test_fitting_and_evaluation_need_no_network(sim, fitted, tmp_path, no_network):
    out = tmp_path / "out"
    shutil.copytree(fitted[0], out)
    roots = CaptureRoots(raw_root=str(sim.out), output_root=str(out), ground_truth_root=str(sim.gt_out))
    instance = dg.DagsterInstance.ephemeral()
    register(instance, sim.out)
    assets = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams, *FIT_ASSETS,
              sequence_evaluation]
    result = dg.materialize(assets, selection=[stage1_fit, sequence_evaluation], partition_key=f"P0_{STUDIO}",
                            resources=pipeline_resources(roots, BodyModelResource(torch_threads=2)), instance=instance)
    assert result.success and len(result.get_asset_materialization_events()) == 2
    assert no_network == []


def test_the_local_dask_cluster_listens_on_loopback():
    handler = DaskStepHandler(None, n_workers=1)
    with handler.connected():
        client = handler._client
        workers = client.scheduler_info()["workers"]
        addresses = [client.scheduler.address, *workers]
    assert len(workers) == 1 and all(a.startswith("tcp://127.0.0.1:") for a in addresses), addresses
