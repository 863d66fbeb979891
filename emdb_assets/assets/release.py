"""Release assets: the EMDB1/EMDB2 splits (computed criteria), each sequence's release folder in
the EMDB format, the release index (read back with the public evaluation code's loading logic)
and the dataset statistics.

The released reference is :data:`RELEASED_FIT`, EMP's final fit ``emp_fit``; ``release.json``
beside the sequence folders records which fit, stage 3 preset, body model and code version made
each sequence.
"""

import json
from collections.abc import Iterable

import dagster as dg
import numpy as np
import pandas as pd
import pyarrow as pa

from emdb_assets.assets.fitting.refinement import PRESET_KEY, REFINEMENT, REFINEMENT_ASSETS, emp_fit
from emdb_assets.assets.raw import body_model_files
from emdb_assets.fit_checks import left_out, release_gate
from emdb_assets.io_managers import FOLDER_KEY
from emdb_assets.metadata import Pictures, overlay_png, table
from emdb_assets.partitions import sequence_keys, sequence_partitions
from emdb_assets.paths import location, sequence_paths
from emdb_assets.resources import BodyModelResource, CaptureRoots
from emdb_core.atomic import atomic_write_bytes, atomic_write_json
from emdb_core.body.sequence import SmplSequence, pose
from emdb_core.evaluation.against_reference import reference_sequence
from emdb_core.geometry.camera import project
from emdb_core.ingest import layout
from emdb_core.ingest.fingerprint import file_sha256
from emdb_core.ingest.inventory import sequence_meta
from emdb_core.ingest.layout import sequence_key, split_sequence_key
from emdb_core.io.emdb_pickle import EMDB_FPS, release_pickle
from emdb_core.io.errors import InputFileError
from emdb_core.io.record3d import R3DReader
from emdb_core.io.release_reader import SPLITS, load_sequence, sequence_roots
from emdb_core.release.compatibility import layout_problems
from emdb_core.release.export import export_sequence, release_record
from emdb_core.release.provenance import code_version
from emdb_core.release.splits import SplitConfig, choose_splits, sequence_features
from emdb_core.release.statistics import SequenceInfo, release_statistics, statistics_markdown
from emdb_core.release.viewer import write_viewer
from emdb_core.release.visibility import mask_visibility
from emdb_core.render.plots import histogram_png
from emdb_core.sync.streams import SyncedStreams

RELEASED_FIT = emp_fit.key.to_user_string()
REFINED_FIT = REFINEMENT_ASSETS[0].key.to_user_string()  # what EMP smooths: temporal_fit or stage3_fit
RELEASE_CHAIN = ["stage1_fit", "stage2_fit", REFINED_FIT, RELEASED_FIT]  # the fits EMP is made from
GATED = ["subject_shape", *RELEASE_CHAIN]  # what a sequence's release waits on: no failed blocking check
PROVENANCE_KEY = "provenance"  # release_sequence's metadata entry gathered into release.json
# kp2d is the reprojection of the released joints themselves, stored in float32: they may differ by
# rounding, far below half a pixel, and by nothing else
KP2D_MATCH_PX = 0.5


class SplitsConfig(dg.Config):
    """The documented criteria of :mod:`emdb_core.release.splits`."""

    emdb1_fraction: float = SplitConfig.emdb1_fraction
    min_root_path_m: float = SplitConfig.min_root_path_m
    min_camera_path_m: float = SplitConfig.min_camera_path_m


def split_members(split: pa.Table) -> list[str]:
    """Sequence keys of a split table (its rows are the members)."""
    return [str(n) for n in split.column("name").to_pylist()]


def left_out_table(context: dg.AssetExecutionContext, present: Iterable[str]
                   ) -> tuple[dict[str, str], dg.TableMetadataValue]:
    """The registered sequences an aggregate leaves out (not in ``present``) and why
    (:func:`~emdb_assets.fit_checks.left_out`), logged as warnings, and as a table for its metadata."""
    why = left_out(context.instance, present, GATED)
    for name, reason in why.items():
        context.log.warning(f"{context.op_execution_context.op.name} leaves out {name}: {reason}")
    return why, table(pd.DataFrame(list(why.items()), columns=["sequence", "why"]))


SPLIT_DESCRIPTIONS = {"emdb1": "EMDB1: the most challenging in-the-wild sequences by a computed difficulty score.",
                      "emdb2": "EMDB2: in-the-wild sequences with meaningful global trajectories."}


@dg.multi_asset(group_name="release", outs={
    f"{split}_split": dg.AssetOut(code_version="4", io_manager_key="table_io_manager", metadata={FOLDER_KEY: "reports"},
                                  description=SPLIT_DESCRIPTIONS[split]) for split in SPLITS},
                ins={"released_fit": dg.AssetIn(RELEASED_FIT)}, deps=[body_model_files])
def emdb_splits(context: dg.AssetExecutionContext, config: SplitsConfig, roots: CaptureRoots,
                body_model: BodyModelResource, released_fit: dict[str, SmplSequence],
                synced_streams: dict[str, SyncedStreams]):
    """Both splits from one table of per-sequence criteria of the released fit; each split's table
    holds the criteria rows of its members (``reports/emdb{1,2}_split.parquet``)."""
    cfg = SplitConfig(config.emdb1_fraction, config.min_root_path_m, config.min_camera_path_m)
    model_for = body_model.loader()
    features = []
    for key, seq in released_fit.items():
        r3d = R3DReader(sequence_paths(roots, key)["raw"] / layout.PHONE_R3D)
        features.append(sequence_features(key, location(roots, key), seq.poses_body, pose(seq, model_for).joints,
                                          r3d.T_cam_world(), synced_streams[key].keypoints_2d, r3d.meta.fps, cfg))
    rows = choose_splits(features, cfg)
    _, unused = left_out_table(context, released_fit)
    header = ["name", "location", "difficulty", "pose_spread_rad", "occlusion", "local_speed_m_s", "root_path_m",
              "camera_path_m", "emdb1", "emdb2"]
    criteria = table(pd.DataFrame(rows, columns=header))
    schema = pa.Table.from_pylist(rows).schema if rows else pa.schema([("name", pa.string())])
    for split in SPLITS:
        members = [r for r in rows if r[split]]
        yield dg.Output(pa.Table.from_pylist(members, schema=schema), output_name=f"{split}_split", metadata={
            "sequences": len(members), "frames": sum(r["n_frames"] for r in members),
            "members": ", ".join(r["name"] for r in members) or "none", "criteria": criteria, "left_out": unused})


@dg.asset(group_name="release", code_version="6", partitions_def=sequence_partitions,
          ins={"released_fit": dg.AssetIn(RELEASED_FIT)}, deps=[body_model_files])
def release_sequence(context: dg.AssetExecutionContext, roots: CaptureRoots, body_model: BodyModelResource,
                     released_fit: SmplSequence, emdb1_split: pa.Table,
                     emdb2_split: pa.Table) -> dg.MaterializeResult:
    """The sequence's EMDB release folder: ``images/%05d.jpg``, ``{name}_data.pkl`` (the released
    fit in the phone's world, ARKit cameras, kp2d from its joints, visibility from the masks, the
    split flags), ``{name}_video.mp4`` (RGB beside the body drawn over it) and ``{name}_viewer.html``
    (the browser viewer, :mod:`emdb_core.release.viewer`, with the studio truth where there is
    one). Refused while a fit EMP is made from failed a blocking check
    (:func:`~emdb_assets.fit_checks.release_gate`)."""
    key = context.partition_key
    accepted = release_gate(context.instance, key, GATED)
    subject, sequence = split_sequence_key(key)
    p = sequence_paths(roots, key)
    seq = released_fit
    model_for = body_model.loader()
    model = model_for(seq.gender)
    r3d = R3DReader(p["raw"] / layout.PHONE_R3D)
    good, bboxes, _ = mask_visibility(p["raw"] / layout.MASKS_DIR, r3d.n_frames, (r3d.meta.height, r3d.meta.width))
    flags = {split: key in split_members(table) for split, table in zip(SPLITS, (emdb1_split, emdb2_split))}
    record = release_record(key, seq, pose(seq, model_for).joints, r3d.meta.K, r3d.T_cam_world(),
                            (r3d.meta.width, r3d.meta.height), good, bboxes, flags["emdb1"], flags["emdb2"])

    def progress(i: int, n: int) -> None:
        if i % 100 == 0 or i == n:
            context.log.info(f"{key}: overlay video frame {i}/{n}")

    folder = export_sequence(roots.release, subject, sequence, record, r3d, model, progress)
    truth = p["ground_truth"].parent
    viewer = write_viewer(folder, model_for, truth if p["ground_truth"].is_file() else None)
    context.log.info(f"{key}: viewer written to {viewer}")
    mid = record["n_frames"] // 2
    refined = context.instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=dg.AssetKey(REFINED_FIT), asset_partitions=[key]), limit=1).records
    preset = refined[0].asset_materialization.metadata.get(PRESET_KEY) if refined else None
    provenance = {"name": key, "fit": RELEASED_FIT, "refinement": REFINED_FIT,
                  "stage3_preset": preset.value if preset else "not used" if REFINEMENT != "stage3" else "unknown",
                  "body_model": model.identity(), "code_version": code_version(),
                  "accepted_checks": accepted or "none"}
    return dg.MaterializeResult(metadata={
        PROVENANCE_KEY: dg.MetadataValue.json(provenance),
        "path": dg.MetadataValue.path(str(folder)), "viewer": dg.MetadataValue.path(str(viewer)),
        "frames": record["n_frames"], "good_frames": int(good.sum()),
        **flags, "pickle_sha256": file_sha256(release_pickle(folder)),
        **Pictures.of_context(roots.outputs, context)(
            "middle_frame", *overlay_png(p["raw"], model, seq.poses_root, seq.poses_body, seq.trans, seq.betas, mid))})


def kp2d_reprojection_px(data: dict, model_for) -> float:
    """Largest distance [px] between a record's ``kp2d`` and its SMPL joints reprojected with its
    own camera (good frames)."""
    seq, T_cam_world = reference_sequence(data)
    joints = pose(seq, model_for).transformed(T_cam_world).joints
    good = data["good_frames_mask"]
    if not good.any():
        return 0.0
    return float(
        np.linalg.norm(project(data["camera"]["intrinsics"], joints[good]) - data["kp2d"][good], axis=-1).max()
    )


def release_provenance(context: dg.AssetExecutionContext, keys: list[str]) -> list[dict]:
    """Per released sequence, from its latest ``release_sequence`` materialisation: the fit, the
    stage 3 preset, the body model (file and SHA-256) and the code version that made it."""
    out = []
    for key in keys:
        records = context.instance.fetch_materializations(
            dg.AssetRecordsFilter(asset_key=release_sequence.key, asset_partitions=[key]), limit=1).records
        entry = records[0].asset_materialization.metadata.get(PROVENANCE_KEY) if records else None
        out.append(entry.value if entry else {"name": key, "fit": "unknown"})
    return out


@dg.asset(group_name="release", code_version="4", deps=[release_sequence, body_model_files],
          check_specs=[dg.AssetCheckSpec("kp2d_match_reprojected_joints", asset="emdb_release", blocking=True),
                       dg.AssetCheckSpec("public_tools_layout", asset="emdb_release", blocking=True,
                                         description="folder names, files and float32 arrays as the public "
                                                     "EMDB tools (EMDB, WHAM, TRAM, GVHMR) read them")])
def emdb_release(context: dg.AssetExecutionContext, roots: CaptureRoots,
                 body_model: BodyModelResource) -> dg.MaterializeResult:
    """The whole release read back as the public EMDB evaluation code reads it (``*/*/*_data.pkl``,
    split flags from the pickles), checked against ``docs/formats.md`` and against what the public
    tools assume (:func:`emdb_core.release.compatibility.layout_problems`); ``release/index.json`` lists it
    and ``release/release.json`` says what made each sequence (:func:`release_provenance`) and which
    registered sequences are left out, and why (a failed blocking check, a failed run)."""
    model_for = body_model.loader()
    expected = set(sequence_keys(context.instance))
    index, worst = [], 0.0
    for folder in sequence_roots(roots.release):
        data = load_sequence(folder)
        name = sequence_key(folder.parent.name, folder.name)
        if name not in expected:
            continue
        err = kp2d_reprojection_px(data, model_for)
        worst = max(worst, err)
        pkl = release_pickle(folder)
        index.append({"name": name, "n_frames": data["n_frames"], "good_frames": int(data["good_frames_mask"].sum()),
                      "emdb1": data["emdb1"], "emdb2": data["emdb2"], "gender": data["gender"],
                      "kp2d_max_error_px": err, "sha256": file_sha256(pkl)})
    if not index:
        raise InputFileError(roots.release, "no sequence is released: materialise release_sequence")
    unreleased, unreleased_table = left_out_table(context, [r["name"] for r in index])
    atomic_write_json(roots.release / "index.json", index)
    atomic_write_json(roots.release / "release.json", {
        "sequences": release_provenance(context, [r["name"] for r in index]), "left_out": unreleased})
    splits = {s: [r for r in index if r[s]] for s in SPLITS}
    problems = layout_problems(roots.release)
    return dg.MaterializeResult(
        metadata={"sequences": len(index), "frames": sum(r["n_frames"] for r in index),
                  "left_out": unreleased_table,
                  **{f"{s}_sequences": len(v) for s, v in splits.items()},
                  **{f"{s}_frames": sum(r["n_frames"] for r in v) for s, v in splits.items()},
                  "index": table(pd.DataFrame(index)),
                  "body_model": body_model.version(), "path": dg.MetadataValue.path(str(roots.release))},
        check_results=[dg.AssetCheckResult(check_name="kp2d_match_reprojected_joints", passed=worst < KP2D_MATCH_PX,
                                           metadata={"max_error_px": worst, "bound_px": KP2D_MATCH_PX}),
                       dg.AssetCheckResult(check_name="public_tools_layout", passed=not problems,
                                           metadata={"problems": "\n".join(problems) or "none"})])


@dg.asset(group_name="release", code_version="1", deps=[emdb_release])
def dataset_statistics(context: dg.AssetExecutionContext, roots: CaptureRoots) -> dg.MaterializeResult:
    """Paper Table 2 and the per-subject sequence tables of the release: subjects, sequences,
    minutes, frames per location and gender, and the sequence-length distribution."""
    index = json.loads((roots.release / "index.json").read_text())
    infos = []
    for r in index:
        subject, sequence = split_sequence_key(r["name"])
        meta = sequence_meta(roots.raw / subject / sequence)
        infos.append(SequenceInfo(subject, sequence, meta["location"], meta["activity"], r["n_frames"],
                                  float(meta.get("fps", EMDB_FPS)), r["gender"]))
    stats = release_statistics(infos)
    md = statistics_markdown(infos, stats)
    atomic_write_json(roots.reports / "dataset_statistics.json", stats)
    atomic_write_bytes(roots.reports / "dataset_statistics.md", md.encode())
    hist = histogram_png(np.array([i.seconds for i in infos]), min(10, max(len(infos), 1)), "sequence lengths",
                         "length [s]")
    return dg.MaterializeResult(metadata={
        "statistics": dg.MetadataValue.md(md), "subjects": stats["subjects"], "sequences": stats["sequences"],
        "minutes": stats["minutes"],
        **Pictures.of_context(roots.outputs, context)("sequence_length_histogram", hist, "sequence lengths"),
        "path": dg.MetadataValue.path(str(roots.reports / "dataset_statistics.md"))})
