import shutil
import warnings

import dagster as dg
from dagster._core.definitions.observe import observe

from emdb_assets.assets.raw import raw_rig_recording, raw_sequence, raw_subject_studio
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import CaptureRoots


def _versions(instance, key):
    out = {}
    for record in instance.fetch_observations(dg.AssetKey(key), limit=100).records:
        obs = record.asset_observation
        out.setdefault(obs.partition, obs.tags.get("dagster/data_version"))  # newest first
    return out


def test_raw_data_versions_are_content_hashes(sim, tmp_path):
    warnings.filterwarnings("ignore", category=dg.BetaWarning)
    raw = tmp_path / "raw"
    shutil.copytree(sim.out, raw)
    instance = dg.DagsterInstance.ephemeral()
    register(instance, raw)
    resources = pipeline_resources(CaptureRoots(raw_root=str(raw), output_root=str(tmp_path / "out")))
    for asset in (raw_sequence, raw_subject_studio, raw_rig_recording):
        assert observe([asset], instance=instance, resources=resources).success
    before = _versions(instance, "raw_sequence")
    assert set(before) == {"P0_00_arm_rotations", "P0_01_jog_circle"}
    wav = raw / "P0" / "01_jog_circle" / "audio.wav"
    wav.write_bytes(wav.read_bytes()[:-2] + b"\x01\x02")
    observe([raw_sequence], instance=instance, resources=resources)
    after = _versions(instance, "raw_sequence")
    assert after["P0_01_jog_circle"] != before["P0_01_jog_circle"]
    assert after["P0_00_arm_rotations"] == before["P0_00_arm_rotations"]
    studio = _versions(instance, "raw_subject_studio")  # keyed by sequence, each with its subject's fingerprint
    assert set(studio) == set(before) and len(set(studio.values())) == 1 and len(studio["P0_00_arm_rotations"]) == 82
