"""Validation on held-out sequences during training. GT is read here for reporting only."""

from __future__ import annotations

import numpy as np
import torch

from undeepvo.data.kitti import KittiSequence
from undeepvo.evaluation.depth import evaluate_depth_arrays, resize_bilinear
from undeepvo.geometry.camera import Camera
from undeepvo.inference.engine import InferenceEngine, images_to_tensor


def pose_ratio_metrics(gt_rel: np.ndarray, pred_rel: np.ndarray, min_motion_m: float = 0.2) -> dict:
    """Frame-to-frame pose accuracy with no alignment.

    Args:
        gt_rel, pred_rel: ``(N, 4, 4)`` relative poses ``T_k_k1``.

    Returns:
        ``trans_ratio_median``: median of ``|t_pred| / |t_gt|`` over pairs moving at least
        ``min_motion_m`` (1.0 = correct absolute scale); ``trans_err_m``: mean ``|t_pred - t_gt|``;
        ``rot_err_deg``: mean rotation angle of ``R_gt^T R_pred``.
    """
    t_gt = np.linalg.norm(gt_rel[:, :3, 3], axis=1)
    t_pred = np.linalg.norm(pred_rel[:, :3, 3], axis=1)
    moving = t_gt >= min_motion_m
    ratio = float(np.median(t_pred[moving] / t_gt[moving])) if moving.any() else float("nan")
    R_err = np.einsum("nji,njk->nik", gt_rel[:, :3, :3], pred_rel[:, :3, :3])
    cos = np.clip((np.trace(R_err, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return {
        "trans_ratio_median": ratio,
        "trans_err_m": float(np.mean(np.linalg.norm(gt_rel[:, :3, 3] - pred_rel[:, :3, 3], axis=1))),
        "rot_err_deg": float(np.degrees(np.arccos(cos)).mean()),
    }


def validate_sequences(depth_net, pose_net, root, sequences, train_camera: Camera, cameras, device, max_frames: int = 0, batch: int = 8) -> dict:
    """Depth metrics (no scale alignment) and frame-to-frame pose accuracy on held-out sequences.

    Returns a flat dict: ``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``a1``..``a3``,
    ``trans_ratio_median``, ``trans_err_m``, ``rot_err_deg``, ``frames``.
    """
    engine = InferenceEngine(depth_net, pose_net, train_camera, device)
    gt_depths, pred_depths, gt_rel, pred_rel, frames = [], [], [], [], 0
    for name in sequences:
        seq = KittiSequence(root, name, cameras=cameras, require_right=False)
        n = len(seq) if not max_frames else min(len(seq), max_frames)
        images = images_to_tensor([seq.read_left(i) for i in range(n)], engine.size)
        frames += n
        camera = seq.camera
        for start in range(0, n, batch):
            chunk = images[start : start + batch]
            depth = engine.depth(chunk, camera).cpu().numpy()[:, 0]
            if seq.has_depth():
                for j, d in enumerate(depth):
                    gt = seq.read_depth(start + j)
                    gt_depths.append(gt)
                    pred_depths.append(resize_bilinear(d, *gt.shape))
        poses = seq.poses_left()
        if poses is not None and n > 1:
            for start in range(0, n - 1, batch):
                stop = min(start + batch, n - 1)
                pred_rel.append(engine.relative_poses(images[start:stop], images[start + 1 : stop + 1], camera))
            gt_rel.append(np.linalg.inv(poses[: n - 1]) @ poses[1:n])
    out: dict = {"frames": frames}
    if gt_depths:
        out.update(evaluate_depth_arrays(gt_depths, pred_depths)["metrics"])
    if gt_rel:
        out.update(pose_ratio_metrics(np.concatenate(gt_rel), np.concatenate(pred_rel)))
    return out
