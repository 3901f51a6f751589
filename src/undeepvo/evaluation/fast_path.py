"""How much the fast path (``undeepvo export --fast``) changes the results of a checkpoint.

:func:`accuracy_table` scores the fp32 PyTorch engine and the fast engine on one held-out
sequence with ground truth: depth Abs Rel (no scaling), the devkit's t_rel and r_rel, the Sim(3)
ATE, and how far the fast path's frame-to-frame poses are from fp32 (relative RMS,
:func:`undeepvo.inference.fast.pose_difference`). :data:`TOLERANCES` are the limits the fast
path must stay within.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from undeepvo.data.kitti import KittiSequence
from undeepvo.errors import DataError
from undeepvo.evaluation.depth import evaluate_depth_predictions
from undeepvo.evaluation.odometry import evaluate_odometry
from undeepvo.geometry.pose import pose_vec_to_matrix
from undeepvo.inference.engine import Engine, chain_poses, images_to_tensor
from undeepvo.inference.fast import pose_difference

# What the fast path may change relative to the fp32 PyTorch model on the same checkpoint.
TOLERANCES = {"abs_rel": 0.005, "t_rel_points": 0.5, "pose_rel_rms": 0.01}


def accuracy_table(reference: Engine, fast: Engine, sequence, max_frames: int | None = None, batch: int = 8) -> dict:
    """Both engines scored on a KITTI-layout sequence folder with ground truth (``DATA/sequences/NN``
    with ``depth_2/`` and ``DATA/poses/NN.txt``, e.g. a held-out drive of ``undeepvo synth``).

    Returns ``{"sequence", "frames", "fp32": metrics, "fast": metrics, "change", "pose_difference",
    "tolerances", "within_tolerances"}``; metrics are ``abs_rel`` (no scaling), ``t_rel`` (%) and
    ``r_rel`` (deg/100 m) of the devkit (NaN for drives under 100 m), ``ate_sim3_m``.
    """
    folder = Path(sequence)
    seq = KittiSequence(folder.parent.parent, folder.name, require_right=False)
    gt_poses = seq.poses_left()
    if gt_poses is None or not seq.has_depth():
        raise DataError(f"{folder}: the accuracy table needs ground truth ({seq.depth_dir.name}/ and poses/{seq.name}.txt)")
    count = len(seq) if max_frames is None else min(len(seq), max_frames)
    if count < 2:
        raise DataError(f"{folder}: {count} frame(s); the accuracy table needs at least two")
    images = images_to_tensor([seq.read_left(i) for i in range(count)], reference.size)
    gt_depths = [seq.read_depth(i) for i in range(count)]
    gt_traj = {seq.name: np.linalg.inv(gt_poses[0]) @ gt_poses[:count]}
    table, vectors = {}, {}
    for name, engine in (("fp32", reference), ("fast", fast)):
        depth = engine.sequence_depths(images, seq.camera, batch)
        poses = vectors[name] = engine.sequence_pose_vectors(images, seq.camera, batch)
        depth_metrics = evaluate_depth_predictions(gt_depths, depth)["metrics"]
        odometry = evaluate_odometry(gt_traj, {seq.name: chain_poses(pose_vec_to_matrix(torch.from_numpy(poses).double()).numpy())})
        pooled = odometry["pooled"]
        table[name] = {"abs_rel": depth_metrics["abs_rel"], "a1": depth_metrics["a1"], "t_rel": pooled["t_rel"],
                       "r_rel": pooled["r_rel"], "ate_sim3_m": pooled["ate"]["sim3"]["rmse"]}
    difference = pose_difference(vectors["fp32"], vectors["fast"])
    change = {
        "abs_rel": table["fast"]["abs_rel"] - table["fp32"]["abs_rel"],
        "t_rel_points": table["fast"]["t_rel"] - table["fp32"]["t_rel"],
        "pose_rel_rms": max(difference["translation_rel_rms"], difference["rotation_rel_rms"]),
    }
    within = {key: bool(abs(value) <= TOLERANCES[key]) if np.isfinite(value) else None for key, value in change.items()}
    return {
        "sequence": str(folder), "frames": count, "fp32": table["fp32"], "fast": table["fast"], "change": change,
        "pose_difference": difference, "tolerances": dict(TOLERANCES), "within_tolerances": within,
    }


def format_accuracy_table(result: dict) -> str:
    """The readable table of :func:`accuracy_table`."""
    rows = [f"accuracy on {result['sequence']} ({result['frames']} frames): fp32 PyTorch vs {result.get('fast_name', 'the int8 fast path')}",
            f"  {'':<10}{'Abs Rel':>10}{'d<1.25':>10}{'t_rel %':>10}{'r_rel':>10}{'ATE sim3 m':>12}"]
    def f(value, spec: str) -> str:  # NaN or None (a drive under 100 m has no t_rel): n/a
        return "n/a" if value is None or not np.isfinite(value) else format(value, spec)

    for name in ("fp32", "fast"):
        m = result[name]
        rows.append(f"  {name:<10}{f(m['abs_rel'], '.4f'):>10}{f(m['a1'], '.4f'):>10}{f(m['t_rel'], '.2f'):>10}"
                    f"{f(m['r_rel'], '.2f'):>10}{f(m['ate_sim3_m'], '.3f'):>12}")
    c, d, tol, ok = result["change"], result["pose_difference"], result["tolerances"], result["within_tolerances"]
    verdict = {True: "ok", False: "NOT ok", None: "n/a"}
    rows.append(f"  change: Abs Rel {f(c['abs_rel'], '+.4f')} (<= {tol['abs_rel']}: {verdict[ok['abs_rel']]}), "
                f"t_rel {f(c['t_rel_points'], '+.2f')} points (<= {tol['t_rel_points']}: {verdict[ok['t_rel_points']]}), "
                f"pose RMS {100 * d['translation_rel_rms']:.2f} % translation, {100 * d['rotation_rel_rms']:.2f} % rotation "
                f"(<= {100 * tol['pose_rel_rms']:.0f} %: {verdict[ok['pose_rel_rms']]})")
    return "\n".join(rows)
