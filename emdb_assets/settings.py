"""The settings that change what the pipeline computes, read from the environment once, when the
definitions load, and written into the code version of each asset they change.

A switch of any of them therefore shows in Dagster as it should: the assets it changes are
"code version changed" in the UI and stale to ``emdb-run`` (and what follows them, stale upstream),
and nothing else. Settings given as run or resource configuration at launch would be invisible to
Dagster's versions, so these are not.

====================== ======================= ==================================================
variable               values (default)        changes
====================== ======================= ==================================================
``EMDB_FIT_MODE``      ``fast``, ``paper``     stages 1 and 2: the solver recipe (the paper's
                       (``fast``)              L-BFGS schedule, or the faster one with the same
                                               objective, ``docs/method.md``)
``EMDB_DEVICE``        ``cpu``, ``cuda[:N]``   every optimisation on the body model (the shape's
                       (``cpu``)               registration, the fits, the refinements): another
                                               device ends the solver elsewhere
``EMDB_REFINEMENT``    ``temporal``,           what EMP is made from (unset: ``stage3`` on a
                       ``stage3``              GPU, else ``temporal``)
``EMDB_STAGE3_PRESET`` ``cpu``, ``full``       stage 3's preset (unset: ``full`` on a GPU, else
                                               ``cpu``)
``EMDB_STAGE3_EPOCHS`` an integer (0: the      stage 3's epochs per chunk
                       preset's)
``EMDB_STAGE3_CHUNK_   an integer (0: the      stage 3's chunk length in frames
FRAMES``               preset's)
====================== ======================= ==================================================

One more is read here, which changes when, not what: ``EMDB_OBSERVATION_CRON`` (default
``*/15 * * * *``), how often the observation schedules look at the raw root
(:mod:`emdb_assets.schedules`).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

from emdb_assets.dagster_internals import is_valid_cron_string
from emdb_core.fitting.stage1 import MODES
from emdb_core.fitting.stage3.config import PRESETS

REFINEMENTS = ("stage3", "temporal")
STAGE3_PRESETS = tuple(sorted(PRESETS))


@dataclass(frozen=True)
class Settings:
    """What the environment chose (see the module); a field's name is its entry in the versions."""

    fit_mode: str = "fast"
    device: str = "cpu"
    refinement: str = "temporal"
    stage3_preset: str = "cpu"
    stage3_epochs: int = 0
    stage3_chunk_frames: int = 0
    observation_cron: str = "*/15 * * * *"

    @property
    def gpu(self) -> bool:
        return self.device.startswith("cuda")

    def versioned(self, code_version: str, *fields: str) -> str:
        """``code_version`` with the values of ``fields`` that change the asset: "4+fit_mode=paper,device=cpu"."""
        values = asdict(self)
        return code_version + "+" + ",".join(f"{f}={values[f]}" for f in fields)


def _choice(env: Mapping[str, str], name: str, allowed: tuple[str, ...], default: str) -> str:
    value = env.get(name) or default
    if value not in allowed:
        raise ValueError(f"{name}={value!r}: expected one of {list(allowed)}")
    return value


def _count(env: Mapping[str, str], name: str) -> int:
    value = env.get(name) or "0"
    if not value.isdigit():
        raise ValueError(f"{name}={value!r}: expected a whole number of 0 or more (0: the preset's)")
    return int(value)


def _cron(env: Mapping[str, str], name: str, default: str) -> str:
    value = env.get(name) or default
    if not is_valid_cron_string(value):
        raise ValueError(f"{name}={value!r}: expected a cron schedule such as {default!r}")
    return value


def read_settings(env: Mapping[str, str] = os.environ) -> Settings:
    """The settings of ``env``; a value outside its range raises ``ValueError`` naming the variable."""
    device = env.get("EMDB_DEVICE") or "cpu"
    if device != "cpu" and not (device == "cuda" or (device.startswith("cuda:") and device[5:].isdigit())):
        raise ValueError(f"EMDB_DEVICE={device!r}: expected 'cpu', 'cuda' or 'cuda:N'")
    gpu = device.startswith("cuda")
    return Settings(
        fit_mode=_choice(env, "EMDB_FIT_MODE", MODES, "fast"),
        device=device,
        refinement=_choice(env, "EMDB_REFINEMENT", REFINEMENTS, "stage3" if gpu else "temporal"),
        stage3_preset=_choice(env, "EMDB_STAGE3_PRESET", STAGE3_PRESETS, "full" if gpu else "cpu"),
        stage3_epochs=_count(env, "EMDB_STAGE3_EPOCHS"),
        stage3_chunk_frames=_count(env, "EMDB_STAGE3_CHUNK_FRAMES"),
        observation_cron=_cron(env, "EMDB_OBSERVATION_CRON", Settings.observation_cron),
    )


def _settings_or_exit() -> Settings:
    """The environment's settings. In one of the project's commands (``emdb-run`` loads the
    definitions) a bad one is a line on stderr and exit code 2, as any bad input; anywhere else
    (the code server behind the UI, ``dg``) the ``ValueError``, which names the variable."""
    try:
        return read_settings()
    except ValueError as exc:
        command = Path(sys.argv[0]).name
        if not command.startswith("emdb-"):
            raise
        print(f"{command}: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


SETTINGS = _settings_or_exit()
