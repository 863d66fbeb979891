"""A capture of recorded motion (AMASS-layout files, ``emdb-simulate --motion``) with one blocked
subject through ``emdb-run`` (sqlite, the command as a user runs it): the other subject's
sequence is released in the same run; a rerun without an override holds the blocked one back
again, saying why, and runs nothing of it; accepted (``EMDB_ACCEPT_CHECKS``), a rerun without
``--force`` registers the shape again, runs its chain and releases it, with the acceptance in the
shape's metadata and ``release.json``."""

from __future__ import annotations

import json
import subprocess

import dagster as dg
import numpy as np
import pytest
from helpers import missing_assets, run_sim
from test_distributed import REPO, VENV, cli_env

from emdb_assets.fit_checks import ACCEPTED_KEY
from emdb_core.io.studio import read_mesh, write_mesh
from emdb_core.synthetic.recorded_motion import write_example_amass


def _emdb_run(env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([VENV / "emdb-run"], cwd=REPO, env=env, capture_output=True, text=True, timeout=1500)


@pytest.mark.slow
def test_one_blocked_subject_holds_back_only_itself_until_accepted(tmp_path):
    people = [("walk_loop", "female", 0.5), ("arm_rotations", "male", -0.5)]
    motions = [write_example_amass(tmp_path / "motions" / f"example_{activity}.npz", activity, 2.0, gender,
                                   betas=np.full(10, b), seed=i) for i, (activity, gender, b) in enumerate(people)]
    sim = run_sim(tmp_path, motions=motions)
    blocked, good = sorted(f"{s.name}_{q.name}" for s in sim.out.glob("P*") for q in s.iterdir()
                           if q.is_dir() and q.name[:2].isdigit())
    # a false alarm: the studio missed the first subject's arms (the scan ends 20 cm either side of
    # the body's midline), so the registered body lies far from the scan there, though its shape
    # is the person's
    scan_path = sim.out / blocked.split("_")[0] / "studio" / "scan.ply"
    scan = read_mesh(scan_path)
    v, faces = np.asarray(scan.vertices), np.asarray(scan.faces)
    kept = np.abs(v[:, 0] - np.median(v[:, 0])) < 0.2
    faces = faces[kept[faces].all(axis=1)]
    write_mesh(scan_path, v[kept], (np.cumsum(kept) - 1)[faces])
    home = tmp_path / "home"
    env = cli_env(sim, tmp_path / "out", home, REPO / "dagster_home" / "dagster.yaml")

    first = _emdb_run(env)
    assert first.returncode == 1, first.stdout[-3000:]
    assert "check subject_shape fits_scan failed" in first.stdout, first.stdout[-3000:] + first.stderr[-3000:]
    release = tmp_path / "out" / "release"
    assert (release / "release.json").is_file(), first.stdout[-4000:] + first.stderr[-4000:]
    made = json.loads((release / "release.json").read_text())
    assert [s["name"] for s in made["sequences"]] == [good]  # released in the same run
    assert list(made["left_out"]) == [blocked] and "subject_shape: fits_scan" in made["left_out"][blocked]

    again = _emdb_run(env)  # no override: held back again, and nothing of it runs
    assert again.returncode == 1
    assert (f"{blocked} is blocked: subject_shape failed fits_scan (a false alarm? "
            f"EMDB_ACCEPT_CHECKS={blocked}:subject_shape:fits_scan)") in again.stderr
    assert f"sequences {blocked}" not in again.stdout
    with dg.DagsterInstance.from_config(str(home)) as instance:
        assert missing_assets(instance, ["stage1_fit"], blocked) == ["stage1_fit"]

    accepted = _emdb_run({**env, "EMDB_ACCEPT_CHECKS": f"{blocked}:subject_shape:fits_scan"})
    assert accepted.returncode == 0, accepted.stdout[-3000:] + accepted.stderr[-1500:]
    made = json.loads((release / "release.json").read_text())
    assert sorted(s["name"] for s in made["sequences"]) == sorted([blocked, good]) and made["left_out"] == {}
    entry = next(s for s in made["sequences"] if s["name"] == blocked)
    assert "subject_shape:fits_scan" in json.dumps(entry)
    with dg.DagsterInstance.from_config(str(home)) as instance:  # and in the shape's own metadata
        shape = instance.fetch_materializations(dg.AssetRecordsFilter(
            asset_key=dg.AssetKey("subject_shape"), asset_partitions=[blocked]), limit=1).records[0]
    assert "fits_scan" in str(shape.asset_materialization.metadata[ACCEPTED_KEY].value)
