"""KITTI odometry metrics in plain numpy: the devkit's relative error, ATE, RPE and snippet ATE.

Every trajectory is a ``(N, 4, 4)`` array of ``T_w_cam`` (camera pose in the coordinates of
frame 0, as in KITTI pose files). Ground truth and estimate must have one pose per frame, in the
same order.

Relative error (KITTI devkit, ``evaluate_odometry.cpp``)
    For start frames ``0, 10, 20, ...`` and segment lengths ``100, 200, ..., 800`` m of ground-truth
    path, the end frame is the first frame whose cumulative GT path length exceeds the start's by
    more than the length. With ``dG = inv(G[first]) G[last]`` and ``dE = inv(E[first]) E[last]``
    the error transform is ``inv(dE) dG``; its rotation angle and translation norm, each divided
    by the segment length, are one segment's ``r_err`` (rad/m) and ``t_err`` (m/m). The score is
    the mean over all segments of all sequences, pooled (not a mean of per-sequence means),
    reported as ``t_rel`` in % and ``r_rel`` in deg/100 m.

Precision of the relative error
    ``"float32"`` (the default) mirrors the devkit: its pose matrices are libviso2 ``Matrix``
    objects, which hold doubles (poses are read with ``%lf``), but its path distances, segment
    lengths, per-segment errors and their running sums are C ``float``. This mode reproduces the
    devkit's published figures to ~1e-7 relative. ``"float64"`` computes everything in double.
    The two differ mainly in ``r_rel``: the devkit takes ``acos`` of a float close to 1, whose
    spacing (6e-8) quantises small angles in steps of ~3e-4 rad, so its ``r_rel`` of an accurate
    method is slightly off (ORB-SLAM2 on 00: 0.2533521 float32 vs 0.2533302 float64, 9e-5
    relative), and a pure scale error scores ``r_rel`` exactly 0 in float32 but ~1e-8 in
    float64 (``acos`` of ``1 - 1e-16``). The default is float32 so that numbers compare with
    tables produced by the devkit.

ATE, RPE and snippet ATE are always computed in float64.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from undeepvo.data.kitti import read_poses
from undeepvo.errors import DataError, where
from undeepvo.evaluation.motion import relative_motion
from undeepvo.evaluation.turns import turn_table

SEGMENT_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP_FRAMES = 10  # devkit: a start frame every 10 frames (one second at 10 Hz)
PRECISIONS = ("float32", "float64")
DEFAULT_PRECISION = "float32"  # the devkit mirror; see the module docstring
ALIGNMENTS = ("none", "se3", "sim3")
SNIPPET_LENGTH = 5

T_REL_PERCENT = 100.0  # m/m -> %
R_REL_DEG_PER_100M = 180.0 / np.pi * 100.0  # rad/m -> deg/100 m


def check_poses(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    """Return ``poses`` as float64 ``(N, 4, 4)``; raises ``ValueError`` for another shape."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"{name} must be (N, 4, 4) with N >= 1, got {poses.shape}")
    return poses


def _check_pair(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt, est = check_poses(gt, "gt"), check_poses(est, "est")
    if len(gt) != len(est):
        raise ValueError(f"gt has {len(gt)} poses but est has {len(est)}")
    return gt, est


def _check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")


# ---------------------------------------------------------------------------------------------
# Relative error, as the KITTI devkit computes it
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SegmentErrors:
    """One row per evaluated segment, in the devkit's order (start frame major, length minor).

    Attributes (all ``(M,)``):
        first_frame, last_frame: segment ends (int64).
        length_m: nominal segment length (100..800).
        r_err: rotation error per metre, rad/m.
        t_err: translation error per metre, m/m.
        precision: "float64" or "float32" (the dtype of the float arrays).
    """

    first_frame: np.ndarray
    last_frame: np.ndarray
    length_m: np.ndarray
    r_err: np.ndarray
    t_err: np.ndarray
    precision: str = "float64"

    def __len__(self) -> int:
        return len(self.first_frame)

    def select(self, mask: np.ndarray) -> "SegmentErrors":
        return SegmentErrors(
            self.first_frame[mask], self.last_frame[mask], self.length_m[mask],
            self.r_err[mask], self.t_err[mask], self.precision,
        )

    @staticmethod
    def concatenate(parts: list["SegmentErrors"], precision: str = "float64") -> "SegmentErrors":
        """Pool segments of several sequences (keeps their order, as the devkit's ``total_err``)."""
        dtype = np.float32 if precision == "float32" else np.float64
        if not parts:
            empty_i, empty_f = np.zeros(0, np.int64), np.zeros(0, dtype)
            return SegmentErrors(empty_i, empty_i, empty_f, empty_f, empty_f, precision)
        cat = np.concatenate
        return SegmentErrors(
            cat([p.first_frame for p in parts]), cat([p.last_frame for p in parts]),
            cat([p.length_m for p in parts]).astype(dtype), cat([p.r_err for p in parts]).astype(dtype),
            cat([p.t_err for p in parts]).astype(dtype), precision,
        )


def trajectory_distances(poses: np.ndarray, precision: str = "float64") -> np.ndarray:
    """Cumulative path length of a trajectory (devkit ``trajectoryDistances``).

    Args:
        poses: ``(N, 4, 4)`` ``T_w_cam``.
        precision: "float64", or "float32" to accumulate in float like the devkit.

    Returns:
        ``(N,)`` distances in metres, ``dist[0] = 0``, of the requested dtype.
    """
    _check_precision(precision)
    positions = check_poses(poses)[:, :3, 3]
    steps = np.diff(positions, axis=0)
    if precision == "float32":
        # devkit: float dx = P1 - P2 (double difference rounded to float); dist += sqrtf(dx*dx+...)
        d = steps.astype(np.float32)
        step_len = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        # np.cumsum adds sequentially in the array's dtype, like the devkit's running sum
        return np.concatenate([np.zeros(1, np.float32), np.cumsum(step_len, dtype=np.float32)])
    step_len = np.linalg.norm(steps, axis=1)
    return np.concatenate([[0.0], np.cumsum(step_len)])


def last_frames_from_segment_length(dist: np.ndarray, first_frames: np.ndarray, length_m: float) -> np.ndarray:
    """For each start frame, the first frame ``i`` with ``dist[i] > dist[first] + length`` or -1.

    Vectorised devkit ``lastFrameFromSegmentLength``; ``dist`` is non-decreasing, so a binary
    search finds the same frame as the devkit's linear scan. The threshold is formed in
    ``dist``'s dtype (float in the devkit).

    Args:
        dist: ``(N,)`` cumulative distances. first_frames: ``(F,)`` int.

    Returns:
        ``(F,)`` int64.
    """
    dist = np.asarray(dist)
    threshold = dist[first_frames] + dist.dtype.type(length_m)
    last = np.searchsorted(dist, threshold, side="right").astype(np.int64)
    last[last >= len(dist)] = -1
    return last


def rotation_error(pose_error: np.ndarray, precision: str = "float64") -> np.ndarray:
    """Rotation angle of error transforms, devkit style: ``acos(clamp(0.5 (a + b + c - 1)))``.

    Args:
        pose_error: ``(M, 4, 4)`` (or ``(M, 3, 3+)``); only the diagonal of the rotation is read.

    Returns:
        ``(M,)`` radians, of the requested dtype.
    """
    _check_precision(precision)
    diag = np.stack([pose_error[:, 0, 0], pose_error[:, 1, 1], pose_error[:, 2, 2]], axis=1)
    if precision == "float32":
        a, b, c = (diag[:, k].astype(np.float32) for k in range(3))
        # float d = 0.5*(a+b+c-1.0): the float sum, then double arithmetic, rounded to float
        d = (0.5 * ((a + b + c).astype(np.float64) - 1.0)).astype(np.float32)
        return np.arccos(np.clip(d, np.float32(-1.0), np.float32(1.0)))
    d = 0.5 * (diag.sum(axis=1) - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


def translation_error(pose_error: np.ndarray, precision: str = "float64") -> np.ndarray:
    """Translation norm of error transforms ``(M, 4, 4)`` -> ``(M,)`` metres (devkit style)."""
    _check_precision(precision)
    t = pose_error[:, :3, 3]
    if precision == "float32":
        t = t.astype(np.float32)
        return np.sqrt(t[:, 0] * t[:, 0] + t[:, 1] * t[:, 1] + t[:, 2] * t[:, 2])
    return np.linalg.norm(t, axis=1)


def relative_errors(
    gt: np.ndarray,
    est: np.ndarray,
    lengths_m=SEGMENT_LENGTHS_M,
    step_frames: int = STEP_FRAMES,
    precision: str = DEFAULT_PRECISION,
) -> SegmentErrors:
    """Per-segment errors of one sequence, exactly as the devkit's ``calcSequenceErrors``.

    Args:
        gt, est: ``(N, 4, 4)`` ``T_w_cam``, frame-aligned.
        lengths_m: segment lengths in metres of GT path.
        step_frames: a start frame every ``step_frames`` frames.
        precision: "float32" (default: devkit mirror) or "float64"; see the module docstring.

    Returns:
        :class:`SegmentErrors` (possibly empty for a short sequence).
    """
    _check_precision(precision)
    gt, est = _check_pair(gt, est)
    dtype = np.float32 if precision == "float32" else np.float64
    dist = trajectory_distances(gt, precision)
    first = np.arange(0, len(gt), step_frames, dtype=np.int64)
    lengths = np.asarray(lengths_m, dtype=dtype)
    # (F, L) grid of segments in the devkit's loop order: start frame outer, length inner
    last = np.stack([last_frames_from_segment_length(dist, first, length) for length in lengths], axis=1)
    first_grid = np.broadcast_to(first[:, None], last.shape)
    length_grid = np.broadcast_to(lengths[None, :], last.shape)
    valid = last >= 0
    f, l, seg_len = first_grid[valid], last[valid], length_grid[valid]
    # Pose algebra in double, as the devkit's Matrix (general inverse, not the rigid shortcut)
    delta_gt = np.linalg.inv(gt[f]) @ gt[l]
    delta_est = np.linalg.inv(est[f]) @ est[l]
    pose_error = np.linalg.inv(delta_est) @ delta_gt
    r_err = rotation_error(pose_error, precision) / seg_len
    t_err = translation_error(pose_error, precision) / seg_len
    return SegmentErrors(f, l, seg_len.astype(dtype), r_err.astype(dtype), t_err.astype(dtype), precision)


def _mean(values: np.ndarray, precision: str) -> float:
    """Mean as the devkit forms it: float running sum / float count in float32 mode."""
    if len(values) == 0:
        return float("nan")
    if precision == "float32":
        total = np.cumsum(values.astype(np.float32), dtype=np.float32)[-1]
        return float(total / np.float32(len(values)))
    return float(np.mean(values.astype(np.float64)))


def mean_relative_error(segments: SegmentErrors) -> dict:
    """Devkit score of (pooled) segments.

    Returns:
        ``{"t_rel": % , "r_rel": deg/100m, "segments": M}``; NaN rates when there is no segment.
    """
    return {
        "t_rel": _mean(segments.t_err, segments.precision) * T_REL_PERCENT,
        "r_rel": _mean(segments.r_err, segments.precision) * R_REL_DEG_PER_100M,
        "segments": int(len(segments)),
    }


def per_length_errors(segments: SegmentErrors, lengths_m=SEGMENT_LENGTHS_M) -> list[dict]:
    """Mean errors per segment length (devkit ``saveErrorPlots``; it plots lengths with >= 3 segments).

    Returns:
        One dict per length: ``{"length_m", "segments", "t_rel" (%), "r_rel" (deg/100m)}``;
        rates are NaN for lengths without segments.
    """
    rows = []
    for length in lengths_m:
        # devkit matches lengths with fabs(len - length) < 1.0
        chosen = segments.select(np.abs(segments.length_m.astype(np.float64) - float(length)) < 1.0)
        rows.append({"length_m": float(length), **mean_relative_error(chosen)})
    return rows


# ---------------------------------------------------------------------------------------------
# Absolute trajectory error (ATE) with none / SE(3) / Sim(3) alignment
# ---------------------------------------------------------------------------------------------


def umeyama_alignment(source: np.ndarray, target: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``R, t, s`` with ``target ~ s R source + t`` (Umeyama 1991).

    Args:
        source, target: ``(N, 3)`` corresponding points, N >= 1.
        with_scale: estimate ``s`` (Sim(3)); otherwise ``s = 1`` (SE(3)).

    Returns:
        ``R`` ``(3, 3)`` (a proper rotation), ``t`` ``(3,)``, ``s`` (float).
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.ndim != 2 or source.shape[1] != 3 or source.shape != target.shape or len(source) == 0:
        raise ValueError(f"source and target must both be (N, 3), got {source.shape} and {target.shape}")
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    src, tgt = source - mu_s, target - mu_t
    covariance = tgt.T @ src / len(source)
    U, D, Vt = np.linalg.svd(covariance)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # reflection -> flip the weakest axis
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = 1.0
    if with_scale:
        var_s = np.mean(np.sum(src**2, axis=1))
        # all source points equal: any scale fits; keep 1 rather than divide by zero
        scale = float(np.trace(np.diag(D) @ S) / var_s) if var_s > 0 else 1.0
    t = mu_t - scale * R @ mu_s
    return R, t, scale


def align_positions(gt: np.ndarray, est: np.ndarray, align: str) -> tuple[np.ndarray, float]:
    """Estimated positions ``(N, 3)`` after ``align`` ("none", "se3", "sim3") onto GT, and the scale."""
    gt, est = _check_pair(gt, est)
    if align not in ALIGNMENTS:
        raise ValueError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    p_gt, p_est = gt[:, :3, 3], est[:, :3, 3]
    if align == "none":
        return p_est.copy(), 1.0
    R, t, s = umeyama_alignment(p_est, p_gt, with_scale=(align == "sim3"))
    return s * p_est @ R.T + t, s


def ate(gt: np.ndarray, est: np.ndarray, align: str = "sim3") -> dict:
    """Absolute trajectory error of positions after ``align`` ("none", "se3" or "sim3").

    Args:
        gt, est: ``(N, 4, 4)``.

    Returns:
        ``{"align", "rmse", "mean", "median", "max", "scale", "frames"}`` in metres
        (``scale`` is 1 except for "sim3").
    """
    aligned, scale = align_positions(gt, est, align)
    err = np.linalg.norm(aligned - np.asarray(gt, dtype=np.float64)[:, :3, 3], axis=1)
    return {**_position_error_summary(err, align), "scale": float(scale)}


def end_point_errors(gt: np.ndarray, est: np.ndarray) -> dict:
    """Where a whole trajectory ends against the truth, with no alignment: what a short drive shows.

    Both are taken relative to their first pose (``inv(T_0) @ T_k``), so they start together.

    Args:
        gt, est: ``(N, 4, 4)`` ``T_w_cam`` (x right, y down, z forward).

    Returns:
        ``path_length_m`` (GT), ``endpoint_m`` (distance between the last positions),
        ``endpoint_pct`` (of the GT path length), ``heading_change_deg`` (GT, + = right),
        ``yaw_error_deg`` (the estimate's heading change minus the GT's, + = it turned too far
        right; see :func:`~undeepvo.evaluation.turns.headings_deg`), ``est_path_length_m`` and
        ``sim3_scale`` (Umeyama's scale of the estimated positions onto GT: 1 for metric scale).
    """
    from undeepvo.evaluation.turns import headings_deg

    gt, est = _check_pair(gt, est)
    gt, est = np.linalg.inv(gt[0]) @ gt, np.linalg.inv(est[0]) @ est
    length = float(trajectory_distances(gt)[-1])
    endpoint = float(np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]))
    turn_gt, turn_est = headings_deg(gt)[-1], headings_deg(est)[-1]
    _, _, scale = umeyama_alignment(est[:, :3, 3], gt[:, :3, 3], with_scale=True)
    return {
        "path_length_m": length,
        "est_path_length_m": float(trajectory_distances(est)[-1]),
        "endpoint_m": endpoint,
        "endpoint_pct": 100.0 * endpoint / length if length > 0 else float("nan"),
        "heading_change_deg": float(turn_gt),
        "yaw_error_deg": float(turn_est - turn_gt),
        "sim3_scale": float(scale),
    }


def _position_error_summary(err: np.ndarray, align: str) -> dict:
    """RMSE, mean, median and max of per-frame position errors ``(N,)`` in metres."""
    return {
        "align": align,
        "rmse": float(np.sqrt(np.mean(err**2))),
        "mean": float(np.mean(err)),
        "median": float(np.median(err)),
        "max": float(np.max(err)),
        "frames": int(len(err)),
    }


# ---------------------------------------------------------------------------------------------
# Frame-to-frame relative pose error (RPE)
# ---------------------------------------------------------------------------------------------


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices ``(M, 3, 3)`` -> ``(M,)`` radians.

    Uses ``atan2(|axis|, cos)`` rather than ``acos`` so that small angles (typical between
    neighbouring frames) keep their precision.
    """
    cos = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    sin = 0.5 * np.linalg.norm(axis, axis=1)
    return np.arctan2(sin, cos)


def rpe(gt: np.ndarray, est: np.ndarray, delta: int = 1) -> dict:
    """Relative pose error between frames ``i`` and ``i + delta`` (default: frame to frame).

    The error of a pair is ``inv(inv(G_i) G_j) inv(E_i) E_j`` (no alignment: relative motions
    do not depend on the world frame, but they do depend on the estimate's scale).

    Returns:
        ``{"delta", "pairs", "trans_rmse_m", "trans_mean_m", "rot_rmse_deg", "rot_mean_deg"}``
        (NaN when the trajectory has no pair).
    """
    gt, est = _check_pair(gt, est)
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    pairs = max(len(gt) - delta, 0)
    if pairs == 0:
        nan = float("nan")
        return {"delta": delta, "pairs": 0, "trans_rmse_m": nan, "trans_mean_m": nan,
                "rot_rmse_deg": nan, "rot_mean_deg": nan}
    motion_gt = np.linalg.inv(gt[:-delta]) @ gt[delta:]
    motion_est = np.linalg.inv(est[:-delta]) @ est[delta:]
    error = np.linalg.inv(motion_gt) @ motion_est
    trans = np.linalg.norm(error[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(error[:, :3, :3]))
    return {
        "delta": delta,
        "pairs": int(pairs),
        "trans_rmse_m": float(np.sqrt(np.mean(trans**2))),
        "trans_mean_m": float(np.mean(trans)),
        "rot_rmse_deg": float(np.sqrt(np.mean(rot**2))),
        "rot_mean_deg": float(np.mean(rot)),
    }


# ---------------------------------------------------------------------------------------------
# Translation scale by speed
# ---------------------------------------------------------------------------------------------

# Edges (m per frame) of the GT step bins: stopped, slow, medium, fast.
SPEED_BIN_EDGES_M = (0.1, 0.6, 1.1)
SPEED_BIN_NAMES = ("stopped", "< 0.6 m", "0.6-1.1 m", "> 1.1 m")


def frame_steps(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame-to-frame translation lengths ``(N - 1,)`` of GT and estimate, metres."""
    gt, est = _check_pair(gt, est)
    step = lambda T: np.linalg.norm((np.linalg.inv(T[:-1]) @ T[1:])[:, :3, 3], axis=1)  # noqa: E731
    return step(gt), step(est)


def speed_bin_ratios(gt: np.ndarray, est: np.ndarray, edges=SPEED_BIN_EDGES_M) -> list[dict]:
    """Frame-to-frame translation of the estimate against GT, per GT speed bin.

    A network that learned the mean speed instead of the speed shows up here: the median ratio
    is right overall, but too high for slow frames and too low for fast ones.

    Args:
        gt, est: ``(N, 4, 4)`` trajectories.
        edges: increasing GT step lengths (m) between bins; the first bin is "stopped".

    Returns:
        See :func:`speed_bins_from_steps`.
    """
    return speed_bins_from_steps(*frame_steps(gt, est), edges)


def speed_bins_from_steps(step_gt: np.ndarray, step_est: np.ndarray, edges=SPEED_BIN_EDGES_M) -> list[dict]:
    """Per-bin statistics of frame steps ``(M,)`` (GT and estimate, metres).

    Returns:
        One dict per bin: ``{"bin", "lo_m", "hi_m", "pairs", "gt_mean_m", "est_mean_m", "ratio",
        "median_ratio"}``. ``ratio`` is ``sum |t_est| / sum |t_gt|`` over the bin's pairs and
        ``median_ratio`` the median of the per-pair ratios. Both are NaN for the stopped bin
        (a ratio to a step of ~0 says nothing; judge it by ``est_mean_m``) and for empty bins.
    """
    bounds = (0.0, *edges, np.inf)
    default = tuple(edges) == SPEED_BIN_EDGES_M
    rows, nan = [], float("nan")
    for i, (lo, hi) in enumerate(zip(bounds, bounds[1:])):
        sel = (step_gt >= lo) & (step_gt < hi)
        n = int(sel.sum())
        scored = n > 0 and i > 0
        rows.append({
            "bin": SPEED_BIN_NAMES[i] if default else f"{lo:g}-{hi:g} m", "lo_m": float(lo), "hi_m": float(hi),
            "pairs": n,
            "gt_mean_m": float(step_gt[sel].mean()) if n else nan,
            "est_mean_m": float(step_est[sel].mean()) if n else nan,
            "ratio": float(step_est[sel].sum() / step_gt[sel].sum()) if scored else nan,
            "median_ratio": float(np.median(step_est[sel] / step_gt[sel])) if scored else nan,
        })
    return rows


def motion_fit(gt_yaw_deg: np.ndarray, est_yaw_deg: np.ndarray, gt_step_m: np.ndarray, est_step_m: np.ndarray) -> dict:
    """Straight-line fits of the estimate's frame-to-frame motion against GT's, over ``(M,)`` pairs.

    ``est_yaw = yaw_gain * gt_yaw + yaw_bias`` and ``est_step = step_gain * gt_step + step_offset``.
    They show what the per-turn table and t_rel hide: a gain below 1 is a network that shrinks
    every motion towards the mean (turns too small, slow frames too fast), and a yaw bias a
    heading that drifts between turns (``yaw_bias_deg_per_100m``: the bias summed over 100 m of
    GT path). Yaw is positive to the right, as in the per-turn table (:mod:`undeepvo.evaluation.turns`).

    Returns:
        ``{"pairs", "yaw_gain", "yaw_bias_deg", "yaw_bias_deg_per_100m", "step_gain", "step_offset_m"}``
        (NaN where GT has no spread to fit against).
    """
    g, e = np.asarray(gt_yaw_deg, np.float64), np.asarray(est_yaw_deg, np.float64)
    gs, es = np.asarray(gt_step_m, np.float64), np.asarray(est_step_m, np.float64)

    def line(x, y):
        if len(x) < 2 or np.ptp(x) == 0:
            return float("nan"), float("nan")
        slope, offset = np.polyfit(x, y, 1)
        return float(slope), float(offset)

    yaw_gain, yaw_bias = line(g, e)
    step_gain, step_offset = line(gs, es)
    path = float(gs.sum())
    return {
        "pairs": int(len(g)), "yaw_gain": yaw_gain, "yaw_bias_deg": yaw_bias,
        "yaw_bias_deg_per_100m": yaw_bias * len(g) / path * 100.0 if path > 0 else float("nan"),
        "step_gain": step_gain, "step_offset_m": step_offset,
    }


def motion_fit_of(trajectories: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """:func:`motion_fit` over the frame pairs of ``[(gt, est), ...]`` ``(N, 4, 4)`` trajectories."""
    parts = []
    for gt, est in trajectories:
        gt, est = _check_pair(gt, est)
        m_gt, m_est = relative_motion(gt), relative_motion(est)
        # relative_motion's yaw is positive to the left; the turn table's (and KITTI's ry) to the right
        parts.append((-m_gt["yaw_deg"], -m_est["yaw_deg"], m_gt["step_m"], m_est["step_m"]))
    return motion_fit(*(np.concatenate([p[i] for p in parts]) for i in range(4)))


# ---------------------------------------------------------------------------------------------
# 5-frame snippet ATE (SfMLearner / monodepth2)
# ---------------------------------------------------------------------------------------------


def snippet_errors(
    gt: np.ndarray, est: np.ndarray, snippet_length: int = SNIPPET_LENGTH
) -> tuple[np.ndarray, np.ndarray]:
    """Per-snippet ATE of SfMLearner's ``compute_ate`` for every snippet start (stride 1).

    For the snippet of frames ``i .. i+n-1`` both trajectories are re-expressed relative to frame
    ``i`` (positions of ``inv(T_i) T_{i+k}``), the estimate is multiplied by the least-squares
    scale ``s = sum(gt * pred) / sum(pred ** 2)`` (over all coordinates; ``s = 1`` if the estimate
    does not move), and the error is SfMLearner's ``sqrt(sum(|s pred - gt|^2)) / n``. NB: that is
    the published convention (a root-sum-square divided by ``n``), not an RMSE; the true RMSE,
    ``sqrt(sum(|s pred - gt|^2) / n)``, is ``sqrt(n)`` times larger and is returned as well.

    Args:
        gt, est: ``(N, 4, 4)``.

    Returns:
        ``(S,)`` SfMLearner errors and ``(S,)`` true RMSEs, metres, ``S = N - n + 1`` (may be 0).
    """
    gt, est = _check_pair(gt, est)
    if snippet_length < 2:
        raise ValueError(f"snippet_length must be >= 2, got {snippet_length}")
    starts = np.arange(0, len(gt) - snippet_length + 1)
    if len(starts) == 0:
        return np.zeros(0), np.zeros(0)
    index = starts[:, None] + np.arange(snippet_length)[None, :]  # (S, n)

    def local_positions(poses):
        return (np.linalg.inv(poses[starts])[:, None] @ poses[index])[..., :3, 3]  # (S, n, 3)

    p_gt, p_est = local_positions(gt), local_positions(est)
    denom = np.sum(p_est**2, axis=(1, 2))
    scale = np.where(denom > 0, np.sum(p_gt * p_est, axis=(1, 2)) / np.where(denom > 0, denom, 1.0), 1.0)
    sq = np.sum((scale[:, None, None] * p_est - p_gt) ** 2, axis=(1, 2))
    return np.sqrt(sq) / snippet_length, np.sqrt(sq / snippet_length)


def snippet_ate(gt: np.ndarray, est: np.ndarray, snippet_length: int = SNIPPET_LENGTH) -> dict:
    """Summary of :func:`snippet_errors`: ``{"mean", "std", "rmse_mean", "snippets", "snippet_length"}``.

    ``mean`` +- ``std`` is the figure SfMLearner / monodepth2 tables report (per-snippet scale).
    """
    sfm, rmse = snippet_errors(gt, est, snippet_length)
    return _snippet_summary(sfm, rmse, snippet_length)


def _snippet_summary(sfm: np.ndarray, rmse: np.ndarray, snippet_length: int) -> dict:
    nan = float("nan")
    return {
        "mean": float(np.mean(sfm)) if len(sfm) else nan,
        "std": float(np.std(sfm)) if len(sfm) else nan,
        "rmse_mean": float(np.mean(rmse)) if len(rmse) else nan,
        "snippets": int(len(sfm)),
        "snippet_length": int(snippet_length),
        "scaling": "per-snippet least squares s = sum(gt*pred)/sum(pred^2)",
    }


# ---------------------------------------------------------------------------------------------
# Everything for a set of sequences
# ---------------------------------------------------------------------------------------------


def evaluate_sequence(
    gt: np.ndarray, est: np.ndarray, precision: str = DEFAULT_PRECISION
) -> tuple[dict, SegmentErrors]:
    """All metrics of one sequence. Returns the JSON-ready dict and its segments (for pooling)."""
    gt, est = _check_pair(gt, est)
    segments = relative_errors(gt, est, precision=precision)
    result = {
        "frames": int(len(gt)),
        "path_length_m": float(trajectory_distances(gt)[-1]),
        **mean_relative_error(segments),
        "per_length": per_length_errors(segments),
        "ate": {a: ate(gt, est, a) for a in ALIGNMENTS},
        "rpe": rpe(gt, est),
        "snippet_ate": snippet_ate(gt, est),
        "speed_bins": speed_bin_ratios(gt, est),
        "motion_fit": motion_fit_of([(gt, est)]),
        "turns": turn_table(gt, est),
    }
    return result, segments


def _pooled_ate(gt: dict, est: dict, names: list[str], align: str) -> dict:
    """ATE over all frames of all sequences, each sequence aligned on its own."""
    errors, scales = [], []
    for name in names:
        aligned, scale = align_positions(gt[name], est[name], align)
        errors.append(np.linalg.norm(aligned - gt[name][:, :3, 3], axis=1))
        scales.append(scale)
    err = np.concatenate(errors)
    return {
        **_position_error_summary(err, align),
        "scales": {name: float(s) for name, s in zip(names, scales)},  # one alignment per sequence
    }


def _pooled_rpe(gt: dict, est: dict, names: list[str]) -> dict:
    trans, rot = [], []
    for name in names:
        g, e = gt[name], est[name]
        if len(g) < 2:
            continue
        error = np.linalg.inv(np.linalg.inv(g[:-1]) @ g[1:]) @ (np.linalg.inv(e[:-1]) @ e[1:])
        trans.append(np.linalg.norm(error[:, :3, 3], axis=1))
        rot.append(np.degrees(rotation_angle(error[:, :3, :3])))
    trans = np.concatenate(trans) if trans else np.zeros(0)
    rot = np.concatenate(rot) if rot else np.zeros(0)
    nan = float("nan")

    def rms(x):
        return float(np.sqrt(np.mean(x**2))) if len(x) else nan

    return {
        "delta": 1,
        "pairs": int(len(trans)),
        "trans_rmse_m": rms(trans),
        "trans_mean_m": float(np.mean(trans)) if len(trans) else nan,
        "rot_rmse_deg": rms(rot),
        "rot_mean_deg": float(np.mean(rot)) if len(rot) else nan,
    }


def _pooled_speed_bins(gt: dict, est: dict, names: list[str]) -> list[dict]:
    """:func:`speed_bin_ratios` over the frame pairs of all sequences."""
    steps = [frame_steps(gt[n], est[n]) for n in names]
    return speed_bins_from_steps(np.concatenate([g for g, _ in steps]), np.concatenate([e for _, e in steps]))


def evaluate_odometry(gt: dict, est: dict, precision: str = DEFAULT_PRECISION) -> dict:
    """Score estimated trajectories against ground truth, per sequence and pooled.

    Args:
        gt, est: sequence name -> ``(N, 4, 4)`` ``T_w_cam``; every sequence of ``est`` needs a GT
            of the same length (``gt`` may hold more sequences; only those in ``est`` are scored).
        precision: "float32" (default, devkit mirror) or "float64" for the relative error.

    Returns:
        JSON-ready dict::

            {"precision", "segment_lengths_m", "step_frames",
             "sequences": {name: {"frames", "path_length_m", "t_rel", "r_rel", "segments",
                                  "per_length": [...], "ate": {"none", "se3", "sim3"},
                                  "rpe", "snippet_ate", "speed_bins": [...], "motion_fit", "turns": [...]}},
             "pooled": {same keys; rates pooled over all segments of all sequences},
             "sequence_mean": {"t_rel", "r_rel", "ate_rmse": {align: m}} (plain mean of sequences)}

        ``t_rel`` is in %, ``r_rel`` in deg/100 m, ATE/RPE in metres and degrees.
    """
    _check_precision(precision)
    if not est:
        raise ValueError("no estimated sequence to evaluate")
    names = sorted(est)  # the devkit pools sequences in ascending order
    missing = [n for n in names if n not in gt]
    if missing:
        raise ValueError(f"no ground truth for sequence(s) {', '.join(missing)}")
    gt = {n: check_poses(gt[n], f"gt[{n}]") for n in names}
    est = {n: check_poses(est[n], f"est[{n}]") for n in names}
    sequences, all_segments = {}, []
    for name in names:
        sequences[name], segments = evaluate_sequence(gt[name], est[name], precision)
        all_segments.append(segments)
    pooled_segments = SegmentErrors.concatenate(all_segments, precision)
    snippet_parts = [snippet_errors(gt[n], est[n]) for n in names]
    pooled = {
        "sequences": names,
        "frames": int(sum(len(gt[n]) for n in names)),
        "path_length_m": float(sum(sequences[n]["path_length_m"] for n in names)),
        **mean_relative_error(pooled_segments),
        "per_length": per_length_errors(pooled_segments),
        "ate": {a: _pooled_ate(gt, est, names, a) for a in ALIGNMENTS},
        "rpe": _pooled_rpe(gt, est, names),
        "speed_bins": _pooled_speed_bins(gt, est, names),
        "motion_fit": motion_fit_of([(gt[n], est[n]) for n in names]),
        "snippet_ate": _snippet_summary(
            np.concatenate([p[0] for p in snippet_parts]), np.concatenate([p[1] for p in snippet_parts]),
            SNIPPET_LENGTH,
        ),
    }
    scored = [n for n in names if sequences[n]["segments"] > 0]
    sequence_mean = {
        "sequences": scored,
        "t_rel": float(np.mean([sequences[n]["t_rel"] for n in scored])) if scored else float("nan"),
        "r_rel": float(np.mean([sequences[n]["r_rel"] for n in scored])) if scored else float("nan"),
        "ate_rmse": {a: float(np.mean([sequences[n]["ate"][a]["rmse"] for n in names])) for a in ALIGNMENTS},
    }
    return {
        "precision": precision,
        "segment_lengths_m": list(SEGMENT_LENGTHS_M),
        "step_frames": STEP_FRAMES,
        "sequences": sequences,
        "pooled": pooled,
        "sequence_mean": sequence_mean,
    }


# ---------------------------------------------------------------------------------------------
# Reading pose files and folders
# ---------------------------------------------------------------------------------------------

KITTI_COLUMNS = 12  # row-major 3x4 [R | t]
INDEXED_COLUMNS = 13  # frame index + 12 (kitti-odom-eval's format for trajectories with gaps)
SEQUENCE_FILE = re.compile(r"^(\d+)\.txt$")


def read_trajectory(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a pose file in KITTI format (12 numbers a line) or the indexed format (13 numbers).

    The indexed format (Huangying-Zhan/kitti-odom-eval) starts each line with the frame index;
    indices must be whole numbers, >= 0 and strictly increasing.

    Returns:
        ``(N, 4, 4)`` float64 poses and ``(N,)`` int64 frame indices (``None`` for a KITTI file).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: pose file not found")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read ({exc})") from None
    first = next(((n, line) for n, line in enumerate(lines, 1) if line.strip()), None)
    if first is None:
        raise DataError(f"{path}: no poses")
    columns = len(first[1].split())
    if columns == KITTI_COLUMNS:
        return read_poses(path), None  # names file:line for every malformed line
    if columns != INDEXED_COLUMNS:
        raise DataError(
            f"{where(path, first[0])}: expected {KITTI_COLUMNS} numbers (KITTI pose: row-major 3x4) "
            f"or {INDEXED_COLUMNS} (indexed: frame index + 12), found {columns}"
        )
    return _read_indexed(path, lines)


def _read_indexed(path: Path, lines: list[str]) -> tuple[np.ndarray, np.ndarray]:
    rows, indices = [], []
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            values = np.array([float(x) for x in line.split()], dtype=np.float64)
        except ValueError as exc:
            raise DataError(f"{where(path, lineno)}: not a list of numbers ({exc})") from None
        if values.size != INDEXED_COLUMNS:
            raise DataError(
                f"{where(path, lineno)}: expected {INDEXED_COLUMNS} numbers (indexed format: frame index + 12), "
                f"found {values.size}"
            )
        if not np.all(np.isfinite(values)):
            raise DataError(f"{where(path, lineno)}: non-finite value (nan or inf)")
        index = values[0]
        if index < 0 or index != int(index):
            raise DataError(f"{where(path, lineno)}: frame index {values[0]:g} is not a whole number >= 0")
        if indices and int(index) <= indices[-1]:
            raise DataError(
                f"{where(path, lineno)}: frame index {int(index)} does not increase (previous {indices[-1]})"
            )
        indices.append(int(index))
        rows.append(values[1:])
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.stack(rows).reshape(-1, 3, 4)
    return poses, np.array(indices, dtype=np.int64)


def load_pose_pair(gt_path, est_path) -> tuple[np.ndarray, np.ndarray, dict]:
    """Read a GT file (KITTI format) and an estimate (KITTI or indexed) as frame-aligned arrays.

    An indexed estimate is matched to GT rows by frame index; the evaluation then runs on the
    matched frames only (GT restricted to them; start frames step over matched frames).

    Returns:
        ``gt (N, 4, 4)``, ``est (N, 4, 4)`` and ``{"gt_file", "est_file", "format", "frames"}``.
    """
    gt, gt_index = read_trajectory(gt_path)
    if gt_index is not None:
        raise DataError(f"{gt_path}: ground truth must be a KITTI pose file (12 numbers a line), not indexed")
    est, est_index = read_trajectory(est_path)
    info = {"gt_file": str(gt_path), "est_file": str(est_path), "format": "kitti", "frames": int(len(est))}
    if est_index is None:
        if len(est) != len(gt):
            raise DataError(
                f"{est_path} has {len(est)} poses but its ground truth {gt_path} has {len(gt)}; "
                "they must have one pose per frame"
            )
        return gt, est, info
    if est_index[-1] >= len(gt):
        raise DataError(
            f"{est_path}: frame index {int(est_index[-1])} is beyond its ground truth {gt_path} ({len(gt)} frames)"
        )
    info.update(format="indexed", gt_frames=int(len(gt)), missing_frames=int(len(gt) - len(est)))
    return gt[est_index], est, info


def _sequence_files(folder: Path) -> dict[str, Path]:
    return {m.group(1): p for p in sorted(folder.iterdir()) if (m := SEQUENCE_FILE.match(p.name)) and p.is_file()}


def load_odometry_inputs(gt_path, est_path) -> tuple[dict, dict, dict]:
    """Load what ``undeepvo eval odom --gt GT --est EST`` scores.

    ``GT`` and ``EST`` are either two pose files (the sequence is named after the GT file's stem)
    or two folders of ``NN.txt`` files: every sequence in ``EST`` is scored against ``GT/NN.txt``
    (or ``GT/poses/NN.txt``, so a KITTI root works too).

    Returns:
        ``gt`` and ``est`` dicts name -> ``(N, 4, 4)`` and ``info`` name -> input description.
    """
    gt_path, est_path = Path(gt_path), Path(est_path)
    for p in (gt_path, est_path):
        if not p.exists():
            raise DataError(f"{p}: not found")
    if gt_path.is_file() and est_path.is_file():
        gt, est, info = load_pose_pair(gt_path, est_path)
        return {gt_path.stem: gt}, {gt_path.stem: est}, {gt_path.stem: info}
    if not (gt_path.is_dir() and est_path.is_dir()):
        raise DataError(f"--gt {gt_path} and --est {est_path} must both be pose files or both folders")
    est_files = _sequence_files(est_path)
    if not est_files:
        raise DataError(f"{est_path}: no sequence files named NN.txt")
    gt_files = _sequence_files(gt_path)
    if not gt_files and (gt_path / "poses").is_dir():
        gt_path = gt_path / "poses"
        gt_files = _sequence_files(gt_path)
    missing = [name for name in est_files if name not in gt_files]
    if missing:
        raise DataError(
            f"{gt_path}: no ground truth for sequence(s) {', '.join(missing)} of {est_path} "
            f"(looked for {', '.join(n + '.txt' for n in missing)})"
        )
    gt, est, info = {}, {}, {}
    for name, path in est_files.items():
        gt[name], est[name], info[name] = load_pose_pair(gt_files[name], path)
    return gt, est, info
