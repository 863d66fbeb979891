"""Stage 3 (pixel-level refinement): the pieces against analytic answers, and the assets on a
simulated studio sequence with the tiny preset against the simulator's ground truth."""

from __future__ import annotations

import dagster as dg
import numpy as np
import pytest
import torch
import trimesh

from emdb_assets.assets.calibration import em_source_offsets, skin_to_sensor_offsets, subject_shape, synced_streams
from emdb_assets.assets.fitting import stage1_fit, stage2_fits, stage2_smoothed
from emdb_assets.assets.refinement import REFINEMENT_ASSETS
from emdb_assets.io_managers import pipeline_resources
from emdb_assets.partitions import register
from emdb_assets.resources import BodyModelResource, CaptureRoots, Stage3Resource
from emdb_core.body.model import BodyModel
from emdb_core.evaluation.results_table import from_table
from emdb_core.fitting.result import BodyFit
from emdb_core.fitting.stage3.chunks import chunk_ranges, merge_chunks
from emdb_core.fitting.stage3.config import preset
from emdb_core.fitting.stage3.fields import SdfGrid
from emdb_core.fitting.stage3.frames import Frames, scaled_intrinsics
from emdb_core.fitting.stage3.rendering import alphas, importance, sphere_interval, transmittance
from emdb_core.fitting.stage3.skinning import Skinning
from emdb_core.geometry.rotations import aa_to_matrix
from emdb_core.io.artefacts import read_table
from conftest import run_sim


@pytest.mark.parametrize("n, chunk, overlap", [(150, 80, 8), (60, 36, 8), (1000, 300, 10), (301, 300, 10), (40, 80, 8)])
def test_chunks_cover_the_sequence_with_overlaps(n, chunk, overlap):
    ranges = chunk_ranges(n, chunk, overlap)
    assert ranges[0][0] == 0 and ranges[-1][1] == n
    assert all(stop - start <= max(chunk, n if len(ranges) == 1 else 0) for start, stop in ranges)
    assert all(a[1] - b[0] >= overlap for a, b in zip(ranges, ranges[1:]))


def _fit(T: int, rng: np.random.Generator) -> BodyFit:
    return BodyFit(rng.normal(0, 0.3, (T, 3)), rng.normal(0, 0.3, (T, 69)), rng.normal(0, 1, (T, 3)), np.zeros(10),
                   "world", {"reg": rng.random(T)})


def _part(fit: BodyFit, start: int, stop: int, dt: float = 0.0) -> tuple[int, BodyFit]:
    return start, BodyFit(fit.poses_root[start:stop], fit.poses_body[start:stop], fit.trans[start:stop] + dt, fit.betas,
                          fit.frame, {k: v[start:stop] for k, v in fit.energies.items()})


def test_merging_agreeing_chunks_gives_the_fit_back():
    fit = _fit(60, np.random.default_rng(0))
    merged = merge_chunks([_part(fit, 24, 60), _part(fit, 0, 36)], 60)
    np.testing.assert_allclose(aa_to_matrix(merged.poses_body.reshape(-1, 3)), aa_to_matrix(fit.poses_body.reshape(-1, 3)),
                               atol=1e-9)
    np.testing.assert_allclose(merged.trans, fit.trans, atol=1e-12)
    np.testing.assert_allclose(merged.energies["reg"], fit.energies["reg"], atol=1e-12)


def test_merging_cross_fades_linearly_over_the_overlap():
    fit = _fit(60, np.random.default_rng(1))
    merged = merge_chunks([_part(fit, 0, 36), _part(fit, 24, 60, dt=1.0)], 60)
    w_second = (np.arange(12) + 1) / 13  # frames 24..35
    np.testing.assert_allclose(merged.trans[24:36] - fit.trans[24:36], np.repeat(w_second[:, None], 3, 1), atol=1e-12)
    np.testing.assert_allclose(merged.trans[:24], fit.trans[:24])
    np.testing.assert_allclose(merged.trans[36:], fit.trans[36:] + 1.0)
    with pytest.raises(ValueError, match="uncovered"):
        merge_chunks([_part(fit, 0, 20), _part(fit, 30, 60)], 60)


def test_sdf_grid_of_a_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    grid = SdfGrid(np.asarray(sphere.vertices), np.asarray(sphere.faces), res=48)
    x = torch.tensor([[0.15, 0.0, 0.0], [0.0, 0.0, -0.2], [0.0, 0.4, 0.0], [0.0, 0.0, 1.2]])
    np.testing.assert_allclose(grid(x).numpy(), [-0.15, -0.1, 0.1, 0.9], atol=0.005)  # the last lies outside the grid


def test_inverse_skinning_recovers_the_canonical_points():
    model = BodyModel("female")
    betas = np.linspace(-1, 1, 10)
    skin = Skinning(model, betas)
    rng = np.random.default_rng(2)
    A = skin.transforms(torch.as_tensor(rng.normal(0, 0.4, (1, 3)), dtype=torch.float32),
                        torch.as_tensor(rng.normal(0, 0.3, (1, 69)), dtype=torch.float32), torch.tensor([[0.3, 1.0, -2.0]]))
    frame = skin.frame(A)
    x_c = frame.to_canonical(frame.anchors)  # the anchors' own skinning weights
    np.testing.assert_allclose(x_c.numpy(), skin.rest[skin.ids].numpy(), atol=1e-3)  # the anchor itself dominates its weights
    near = frame.anchors + torch.as_tensor(rng.normal(0, 0.003, frame.anchors.shape), dtype=torch.float32)
    assert float((frame.to_canonical(near) - skin.rest[skin.ids]).norm(dim=-1).median()) < 0.01


def test_volume_rendering_of_a_constant_slab():
    t = torch.linspace(1.0, 2.0, 65)[:-1].expand(3, -1)
    sigma = torch.tensor([0.5, 2.0, 10.0])[:, None].expand(-1, 64)
    a = alphas(sigma, t, torch.full((3,), 2.0))
    opacity = 1 - transmittance(a)[:, -1]
    np.testing.assert_allclose(opacity.numpy(), 1 - np.exp(-np.array([0.5, 2.0, 10.0])), rtol=1e-5)


def test_sphere_interval_and_importance_sampling():
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 2.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    t0, t1, hit = sphere_interval(o, d, torch.zeros(3), 1.0)
    np.testing.assert_allclose(t0[0].item(), 2.0, atol=1e-6)
    np.testing.assert_allclose(t1[0].item(), 4.0, atol=1e-6)
    assert hit.tolist() == [True, False]
    bins = torch.linspace(0, 1, 11)[:-1][None]
    w = torch.zeros(1, 10)
    w[0, 6] = 1.0
    samples = importance(bins, w, torch.ones(1), 200, torch.Generator().manual_seed(0))
    assert float(((samples >= 0.6) & (samples <= 0.7)).float().mean()) > 0.99


def test_rays_of_the_principal_point_follow_the_optical_axis():
    K = scaled_intrinsics(np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]]), 0.5)
    np.testing.assert_allclose(K[:2, 2], [39.5, 29.5])
    T = np.eye(4)[None].repeat(1, 0)
    T[0, :3, :3] = aa_to_matrix(np.array([0.0, np.pi / 2, 0.0]))
    T[0, :3, 3] = [1.0, 2.0, 3.0]
    frames = Frames(np.zeros((1, 60, 80, 3)), np.zeros((1, 60, 80), bool), np.array([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]]),
                    T, np.arange(1))
    o, d = frames.rays(0, np.array([30 * 80 + 40]))
    np.testing.assert_allclose(o[0].numpy(), [1, 2, 3])
    np.testing.assert_allclose(d[0].numpy(), T[0, :3, 2], atol=1e-6)


def test_presets_and_bad_settings():
    assert preset("full").lr == 5e-4 and preset("full").milestones == (200, 500)
    assert (preset("full").lambda_rgb, preset("full").lambda_eik, preset("full").lambda_reg) == (1.0, 0.1, 10.0)
    assert Stage3Resource().config("cpu").max_width == preset("tiny").max_width
    assert Stage3Resource().config("cuda").epochs == preset("full").epochs
    with pytest.raises(ValueError, match="unknown stage 3 preset"):
        preset("huge")
    with pytest.raises(ValueError, match="unknown stage 3 settings"):
        preset("tiny", rays=3)
    with pytest.raises(ValueError, match="chunk_overlap"):
        preset("tiny", chunk_frames=10)


@pytest.fixture(scope="module")
def refined(tmp_path_factory):
    """A 2 s studio sequence: calibration, stages 1-2 and stage 3 (tiny preset, two chunks of 36
    frames) materialised; the output root and the materialisation events."""
    root = tmp_path_factory.mktemp("stage3")
    sim = run_sim(root, sequences=1, seconds=2.0)
    instance = dg.DagsterInstance.ephemeral()
    register(instance, sim.out)
    out = root / "outputs"
    resources = pipeline_resources(CaptureRoots(raw_root=str(sim.out), output_root=str(out),
                                                ground_truth_root=str(sim.gt_out)),
                                   BodyModelResource(torch_threads=2), Stage3Resource(preset="tiny", chunk_frames=36))
    assets = [em_source_offsets, subject_shape, skin_to_sensor_offsets, synced_streams, stage1_fit, stage2_fits[0],
              stage2_smoothed, *REFINEMENT_ASSETS]
    assert dg.materialize(assets, selection=[em_source_offsets], resources=resources, instance=instance).success
    result = dg.materialize(assets, selection=assets[1:], partition_key="P0_seq00_arm_rotations", resources=resources,
                            instance=instance)
    assert result.success
    events = {e.asset_key.to_user_string(): e.event_specific_data.materialization.metadata
              for e in result.get_asset_materialization_events()}
    steps = [e.step_key for e in result.all_events if e.event_type_value == "STEP_SUCCESS"]
    return out / "P0" / "seq00_arm_rotations", events, steps


@pytest.mark.slow
def test_stage3_runs_one_step_per_chunk(refined):
    folder, events, steps = refined
    chunk_steps = sorted(s for s in steps if "stage3_chunk" in s)
    assert chunk_steps == ["stage3_fit.stage3_chunk[frames_00000_00036]", "stage3_fit.stage3_chunk[frames_00024_00060]"]
    assert sorted(p.name for p in (folder / "stage3_fit_steps").iterdir()) == [
        "stage3_chunk_frames_00000_00036_result.npz", "stage3_chunk_frames_00024_00060_result.npz",
        "stage3_plan_result_frames_00000_00036.npz", "stage3_plan_result_frames_00024_00060.npz"]
    meta = events["stage3_fit"]
    assert meta["chunks"].value == 2 and meta["frames"].value == 60
    assert "data:image/png;base64" in meta["rendered_frame"].value and "data:image/png;base64" in meta["loss_curves"].value
    fit = BodyFit.load(folder / "stage3_fit.npz")
    assert fit.n_frames == 60 and fit.frame == "world" and np.isfinite(fit.poses_body).all()


@pytest.mark.slow
def test_stage3_explains_the_silhouette_without_losing_accuracy(refined):
    """On the capture bench (a clothed person, not an SMPL body) the tiny preset's rendered human
    explains the person mask better than stage 2's mesh (IoU 0.85 against 0.74 measured), its own
    mesh stays as good (0.73), its MPJPE-PA within 0.5 mm of stage 2's and EMP's jitter below half
    of stage 2's. It does not lower stage 3's jitter before smoothing here (121 against 107
    measured; it did, 192 against 236, on the old white-noise bench): issue 16 is to make it."""
    folder, events, _ = refined
    s3 = np.load(folder / "stage3_fit.npz")
    iou2, iou3, iou_r = s3["iou_stage2"].mean(), s3["iou_mesh"].mean(), s3["iou_render"].mean()
    results = from_table(read_table(folder / "stage3_evaluation.parquet"))
    acc = {m: r[0] for (p, m), r in results.items() if p == "accuracy"}
    mpjpe = {m: float(r.per_frame["mpjpe_pa_mm"].mean()) for m, r in acc.items()}
    jitter = {m: r.per_sequence["jitter"] for m, r in acc.items()}
    measured = {"iou": (iou2, iou3, iou_r), "mpjpe": mpjpe, "jitter": jitter}
    assert iou_r > iou2 + 0.05 and iou3 > iou2 - 0.03, measured
    assert jitter["stage3_fit"] < 1.3 * jitter["stage2_fit"], measured
    assert jitter["emp_fit"] < 0.5 * jitter["stage2_fit"], measured
    assert mpjpe["stage3_fit"] < mpjpe["stage2_fit"] + 0.5, measured
    assert mpjpe["emp_fit"] < mpjpe["stage2_fit"] + 0.5, measured
    chunk = np.load(folder / "stage3_fit_steps" / "stage3_chunk_frames_00000_00036_result.npz")
    assert chunk["curve_total"][-1] < chunk["curve_total"][0]
