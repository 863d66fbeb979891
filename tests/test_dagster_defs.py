import json

import dagster as dg

from emdb_assets.assets.raw import demo_frame_preview, raw_capture_inventory
from emdb_assets.resources import BodyModelResource, CaptureRoots


def test_raw_assets_materialise_on_simulated_root(sim, tmp_path):
    roots = CaptureRoots(raw_root=str(sim.out), output_root=str(tmp_path / "out"))
    result = dg.materialize([raw_capture_inventory, demo_frame_preview],
                            resources={"roots": roots, "body_model": BodyModelResource()})
    assert result.success
    mats = {m.asset_key.path[-1]: m for m in (e.event_specific_data.materialization
                                               for e in result.get_asset_materialization_events())}
    assert mats["raw_capture_inventory"].metadata["sequences"].value == 2
    rows = json.loads((tmp_path / "out" / "raw_capture_inventory.json").read_text())
    assert [r["n_frames"] for r in rows] == [150, 150] and rows[0]["em_sensors"] == 12
    assert mats["demo_frame_preview"].metadata["body_model"].value == "procedural"
    assert list((tmp_path / "out" / "previews").glob("*.png"))
