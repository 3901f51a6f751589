"""Turns of a drive: found in ground truth, scored on the estimate (sign and size of each).

A trajectory's ATE or t_rel says that it is wrong, not how. Most monocular-VO failures show up
in the turns first: a turn taken in the wrong direction, or one that is too small or too big.
:func:`turn_table` lists every turn of the GT drive with the heading change the estimate made
over the same frames.

Heading is the yaw of the camera's forward axis (z) in the ground plane of frame 0, measured
about the down axis (+y): ``heading = atan2(f_x, f_z)`` for the forward axis ``f = R[:, 2]``.
A positive heading change is a right turn (z rotates towards +x), a negative one a left turn.

A turn is a contiguous stretch of frames over which the GT heading keeps changing in one
direction: the per-frame heading rate (smoothed over ``smooth_frames``) is at least
``min_rate_deg`` in magnitude with one sign, allowing pauses of up to ``max_gap_frames``
frames, and the heading changes by at least ``min_turn_deg`` in all. Rates are per frame
(KITTI and the synthetic world are 10 Hz: 0.1 deg/frame = 1 deg/s).

The estimate's turn is then ``right`` (same sign, and at least :data:`MIN_TURN_FRACTION` of the
GT's size), ``missed`` (same sign but smaller) or ``wrong`` (the other way). Why "missed": a
pose network that predicts almost no rotation (-0.6 deg at a -91 deg corner) has the right sign
by chance of noise, and a sign-only count called that turn right while the plot showed a
straight line.
"""

from __future__ import annotations

import numpy as np

MIN_TURN_DEG = 20.0
MIN_RATE_DEG = 0.1  # per frame: below this the car drives straight (GT noise is ~0.01 deg/frame)
SMOOTH_FRAMES = 5
MAX_GAP_FRAMES = 10
MIN_TURN_FRACTION = 0.5  # an estimate turning less than half the GT's angle has missed the turn


def _check_poses(poses, name: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"{name} must be (N, 4, 4) with N >= 1, got {poses.shape}")
    return poses


def headings_deg(poses) -> np.ndarray:
    """Unwrapped heading of each pose, degrees.

    Args:
        poses: ``(N, 4, 4)`` ``T_w_cam`` (x right, y down, z forward).

    Returns:
        ``(N,)`` float64: ``atan2(f_x, f_z)`` of the forward axis, unwrapped so that a full
        circle reads 360 (not 0); positive is clockwise seen from above (a right turn).
    """
    poses = _check_poses(poses, "poses")
    forward = poses[:, :3, 2]
    return np.degrees(np.unwrap(np.arctan2(forward[:, 0], forward[:, 2])))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(first, last), ...]`` of the True stretches of a 1-D boolean array (inclusive ends)."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def find_turns(
    gt_poses,
    min_turn_deg: float = MIN_TURN_DEG,
    *,
    min_rate_deg: float = MIN_RATE_DEG,
    smooth_frames: int = SMOOTH_FRAMES,
    max_gap_frames: int = MAX_GAP_FRAMES,
) -> list[tuple[int, int]]:
    """Frame ranges ``[(start, end), ...]`` of the turns of a GT trajectory (see module docstring).

    Args:
        gt_poses: ``(N, 4, 4)``.
        min_turn_deg: smallest total heading change that counts as a turn (degrees, > 0).

    Returns:
        Inclusive frame ranges in order; the heading changes from frame ``start`` to ``end``.
    """
    if not min_turn_deg > 0 or not min_rate_deg > 0 or smooth_frames < 1 or max_gap_frames < 0:
        raise ValueError("need min_turn_deg > 0, min_rate_deg > 0, smooth_frames >= 1 and max_gap_frames >= 0")
    heading = headings_deg(gt_poses)
    if len(heading) < 2:
        return []
    rate = np.diff(heading)  # rate[i]: heading change from frame i to i + 1
    if smooth_frames > 1:
        # A moving mean keeps the sum (the heading change) of a stretch; 'same' keeps indices aligned.
        rate = np.convolve(rate, np.ones(smooth_frames) / smooth_frames, mode="same")
    turns = []
    for sign in (1.0, -1.0):
        stretches = _runs(sign * rate >= min_rate_deg)
        merged: list[list[int]] = []
        for first, last in stretches:
            between = rate[merged[-1][1] + 1 : first] if merged else None
            # A short pause merges, but never across a stretch turning the other way.
            if merged and first - merged[-1][1] - 1 <= max_gap_frames and not np.any(-sign * between >= min_rate_deg):
                merged[-1][1] = last
            else:
                merged.append([first, last])
        for first, last in merged:
            start, end = first, last + 1  # rate steps first..last move the heading from frame first to last + 1
            if abs(heading[end] - heading[start]) >= min_turn_deg:
                turns.append((start, end))
    return sorted(turns)


def turn_table(
    gt_poses,
    est_poses,
    min_turn_deg: float = MIN_TURN_DEG,
    **find_options,
) -> list[dict]:
    """Every GT turn with the heading change of the estimate over the same frames.

    Args:
        gt_poses, est_poses: ``(N, 4, 4)`` ``T_w_cam``, frame-aligned (each in its own world
            frame: only heading changes are compared, so no alignment is needed).
        min_turn_deg: smallest GT heading change that counts as a turn.
        find_options: ``min_rate_deg``, ``smooth_frames``, ``max_gap_frames`` of :func:`find_turns`.

    Returns:
        One dict per turn, in order::

            {"start_frame", "end_frame", "frames",   # inclusive range, and end - start
             "gt_deg", "est_deg",                      # heading change; > 0 is a right turn
             "direction",                              # "right", "missed" or "wrong" (module docstring)
             "sign_correct",                           # bool: direction == "right"
             "size_error_pct"}                         # 100 (|est| - |gt|) / |gt|: size, whatever the sign
    """
    gt = _check_poses(gt_poses, "gt_poses")
    est = _check_poses(est_poses, "est_poses")
    if len(gt) != len(est):
        raise ValueError(f"gt_poses has {len(gt)} poses but est_poses has {len(est)}")
    gt_heading, est_heading = headings_deg(gt), headings_deg(est)
    rows = []
    for start, end in find_turns(gt, min_turn_deg, **find_options):
        gt_deg = float(gt_heading[end] - gt_heading[start])
        est_deg = float(est_heading[end] - est_heading[start])
        if est_deg * gt_deg < 0:
            direction = "wrong"
        elif abs(est_deg) < MIN_TURN_FRACTION * abs(gt_deg):
            direction = "missed"
        else:
            direction = "right"
        rows.append({
            "start_frame": start,
            "end_frame": end,
            "frames": end - start,
            "gt_deg": gt_deg,
            "est_deg": est_deg,
            "direction": direction,
            "sign_correct": direction == "right",
            "size_error_pct": 100.0 * (abs(est_deg) - abs(gt_deg)) / abs(gt_deg),
        })
    return rows


def turn_summary(rows: list[dict]) -> dict:
    """``{"turns", "sign_correct", "missed", "mean_abs_size_error_pct"}`` of :func:`turn_table`
    rows: counts of turns taken the right way and of turns missed (see the module docstring); the
    mean is NaN without turns."""
    return {
        "turns": len(rows),
        "sign_correct": sum(r["sign_correct"] for r in rows),
        "missed": sum(r["direction"] == "missed" for r in rows),
        "mean_abs_size_error_pct": float(np.mean([abs(r["size_error_pct"]) for r in rows])) if rows else float("nan"),
    }


_VERDICT = {"right": "ok", "missed": "MISSED", "wrong": "WRONG"}


def summary_line(summary: dict) -> str:
    """``"7 of 10 turns in the right direction (2 missed: under 50% of the GT's size)"``."""
    line = f"{summary['sign_correct']} of {summary['turns']} turns in the right direction"
    if summary["missed"]:
        line += f" ({summary['missed']} missed: under {MIN_TURN_FRACTION:.0%} of the GT's size)"
    return line


def format_turn_table(rows: list[dict], title: str = "") -> str:
    """The rows of :func:`turn_table` as a text table (heading changes in degrees, + = right)."""
    header = f"{'frames':>13}{'GT (deg)':>10}{'est (deg)':>11}{'turn':>7}{'size err (%)':>14}"
    lines = [title] if title else []
    lines += [header]
    for r in rows:
        lines.append(
            f"{r['start_frame']:>6}-{r['end_frame']:<6}{r['gt_deg']:>10.1f}{r['est_deg']:>11.1f}"
            f"{_VERDICT[r['direction']]:>7}{r['size_error_pct']:>14.1f}"
        )
    lines.append(summary_line(turn_summary(rows)))
    return "\n".join(lines)
