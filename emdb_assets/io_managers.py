"""IO managers of the project's artefacts: one file per asset partition under the output root.

Layout (``{outputs}`` is ``CaptureRoots.output_root``):

- a ``sequence`` partition ``P0_01_jog`` -> ``{outputs}/P0/01_jog/{asset}.{ext}``
- a ``subject`` partition ``P0`` -> ``{outputs}/P0/{asset}.{ext}``
- unpartitioned -> ``{outputs}/{folder}/{asset}.{ext}``, ``folder`` from the asset's definition
  metadata ``emdb/folder`` (default ``dataset``)

``io_manager`` (the default) stores arrays as ``.npz``: a value with ``arrays()`` (the core's result
types) or a ``dict`` of arrays; a consumer gets the type it annotates (through its
``from_arrays``), else a ``dict``. ``table_io_manager`` stores ``pyarrow.Table`` as Parquet.
Both write atomically and validate on read (:mod:`emdb_core.io.artefacts`); nothing is pickled.
An unpartitioned consumer of a partitioned artefact annotates ``dict[str, T]`` and gets
``{partition key: value}`` for every partition. The release's images, pickles and videos are
written by their assets as files in the EMDB layout, not through an IO manager.
"""

import typing
from pathlib import Path

import dagster as dg
import pyarrow as pa

from emdb_assets.partitions import subject_partitions
from emdb_assets.resources import BodyModelResource, CaptureRoots, Stage3Resource
from emdb_core.ingest.fingerprint import file_sha256
from emdb_core.ingest.layout import check_subject, split_sequence_key
from emdb_core.io.artefacts import read_arrays, read_artefact, read_table, write_arrays, write_table

FOLDER_KEY = "emdb/folder"


def artefact_path(outputs: Path, name: str, partition_key: str | None, level: str, ext: str,
                  folder: str = "dataset") -> Path:
    """Where the artefact ``name`` of one partition lives; ``level`` is "sequence", "subject" or
    "dataset" (unpartitioned)."""
    if level == "sequence":
        subject, sequence = split_sequence_key(partition_key)
        return outputs / subject / sequence / f"{name}.{ext}"
    if level == "subject":
        return outputs / check_subject(partition_key) / f"{name}.{ext}"
    return outputs / folder / f"{name}.{ext}"


def _level(context: dg.InputContext | dg.OutputContext) -> str:
    """The partition level of the asset stored (an output) or loaded (an input's upstream asset)."""
    try:
        partitions_def = context.asset_partitions_def
    except dg.DagsterInvariantViolationError:  # not partitioned
        return "dataset"
    return "subject" if partitions_def == subject_partitions else "sequence"


def _value_type(context: dg.InputContext, several: bool) -> object:
    """The annotated type of one partition's value (``T`` of ``dict[str, T]`` when ``several``)."""
    t = context.dagster_type.typing_type
    if several and typing.get_origin(t) is dict:
        return typing.get_args(t)[1]
    return t


class _ArtefactIOManager(dg.ConfigurableIOManager):
    """File layout, metadata and multi-partition loading shared by the two formats."""

    roots: dg.ResourceDependency[CaptureRoots]
    extension: typing.ClassVar[str]

    def _path(self, output: dg.OutputContext, level: str, partition_key: str | None) -> Path:
        folder = (output.definition_metadata or {}).get(FOLDER_KEY, "dataset")
        return artefact_path(self.roots.outputs, output.asset_key.path[-1], partition_key, level, self.extension,
                             folder)

    def handle_output(self, context: dg.OutputContext, obj: object) -> None:
        if obj is None:
            return
        level = _level(context)
        path = self._path(context, level, context.asset_partition_key if level != "dataset" else None)
        self.write(path, obj)
        context.add_output_metadata({"path": dg.MetadataValue.path(str(path)), "bytes": path.stat().st_size,
                                     "sha256": file_sha256(path)})

    def load_input(self, context: dg.InputContext) -> object:
        upstream, level = context.upstream_output, _level(context)
        several = level != "dataset" and not context.has_partition_key
        typ = _value_type(context, several)
        if several:  # an aggregate of the partitions there are: one blocked or failed leaves only itself out
            paths = {key: self._path(upstream, level, key) for key in sorted(context.asset_partition_keys)}
            missing = [key for key, path in paths.items() if not path.exists()]
            if missing:
                context.log.warning(f"{upstream.asset_key.to_user_string()} is not materialised for {missing}: "
                                    "left out")
            return {key: self.read(path, typ) for key, path in paths.items() if key not in missing}
        key = context.asset_partition_key if level != "dataset" else None
        return self.read(self._path(upstream, level, key), typ)

    def write(self, path: Path, obj: object) -> None:
        raise NotImplementedError

    def read(self, path: Path, typ: object) -> object:
        raise NotImplementedError


class ArrayIOManager(_ArtefactIOManager):
    """Arrays as ``.npz`` with a content checksum (see the module docstring)."""

    extension: typing.ClassVar[str] = "npz"

    def write(self, path: Path, obj: object) -> None:
        arrays = obj.arrays() if hasattr(obj, "arrays") else obj
        if not isinstance(arrays, dict):
            raise TypeError(f"{path.name}: an array artefact is a dict of arrays or has arrays(), got {type(obj)}")
        write_arrays(path, arrays)

    def read(self, path: Path, typ: object) -> object:
        return read_artefact(path, typ) if hasattr(typ, "from_arrays") else read_arrays(path)


class TableIOManager(_ArtefactIOManager):
    """``pyarrow.Table`` as Parquet with page checksums."""

    extension: typing.ClassVar[str] = "parquet"

    def write(self, path: Path, obj: object) -> None:
        if not isinstance(obj, pa.Table):
            raise TypeError(f"{path.name}: a table artefact is a pyarrow.Table, got {type(obj)}")
        write_table(path, obj)

    def read(self, path: Path, typ: object) -> object:
        return read_table(path)


class StepIOManager(dg.ConfigurableIOManager):
    """Outputs of the ops inside a graph-backed asset (stage 3's chunk plan and chunk fits), as
    ``.npz`` like :class:`ArrayIOManager`: ``{outputs}/P0/01_jog/{asset}_steps/{op}[_{mapping key
    of a mapped step}]_{output}[_{mapping key of a dynamic output}].npz`` of the run's sequence
    partition. Values are dicts of arrays."""

    roots: dg.ResourceDependency[CaptureRoots]
    asset: str = "stage3_fit"

    def _path(self, partition_key: str, output: dg.OutputContext) -> Path:
        subject, sequence = split_sequence_key(partition_key)
        step = output.step_key.split(".")[-1].replace("[", "_").replace("]", "")  # a mapped step names its key
        name = f"{step}_{output.name}" + (f"_{output.mapping_key}" if output.mapping_key else "")
        return self.roots.outputs / subject / sequence / f"{self.asset}_steps" / f"{name}.npz"

    def handle_output(self, context: dg.OutputContext, obj: dict) -> None:
        path = self._path(context.partition_key, context)
        write_arrays(path, obj)
        context.add_output_metadata({"path": dg.MetadataValue.path(str(path)), "sha256": file_sha256(path)})

    def load_input(self, context: dg.InputContext) -> dict:
        return read_arrays(self._path(context.partition_key, context.upstream_output))


def pipeline_resources(roots: CaptureRoots | None = None, body_model: BodyModelResource | None = None,
                       stage3: Stage3Resource | None = None) -> dict[str, dg.ConfigurableResource]:
    """Every resource the assets use: the roots, the body model, stage 3's settings and the IO
    managers on those roots."""
    roots = roots or CaptureRoots()
    return {"roots": roots, "body_model": body_model or BodyModelResource(), "stage3": stage3 or Stage3Resource(),
            "io_manager": ArrayIOManager(roots=roots), "table_io_manager": TableIOManager(roots=roots),
            "step_io_manager": StepIOManager(roots=roots)}

