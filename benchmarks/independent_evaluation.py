"""The EMDB1 and EMDB2 figures of a pipeline run, recomputed independently: smplx's own SMPL layer
(its ``joints[:, :24]``), scipy rotations, and a per-frame loop written here from ``docs/metrics.md``,
with no project metric, alignment or posing code. Prints, per protocol, method and metric, the
largest difference from what ``baseline_evaluation`` / ``global_evaluation`` (or ``emdb-evaluate``)
stored, and writes the table to ``benchmarks/results/independent_evaluation.md``.

    .venv/bin/python benchmarks/independent_evaluation.py [--outputs data/outputs] [--raw data/raw]

Our fits are read from ``{outputs}/P*/{seq}/{fit}.npz`` (world frame; moved into the phone's
cameras for EMDB1 by moving the posed points), external methods from ``--predictions`` (either
layout); the references from ``{outputs}/release`` (the tables' default reference).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import smplx
import torch
from scipy.spatial.transform import Rotation
from support.results import write_results

from emdb_core.body.model import SMPL_DIR_ENV, find_smpl_file, procedural_model_path
from emdb_core.body.sequence import SmplSequence
from emdb_core.evaluation.predictions import load_method
from emdb_core.evaluation.results_table import read_results
from emdb_core.io.emdb_pickle import read_emdb_pickle
from emdb_core.io.record3d import R3DReader

HERE = Path(__file__).resolve().parent
MPJAE_JOINTS = [0, 1, 2, 4, 5, 16, 17, 18, 19]
JITTER_ZEROED = [0, 7, 8, 10, 11, 20, 21, 22, 23]
CAMERA = ("mpjpe_mm", "mpjpe_pa_mm", "mve_mm", "mve_pa_mm", "mpjae_deg", "mpjae_pa_deg")
GLOBAL = ("w_mpjpe100_mm", "wa_mpjpe100_mm", "rte_percent")


def smplx_layer(gender: str, smpl_dir: str = "") -> smplx.SMPL:
    """smplx's SMPL layer on the model file the pipeline uses for ``gender``."""
    path = find_smpl_file(smpl_dir, gender) if smpl_dir else procedural_model_path(gender)
    return smplx.SMPL(model_path=str(path), gender=gender)


def posed(layer: smplx.SMPL, root, body, trans, betas) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """smplx joints (T, 24, 3) and vertices (T, V, 3) [m], and global joint rotations (T, 24, 3, 3)
    chained here along the model's kinematic tree; float64 out."""
    def f(x):
        return torch.as_tensor(np.asarray(x), dtype=torch.float32)

    T = len(root)
    with torch.no_grad():
        out = layer(global_orient=f(root), body_pose=f(body), transl=f(trans),
                    betas=f(betas).reshape(-1, 10).expand(T, -1))
    local = Rotation.from_rotvec(np.concatenate([root, body], 1).reshape(-1, 3)).as_matrix().reshape(T, 24, 3, 3)
    rot, parents = np.zeros_like(local), layer.parents.numpy()
    for j in range(24):
        rot[:, j] = local[:, j] if parents[j] < 0 else rot[:, parents[j]] @ local[:, j]
    return out.joints[:, :24].double().numpy(), out.vertices.double().numpy(), rot


def similarity(x: np.ndarray, y: np.ndarray, scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares s, R, t with s R x + t ≈ y for point sets (N, 3) (Umeyama 1991)."""
    mx, my = x.mean(0), y.mean(0)
    U, S, Vt = np.linalg.svd((y - my).T @ (x - mx) / len(x))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / ((x - mx) ** 2).sum(1).mean() if scale else 1.0
    return s, R, my - s * R @ mx


def camera_metrics(pred: tuple, gt: tuple) -> dict[str, np.ndarray]:
    """Per-frame EMDB1 metrics of camera-frame (joints, vertices, rotations) of both sides."""
    (pj, pv, pr), (gj, gv, gr) = pred, gt
    out: dict[str, list[float]] = {k: [] for k in CAMERA}
    for f in range(len(pj)):
        pc, gc = (pj[f, 1] + pj[f, 2]) / 2, (gj[f, 1] + gj[f, 2]) / 2
        out["mpjpe_mm"].append(1000 * np.linalg.norm((pj[f] - pc) - (gj[f] - gc), axis=1).mean())
        out["mve_mm"].append(1000 * np.linalg.norm((pv[f] - pc) - (gv[f] - gc), axis=1).mean())
        s, R, t = similarity(pj[f], gj[f])
        out["mpjpe_pa_mm"].append(1000 * np.linalg.norm(s * pj[f] @ R.T + t - gj[f], axis=1).mean())
        out["mve_pa_mm"].append(1000 * np.linalg.norm(s * pv[f] @ R.T + t - gv[f], axis=1).mean())
        g_inv = np.swapaxes(gr[f, MPJAE_JOINTS], 1, 2)
        out["mpjae_deg"].append(np.degrees(Rotation.from_matrix(pr[f, MPJAE_JOINTS] @ g_inv).magnitude()).mean())
        out["mpjae_pa_deg"].append(np.degrees(Rotation.from_matrix(R @ pr[f, MPJAE_JOINTS] @ g_inv).magnitude()).mean())
    return {k: np.array(v) for k, v in out.items()}


def jitter(joints: np.ndarray, fps: float = 30.0) -> float:
    x = joints.copy()
    x[:, JITTER_ZEROED] = 0.0
    return float(np.mean([np.linalg.norm(x[t + 3] - 3 * x[t + 2] + 3 * x[t + 1] - x[t], axis=1).mean()
                          for t in range(len(x) - 3)]) * fps ** 3 / 10)


def global_metrics(pj: np.ndarray, gj: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame W-MPJPE100, WA-MPJPE100 (100-frame chunks) and RTE of world-frame joints."""
    out: dict[str, list[float]] = {k: [] for k in GLOBAL}
    for start in range(0, len(gj), 100):
        p, g = pj[start:start + 100], gj[start:start + 100]
        for key, n in (("w_mpjpe100_mm", 2), ("wa_mpjpe100_mm", len(p))):
            s, R, t = similarity(p[:n].reshape(-1, 3), g[:n].reshape(-1, 3))
            out[key] += list(1000 * np.linalg.norm(s * p @ R.T + t - g, axis=-1).mean(-1))
    s, R, t = similarity(pj[:, 0], gj[:, 0], scale=False)
    path = np.linalg.norm(np.diff(gj[:, 0], axis=0), axis=1).sum()
    out["rte_percent"] = list(100 * np.linalg.norm(pj[:, 0] @ R.T + t - gj[:, 0], axis=1) / path)
    return {k: np.array(v) for k, v in out.items()}


def _to_camera(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.einsum("tij,tnj->tni", T[:, :3, :3], x) + T[:, None, :3, 3]


class Recompute:
    """The independent figures of every (protocol, method, sequence) in a results table."""

    def __init__(self, outputs: Path, raw: Path, release: Path, predictions: Path, smpl_dir: str = "") -> None:
        self.outputs, self.raw, self.release, self.predictions = outputs, raw, release, predictions
        self.smpl_dir = smpl_dir
        self.layers: dict[str, smplx.SMPL] = {}

    def layer(self, gender: str) -> smplx.SMPL:
        if gender not in self.layers:
            self.layers[gender] = smplx_layer(gender, self.smpl_dir)
        return self.layers[gender]

    def prediction(self, method: str, subject: str, sequence: str, ref: dict):
        """(root, body, trans, betas, frame, gender) of our fit or an external prediction."""
        fit_file = self.outputs / subject / sequence / f"{method}.npz"
        if fit_file.is_file():
            fit = SmplSequence.load(fit_file)
            return fit.poses_root, fit.poses_body, fit.trans, fit.betas, "world", ref["gender"]
        p = load_method(self.predictions, method, subject, sequence, ref["n_frames"])
        return p.poses_root, p.poses_body, p.trans, p.betas, p.frame, p.gender

    def sequence(self, protocol: str, method: str, name: str) -> dict[str, np.ndarray | float]:
        subject, sequence = name.split("_", 1)
        ref = read_emdb_pickle(self.release / subject / sequence / f"{name}_data.pkl")
        good, s = ref["good_frames_mask"], ref["smpl"]
        gt = posed(self.layer(ref["gender"]), s["poses_root"], s["poses_body"], s["trans"], s["betas"])
        root, body, trans, betas, frame, gender = self.prediction(method, subject, sequence, ref)
        layer = self.layer(gender)
        if protocol == "emdb2":
            return global_metrics(posed(layer, root, body, trans, betas)[0][good], gt[0][good])
        T_gt = ref["camera"]["extrinsics"].astype(np.float64)
        gt_cam = (_to_camera(T_gt, gt[0]), _to_camera(T_gt, gt[1]), T_gt[:, None, :3, :3] @ gt[2])
        if frame == "world":  # our fits: the posed points moved by the phone's cameras
            T = R3DReader(self.raw / subject / sequence / "phone.r3d").T_cam_world()
            j, v, r = posed(layer, root, body, trans, betas)
            j0 = posed(layer, np.zeros((1, 3)), np.zeros((1, 69)), np.zeros((1, 3)), betas)[0][0, 0]
            trans_cam = np.einsum("tij,tj->ti", T[:, :3, :3], j0 + trans) + T[:, :3, 3] - j0
            pred = (_to_camera(T, j), _to_camera(T, v), T[:, None, :3, :3] @ r)
            joints_no_trans = pred[0] - trans_cam[:, None]  # the camera-frame SMPL translation set to zero
        else:
            pred = posed(layer, root, body, trans, betas)
            joints_no_trans = posed(layer, root, body, 0 * trans, betas)[0]
        out: dict[str, np.ndarray | float] = dict(camera_metrics(tuple(x[good] for x in pred),
                                                                 tuple(x[good] for x in gt_cam)))
        out["jitter_trans"] = jitter(pred[0][good])
        out["jitter_no_trans"] = jitter(joints_no_trans[good])
        return out


def compare(results_path: Path, recompute: Recompute) -> list[tuple[str, str, str, float, float, int]]:
    """Rows (protocol, method, metric, max |stored − independent|, independent mean, sequences)."""
    rows = []
    for (protocol, method), seqs in sorted(read_results(results_path).items()):
        diffs: dict[str, list[float]] = {}
        means: dict[str, list[np.ndarray]] = {}
        for r in seqs:
            mine = recompute.sequence(protocol, method, r.name)
            for k, v in mine.items():
                stored = r.per_sequence[k] if k.startswith("jitter") else r.per_frame[k]
                diffs.setdefault(k, []).append(float(np.max(np.abs(np.asarray(stored) - v))))
                means.setdefault(k, []).append(np.atleast_1d(v))
        for k in diffs:
            rows.append((protocol, method, k, max(diffs[k]), float(np.concatenate(means[k]).mean()), len(seqs)))
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--outputs", type=Path, default=Path("data/outputs"))
    ap.add_argument("--raw", type=Path, default=Path("data/raw"))
    ap.add_argument("--predictions", type=Path, default=Path("data/predictions"))
    ap.add_argument("--smpl-dir", default=os.environ.get(SMPL_DIR_ENV, ""))
    ap.add_argument("--out", type=Path, default=HERE / "results" / "independent_evaluation.md")
    a = ap.parse_args(argv)
    recompute = Recompute(a.outputs, a.raw, a.outputs / "release", a.predictions, a.smpl_dir)
    lines = [
        "| protocol | method | metric | max difference | independent mean | sequences |",
        "|---|---|---|---|---|---|",
    ]
    for table in ("baseline_evaluation", "global_evaluation"):
        for p, m, k, d, mean, n in compare(a.outputs / "reports" / f"{table}.parquet", recompute):
            lines.append(f"| {p} | {m} | {k} | {d:.2e} | {mean:.3f} | {n} |")
    md = "\n".join(["### Stored EMDB1/EMDB2 figures against an independent smplx recomputation", "",
                    f"Outputs: `{a.outputs}`; differences in the metric's unit (mm, deg, %, 10 m/s³).", "",
                    *lines]) + "\n"
    write_results(a.out, md)
    print(md)


if __name__ == "__main__":
    main()
