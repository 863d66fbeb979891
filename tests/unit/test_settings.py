"""A bad setting stops ``emdb-run`` (the command that loads the definitions) in one line, exit
code 2, naming the variable."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

VENV = Path(sys.executable).parent


def test_emdb_run_refuses_a_bad_setting_in_one_line(tmp_path):
    env = {**os.environ, "EMDB_FIT_MODE": "quick", "DAGSTER_HOME": str(tmp_path)}
    done = subprocess.run([VENV / "emdb-run"], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr[-2000:]
    assert done.stderr.strip().splitlines() == ["emdb-run: EMDB_FIT_MODE='quick': expected one of ['fast', 'paper']"]
