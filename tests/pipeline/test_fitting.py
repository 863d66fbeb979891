"""Stages 1 and 2 end to end on the simulated capture (paper noise), through the Dagster assets,
against the simulator's ground truth with the metrics of ``docs/metrics.md``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import MOVING, STUDIO, picture, table_column

from emdb_core.body.model import BodyModel, numpy_forward
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation import global_metrics as G
from emdb_core.evaluation import metrics as M
from emdb_core.fitting.inputs import load_sequence_inputs
from emdb_core.fitting.stage1 import Stage1Config, fit_stage1
from emdb_core.fitting.stage2 import Stage2Config, fit_stage2
from emdb_core.io.artefacts import read_arrays, write_arrays
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.io.errors import InputFileError
from emdb_core.sensors.body_sensors import BodySensors

ABLATIONS = ("stage2_fit_no_rec", "stage2_fit_no_prior")
FITS = {STUDIO: ("stage1_fit", "stage2_fit", *ABLATIONS, "stage2_smoothed"),  # ablations: studio sequences only
        MOVING: ("stage1_fit", "stage2_fit", "stage2_smoothed")}


def _joints(model, fit):
    return numpy_forward(model, fit["poses_root"], fit["poses_body"], fit["trans"], fit["betas"])


@pytest.fixture(scope="module")
def evaluated(sim, fitted):
    """Per sequence and fit: MPJPE-PA [mm], MPJAE-PA [deg], jitter, aligned and absolute root errors [mm]."""
    out, _ = fitted
    model = BodyModel("male")
    table = {}
    for seq in (STUDIO, MOVING):
        gt = read_emdb_pickle(sim.gt_out / "P0" / seq / f"P0_{seq}_data.pkl")
        g = numpy_forward(model, gt["smpl"]["poses_root"], gt["smpl"]["poses_body"], gt["smpl"]["trans"],
                          gt["smpl"]["betas"])
        for name in FITS[seq]:
            p = _joints(model, np.load(out / "P0" / seq / f"{name}.npz"))
            table[seq, name] = {
                "mpjpe_pa": M.mpjpe_pa_mm(p["joints"], g["joints"]).mean(),
                "mpjae_pa": M.mpjae_pa_deg(p["rot_global"], g["rot_global"], p["joints"], g["joints"]).mean(),
                "jitter": M.jitter(p["joints"]),
                "root_aligned": 1000 * G.root_trajectory_error_m(p["joints"][:, 0], g["joints"][:, 0]).mean(),
                "root_world": 1000 * np.linalg.norm(p["joints"][:, 0] - g["joints"][:, 0], axis=1).mean()}
    return table


def test_stage_accuracy_within_the_papers_figures(evaluated):
    s1, s2 = evaluated[STUDIO, "stage1_fit"], evaluated[STUDIO, "stage2_fit"]
    assert s1["mpjpe_pa"] <= 26.0 and s1["mpjae_pa"] <= 10.9
    assert s2["mpjpe_pa"] <= 23.7 and s2["mpjae_pa"] <= 10.5
    assert s2["root_world"] < 100.0 < s1["root_world"]  # stage 1 lives in EM-local space


def test_stage2_tracks_the_root_better_than_stage1(evaluated):
    s1, s2 = evaluated[MOVING, "stage1_fit"], evaluated[MOVING, "stage2_fit"]
    assert s2["root_aligned"] < 0.5 * s1["root_aligned"]
    assert s2["root_aligned"] < 100.0


def test_each_ablation_is_worse_than_full_stage2(evaluated):
    full = evaluated[STUDIO, "stage2_fit"]["mpjpe_pa"]
    assert evaluated[STUDIO, "stage2_fit_no_rec"]["mpjpe_pa"] > full
    assert evaluated[STUDIO, "stage2_fit_no_prior"]["mpjpe_pa"] > full


def test_ablations_are_not_fitted_outside_the_studio_by_default(fitted):
    out, events = fitted
    for name in ABLATIONS:
        assert events[MOVING][name]["fitted"].value.startswith("no: an ablation, fitted only on studio (MVS)")
        assert not (out / "P0" / MOVING / f"{name}.npz").exists()
        checks = [e for (n, _), e in events[MOVING, "checks"].items() if n == name]
        assert len(checks) == 4 and all(e.passed and e.metadata["evaluated"].value.startswith("no: not fitted")
                                        for e in checks)


def test_smoothing_reduces_jitter(evaluated):
    for seq in (STUDIO, MOVING):
        assert evaluated[seq, "stage2_smoothed"]["jitter"] < 0.5 * evaluated[seq, "stage2_fit"]["jitter"]


def test_fit_metadata(fitted):
    _, events = fitted
    meta = events[STUDIO]
    assert picture(meta["stage2_fit"], "residuals_per_frame").std() > 0
    energies = meta["stage2_fit"]["energies"]
    terms = table_column(energies, "term")
    assert {"2d", "pcl", "rec_star", "prior"} <= set(terms)
    # the table's sums add up to the fit's objective
    assert sum(table_column(energies, "sum")) == pytest.approx(meta["stage2_fit"]["objective"].value, rel=1e-6)
    assert meta["stage2_fit"]["seconds_per_frame"].value > 0 and meta["stage1_fit"]["evaluations"].value > 0


def test_every_fit_passes_its_checks_with_room_and_names_its_body_model(fitted):
    _, events = fitted
    for seq in (STUDIO, MOVING):
        checks = {(n, c): e for (n, c), e in events[seq, "checks"].items() if n in FITS[seq]}
        assert {n for n, _ in checks} == set(FITS[seq])
        assert all(e.passed for e in checks.values()), [k for k, e in checks.items() if not e.passed]
        for name in FITS[seq]:
            meta = events[seq][name]
            assert meta["failed_blocking_checks"].value == "none"
            assert meta["body_model"].value.startswith("procedural PROCEDURAL_MALE_v")
        world = [checks[n, "near_depth_points"].metadata for n in FITS[seq] if n != "stage1_fit"]
        assert all(m["median_distance_mm"].value < 30 and m["share_within_bound"].value == 1.0 for m in world)
        assert "near_depth_points" not in {c for n, c in checks if n == "stage1_fit"}  # EM-local: no depth
        if seq == STUDIO:  # with ground truth: MPJPE-PA under the paper's figure of each fit
            accuracy = {n: checks[n, "studio_accuracy"].metadata for n in FITS[seq]}
            assert all(m["mpjpe_pa_mm"].value < m["paper_mpjpe_pa_mm"].value for m in accuracy.values())
            assert accuracy["stage2_fit_no_prior"]["paper_mpjpe_pa_mm"].value == 35.4
        steps = [checks[n, "finite_and_bounded"].metadata["max_root_step_m"].value for n in FITS[seq]]
        assert max(steps) < 0.2


def test_offsets_of_other_sensors_are_rejected(sim, fitted, tmp_path):
    out, _ = fitted
    art = out / "P0" / STUDIO
    offsets = read_arrays(art / "skin_to_sensor_offsets.npz")
    offsets["sensor_names"] = offsets["sensor_names"][::-1]
    bad = tmp_path / "offsets.npz"
    write_arrays(bad, offsets)
    with pytest.raises(InputFileError, match="offsets.npz.*differ"):
        load_sequence_inputs(sim.out / "P0" / STUDIO, art / "synced_streams.npz", art / "subject_shape.npz", bad)
    with pytest.raises(InputFileError, match="missing.npz: artefact not found"):
        load_sequence_inputs(sim.out / "P0" / STUDIO, tmp_path / "missing.npz", art / "subject_shape.npz", bad)


def test_fast_mode_matches_the_paper_recipe(sim, fitted):
    """On a clip, fast reaches the paper recipe's objective (or lower) and its accuracy (or better)."""
    out, _ = fitted
    torch.set_num_threads(2)
    n = 12
    seq_dir = sim.out / "P0" / STUDIO
    art = out / "P0" / STUDIO
    whole = load_sequence_inputs(seq_dir, art / "synced_streams.npz", art / "subject_shape.npz",
                                 art / "skin_to_sensor_offsets.npz")
    sensors = BodySensors(BodyModel("male"))
    s1 = {m: fit_stage1(sensors, whole, Stage1Config(mode=m)) for m in ("paper", "fast")}
    assert s1["fast"].objective <= s1["paper"].objective
    inputs = whole.take(slice(0, n))
    s1_clip = s1["fast"].select(slice(0, n))
    logged = {"paper": [], "fast": []}
    s2 = {m: fit_stage2(sensors, inputs, s1_clip, Stage2Config(mode=m), logged[m].append) for m in ("paper", "fast")}
    assert [line.split(" in ")[0] for line in logged["paper"]] == ["stage 2: 10/12 frames", "stage 2: 12/12 frames"]
    assert logged["fast"][-1].startswith("stage 2: 12/12 frames in ")  # one batch of 128 frames at most
    assert s2["fast"].objective <= s2["paper"].objective * (1 + 1e-3)
    gt = read_emdb_pickle(sim.gt_out / "P0" / STUDIO / f"P0_{STUDIO}_data.pkl")
    g = numpy_forward(
        sensors.model, *(gt["smpl"][k][:n] for k in ("poses_root", "poses_body", "trans")), gt["smpl"]["betas"]
    )
    err = {
        m: M.mpjpe_pa_mm(_joints(sensors.model, SmplSequence.arrays(f))["joints"], g["joints"]).mean()
        for m, f in s2.items()
    }
    assert err["fast"] <= err["paper"] + 0.5
    # frame by frame too: each mode minimises each frame's own E_S2, so a frame in another basin (or
    # a fast solve stopped early) shows here even where the sums agree; the same minimum agrees to
    # within convergence (measured: 0.07 % at most)
    per_frame = {m: sum(f.energies.values()) for m, f in s2.items()}
    assert (per_frame["fast"] <= per_frame["paper"] * 1.005).all(), per_frame["fast"] / per_frame["paper"]


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="the CUDA path needs a GPU (run on the device machine)"))])
def test_autograd_fits_match_the_compiled_kernels(sim, fitted, device):
    """Stages 1 and 2 (``fast``) with torch autograd evaluating the energies (``compiled=False`` on
    the CPU, and on CUDA, where the kernels do not run) against the CPU's compiled kernels on a
    clip: objectives within 5 % (float32 autograd against float64 kernels) and MPJPE-PA within
    1 mm of each other and of the ground truth's accuracy bound."""
    out, _ = fitted
    n, art = 40, out / "P0" / STUDIO
    inputs = load_sequence_inputs(sim.out / "P0" / STUDIO, art / "synced_streams.npz", art / "subject_shape.npz",
                                  art / "skin_to_sensor_offsets.npz").take(slice(0, n))
    gt = read_emdb_pickle(sim.gt_out / "P0" / STUDIO / f"P0_{STUDIO}_data.pkl")
    cpu_model = BodyModel("male")
    g = numpy_forward(cpu_model, *(gt["smpl"][k][:n] for k in ("poses_root", "poses_body", "trans")),
                      gt["smpl"]["betas"])
    fits = {}
    for compiled in (True, False):
        sensors = BodySensors(BodyModel("male", device="cpu" if compiled else device))
        s1 = fit_stage1(sensors, inputs, Stage1Config(compiled=compiled))
        fits[compiled] = (s1, fit_stage2(sensors, inputs, s1, Stage2Config(compiled=compiled)))
    for stage in (0, 1):
        kernel, autograd = fits[True][stage], fits[False][stage]
        assert np.isfinite(autograd.poses_body).all()
        assert abs(autograd.objective - kernel.objective) <= 0.05 * kernel.objective
        err = [M.mpjpe_pa_mm(_joints(cpu_model, SmplSequence.arrays(f))["joints"], g["joints"]).mean()
               for f in (kernel, autograd)]
        assert abs(err[1] - err[0]) < 1.0 and max(err) < 26.0, err  # 26 mm: the paper's stage 1 (Table 1)


def test_neighbour_restarts_bring_back_frames_left_in_a_wrong_basin(sim, fitted):
    """Frames whose stage 1 fit is stuck in a wrong basin (the left leg turned half a turn about the
    thigh, then fitted from there: a saddle L-BFGS does not leave) are outliers of E_S1; restarts
    from their neighbours find the right basin again (E_S1 and the joints back to the right fit's)
    and leave the frames far from them alone."""
    from scipy.spatial.transform import Rotation

    from emdb_core.fitting.stage1 import (
        Stage1Problem,
        _fit_batched,
        neighbour_restarts,
        objective_per_frame,
        suspicious_frames,
    )

    out, _ = fitted
    art = out / "P0" / MOVING
    inputs = load_sequence_inputs(sim.out / "P0" / MOVING, art / "synced_streams.npz", art / "subject_shape.npz",
                                  art / "skin_to_sensor_offsets.npz").take(slice(0, 40))
    sensors = BodySensors(BodyModel("male"))
    cfg = Stage1Config(restart_sweeps=0)
    good = fit_stage1(sensors, inputs, cfg)
    x = np.concatenate([good.poses_root, good.poses_body, good.trans], axis=1)
    problem = Stage1Problem(sensors, inputs, cfg)
    f_good = objective_per_frame(problem, x)
    bad = np.arange(10, 14)
    turned = x[bad, 3:72].copy()
    turned[:, :3] = (Rotation.from_rotvec(turned[:, :3]) * Rotation.from_rotvec([0.0, 0.999 * np.pi, 0.0])).as_rotvec()
    stuck = x.copy()
    stuck[bad], _ = _fit_batched(Stage1Problem(sensors, inputs.take(bad), cfg), turned, cfg.fast_iterations)
    f_stuck = objective_per_frame(problem, stuck)
    assert set(suspicious_frames(f_stuck, 12)) == set(bad) and f_stuck[bad].min() > 10 * f_good[bad].max()
    fixed, evaluations = neighbour_restarts(Stage1Problem(sensors, inputs, Stage1Config(restart_sweeps=10)),
                                            stuck.copy())
    assert objective_per_frame(problem, fixed)[bad].max() < 1.2 * f_good[bad].max()

    def joints(p: np.ndarray) -> np.ndarray:
        return numpy_forward(sensors.model, p[:, :3], p[:, 3:72], p[:, 72:], inputs.betas)["joints"]

    # the stuck leg is 4+ cm off; restarted, the frames are back in the right fit's basin: within
    # 2 cm of it, stage 1's own joint error against the truth (Table 1: about 19 mm), which two
    # converged fits of one basin from different starts stay within (measured: 1.0 cm at most)
    assert np.abs(joints(stuck[bad]) - joints(x[bad])).max() > 0.04
    assert np.abs(joints(fixed[bad]) - joints(x[bad])).max() < 0.02
    assert np.array_equal(fixed[np.r_[:8, 16:40]], stuck[np.r_[:8, 16:40]])  # only outliers and their neighbours
    assert 0 < evaluations < cfg.fast_iterations * 2 * len(bad)
