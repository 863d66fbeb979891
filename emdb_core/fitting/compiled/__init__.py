"""The compiled (numba) CPU kernels of stage 1's and stage 2's energies and their gradients.

- :mod:`.records`: the typed records the kernels take, and their numba types;
- :mod:`.body`: the SMPL chain, pose blend and skinning of one frame, and their reverse;
- :mod:`.sensor`: E_S1 (:class:`~.sensor.CompiledSensorEnergy`);
- :mod:`.world`: E_S2 on a fast-mode layout (:class:`~.world.CompiledWorldEnergy`);
- :mod:`.cache`: numba's cache keyed by the source of this package.

Every kernel has an explicit signature, so importing this package compiles them (about a minute
on 2 cores, once; ``scripts/setup.sh`` does it) or loads them from the cache (about 1 s). The
cache folder is named after a hash of this package's sources, so an edit of any kernel or helper
compiles them all again. Only the stages' compiled evaluators import this package.
"""

from __future__ import annotations

from pathlib import Path

from emdb_core.fitting.compiled.cache import source_keyed_cache

with source_keyed_cache(Path(__file__).parent):
    from emdb_core.fitting.compiled import body, sensor, world  # noqa: F401  (compiled here, into the keyed cache)
