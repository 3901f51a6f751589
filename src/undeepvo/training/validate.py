"""Validation on held-out sequences during training. GT is read here for reporting only.

Depth is scored on the first ``depth_frames`` frames of each sequence (it is the expensive
part); the pose network runs over ``pose_frames`` frames (default: all), because what a user
sees is the trajectory: a network can have the right frame-to-frame scale and still turn the
wrong way at every corner, which only the chained trajectory and its turns show.
"""

from __future__ import annotations

import numpy as np
import torch

from undeepvo.data.kitti import KittiSequence
from undeepvo.data.kitti_raw import open_split_sequence
from undeepvo.evaluation.depth import evaluate_depth_predictions
from undeepvo.evaluation.odometry import evaluate_odometry, rotation_angle
from undeepvo.evaluation.turns import turn_summary
from undeepvo.geometry.camera import Camera
from undeepvo.inference.engine import InferenceEngine, chain_poses, images_to_tensor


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
    return {
        "trans_ratio_median": ratio,
        "trans_err_m": float(np.mean(np.linalg.norm(gt_rel[:, :3, 3] - pred_rel[:, :3, 3], axis=1))),
        "rot_err_deg": float(np.degrees(rotation_angle(R_err)).mean()),
    }


def trajectory_metrics(gt: dict, est: dict) -> dict:
    """Flat scalars of the trajectory evaluation for logging, from ``name -> (N, 4, 4)`` dicts.

    ``t_rel`` (%) and ``r_rel`` (deg/100 m) are the devkit's, pooled (NaN when every sequence is
    shorter than 100 m); ``turns`` counts GT turns of at least 20 deg, ``turn_sign_ok`` is the
    share of them the estimate takes the right way, ``turn_size_err_pct`` the mean size error;
    ``speed_ratio/<bin>`` the translation ratio per GT speed bin.
    """
    result = evaluate_odometry(gt, est)
    pooled = result["pooled"]
    rows = [row for name in result["sequences"] for row in result["sequences"][name]["turns"]]
    summary = turn_summary(rows)
    out = {
        "t_rel": pooled["t_rel"],
        "r_rel": pooled["r_rel"],
        "ate_sim3_m": pooled["ate"]["sim3"]["rmse"],
        "turns": summary["turns"],
        "turn_sign_ok": summary["sign_correct"] / summary["turns"] if summary["turns"] else float("nan"),
        "turn_size_err_pct": summary["mean_abs_size_error_pct"],
    }
    fit = pooled["motion_fit"]
    out.update({"yaw_gain": fit["yaw_gain"], "yaw_bias_deg_per_100m": fit["yaw_bias_deg_per_100m"], "step_gain": fit["step_gain"]})
    for row in pooled["speed_bins"]:
        key = "speed_mean_m/stopped" if row["lo_m"] == 0 else f"speed_ratio/{row['bin']}"
        out[key] = row["est_mean_m"] if row["lo_m"] == 0 else row["ratio"]
    return out


def _load_frames(seq: KittiSequence, count: int, size, cache: dict | None) -> torch.Tensor:
    key = (str(seq.path), count, tuple(size))
    if cache is not None and key in cache:
        return cache[key]
    images = images_to_tensor([seq.read_left(i) for i in range(count)], size)
    if cache is not None:
        cache[key] = images
    return images


def _load_gt_depths(seq: KittiSequence, count: int, cache: dict | None) -> list[np.ndarray]:
    """GT depth of the first ``count`` frames, read from disk once per run (validation repeats)."""
    key = ("gt_depth", str(seq.path), count)
    if cache is not None and key in cache:
        return cache[key]
    depths = [seq.read_depth(i) for i in range(count)]
    if cache is not None:
        cache[key] = depths
    return depths


def validate_sequences(depth_net, pose_net, root, sequences, train_camera: Camera, cameras, device, max_frames: int = 0,
                       batch: int = 8, pose_frames: int = 0, cache: dict | None = None, channels_last: bool = False) -> dict:
    """Depth metrics (no scale alignment) and pose accuracy on held-out sequences.

    Args:
        max_frames: frames per sequence whose depth is scored (0: all).
        pose_frames: frames per sequence the trajectory is estimated over (0: all).
        cache: a dict that keeps the resized frames and the GT depth between calls (validation runs many times).
        channels_last: the networks' memory layout during training (``train.channels_last``). The
            engine moves the networks to its layout in place, so validating a channels_last model in
            the default layout left training on NCHW weights after the first validation: slower
            steps, and with a compiled step a recompilation for the new strides.

    Returns a flat dict: ``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``a1``..``a3`` and
    ``depth_ratio_<lo>_<hi>m`` (the median pred / GT of each distance band) (depth);
    ``trans_ratio_median``, ``trans_err_m``, ``rot_err_deg`` (frame to frame); the keys of
    :func:`trajectory_metrics`; ``frames``.
    """
    engine = InferenceEngine(depth_net, pose_net, train_camera, device, channels_last=channels_last)
    gt_depths, pred_depths, gt_rel, pred_rel = [], [], [], []
    gt_traj, est_traj, frames = {}, {}, 0
    for name in sequences:
        # "DATE/DATE_drive_NNNN_sync": a KITTI raw drive, whose GT poses come from its oxts.
        seq = open_split_sequence(root, name, cameras, require_right=False)
        n_depth = len(seq) if not max_frames else min(len(seq), max_frames)
        n_pose = len(seq) if not pose_frames else min(len(seq), pose_frames)
        images = _load_frames(seq, max(n_depth, n_pose), engine.size, cache)
        frames += n_depth
        camera = seq.camera
        if seq.has_depth():
            pred_depths.extend(engine.sequence_depths(images[:n_depth], camera, batch))
            gt_depths.extend(_load_gt_depths(seq, n_depth, cache))
        poses = seq.poses_left()
        if poses is not None and n_pose > 1:
            rel = engine.sequence_relative_poses(images[:n_pose], camera, batch)
            pred_rel.append(rel)
            gt_rel.append(np.linalg.inv(poses[: n_pose - 1]) @ poses[1:n_pose])
            gt_traj[name] = np.linalg.inv(poses[0]) @ poses[:n_pose]
            est_traj[name] = chain_poses(rel)
    out: dict = {"frames": frames}
    if gt_depths:
        depth = evaluate_depth_predictions(gt_depths, pred_depths)
        out.update(depth["metrics"])
        # The median pred / GT per distance band: a far scene that comes out too near shows here
        # while training, not only after it (a single Abs Rel hides which band is wrong).
        for band in depth["bands"]:
            if band["median_ratio"] is not None:
                out[f"depth_ratio_{band['min_m']:g}_{band['max_m']:g}m"] = band["median_ratio"]
    if gt_rel:
        out.update(pose_ratio_metrics(np.concatenate(gt_rel), np.concatenate(pred_rel)))
        out.update(trajectory_metrics(gt_traj, est_traj))
    return out
