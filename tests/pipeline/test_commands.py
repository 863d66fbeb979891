"""Every command the project installs answers ``--help`` with plain text: exit 0, its name in the
usage line, no reStructuredText markup from the docstrings it is built from."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from emdb_core.help_text import plain
from emdb_core.io.emdb_pickle import read_emdb_pickle, write_emdb_pickle

REPO = Path(__file__).resolve().parents[2]
COMMANDS = sorted(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"])
MARKUP = re.compile(r"``|:[a-z]+:`")


def test_plain_drops_the_markup():
    assert plain("``emdb-run`` runs :func:`~emdb_assets.planning.level_runs` and :mod:`emdb_core.fitting`") == \
        "emdb-run runs level_runs and emdb_core.fitting"
    assert plain(None) == ""


def test_every_command_answers_help_in_plain_text():
    bin_dir = Path(sys.executable).parent

    def help_of(name: str) -> subprocess.CompletedProcess:
        return subprocess.run([bin_dir / name, "--help"], capture_output=True, text=True, timeout=300)

    assert {"emdb-run", "emdb-simulate", "emdb-evaluate"} <= set(COMMANDS)
    with ThreadPoolExecutor(max_workers=3) as pool:
        for name, done in zip(COMMANDS, pool.map(help_of, COMMANDS), strict=True):
            assert done.returncode == 0, (name, done.stderr[-2000:])
            assert done.stdout.startswith("usage: ") and name in done.stdout.splitlines()[0], name
            assert not MARKUP.search(done.stdout), (name, MARKUP.search(done.stdout).group())


def test_render_frame_reports_a_missing_folder_or_frame_in_one_line(sim, tmp_path):
    """emdb-render-frame on a folder that is not there, on a frame past the recording's end and with
    a ground truth whose kp2d are NaN, huge or missing: exit code 2 and one line naming the path
    (and the field), no traceback."""
    command = [Path(sys.executable).parent / "emdb-render-frame"]
    seq = sim.out / "P0" / "00_arm_rotations"
    truth = read_emdb_pickle(sim.gt_out / "P0" / seq.name / f"P0_{seq.name}_data.pkl")
    bad_truths = []
    for name, kp2d, message in (("nan", np.nan, "kp2d must be finite floats"),
                                ("huge", 1e300, "kp2d reaches 1e+300, beyond 1e+06"),
                                ("missing", None, "missing keys ['kp2d']")):
        record = dict(truth)
        if kp2d is None:
            del record["kp2d"]
        else:
            record["kp2d"] = np.full_like(truth["kp2d"], kp2d, dtype=np.float64)
        write_emdb_pickle(tmp_path / f"{name}.pkl", record)
        bad_truths.append(([str(seq), "--frame", "1", "--gt", str(tmp_path / f"{name}.pkl")],
                           f"{tmp_path / name}.pkl: {message}"))
    for args, expected in ((["/no/such/sequence"], "/no/such/sequence: sequence folder not found"),
                           ([str(seq), "--frame", "100000"], f"{seq}/phone.r3d [frame]: no frame 100000"),
                           *bad_truths):
        done = subprocess.run([*command, *args, "--out", str(tmp_path / "f.png")], capture_output=True, text=True,
                              timeout=300)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, done.stderr[-2000:]
        assert lines[0].startswith(f"emdb-render-frame: error: {expected}"), lines
    assert not (tmp_path / "f.png").exists()


def test_gallery_names_a_bad_dagster_home_in_one_line(tmp_path):
    """emdb-gallery with DAGSTER_HOME unset, relative or not a folder: exit code 2, one line."""
    import os
    command = [Path(sys.executable).parent / "emdb-gallery", "--out", str(tmp_path / "g")]
    env = {k: v for k, v in os.environ.items() if k != "DAGSTER_HOME"}
    for home, expected in ((None, "is not set"), ("dagster_home", "dagster_home is a relative path"),
                           (str(tmp_path / "none"), f"{tmp_path / 'none'} is not a folder")):
        done = subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=tmp_path,
                              env=env if home is None else {**env, "DAGSTER_HOME": home})
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, done.stderr[-2000:]
        assert lines[0].startswith(f"emdb-gallery: DAGSTER_HOME {expected}"), lines
