"""Frame-to-frame motion statistics of trajectories, and how they compare with a reference.

Used to check that a synthetic world moves like KITTI (issue 9): per-frame yaw, pitch and step
length of the relative motion ``T_k^-1 T_k+1`` of KITTI-format poses (``T_w_cam`` per frame,
camera x right, y down, z forward). Pure numpy.

Signs: ``yaw`` is positive for a left turn (counter-clockwise seen from above), ``pitch``
positive when the camera tilts up, ``roll`` positive when its right side goes down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

YAW_PERCENTILES = (50, 75, 90, 95, 99)
YAW_BAND_DEG = (0.25, 2.0)  # "gentle turning": neither straight nor a sharp corner
STOPPED_STEP_M = 0.1


def relative_motion(poses: np.ndarray) -> dict:
    """Per-frame motion of one trajectory.

    Args:
        poses: ``(N, 4, 4)`` (or ``(N, 3, 4)``) ``T_w_cam`` per frame, ``N >= 2``.

    Returns:
        ``dict`` of ``(N - 1,)`` float64 arrays: ``yaw_deg``, ``pitch_deg``, ``roll_deg`` (Euler
        angles of the relative rotation, ``R = Rz(roll) Ry(-yaw) Rx(pitch)`` in the camera frame)
        and ``step_m`` (length of the relative translation).
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)) or len(poses) < 2:
        raise ValueError(f"poses must be (N, 4, 4) or (N, 3, 4) with N >= 2, got {poses.shape}")
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    # T_k^-1 T_k+1 = [R_k^T R_k+1 | R_k^T (t_k+1 - t_k)]
    R_rel = np.einsum("nji,njk->nik", R[:-1], R[1:])
    t_rel = np.einsum("nji,nj->ni", R[:-1], t[1:] - t[:-1])
    ry = np.arcsin(np.clip(-R_rel[:, 2, 0], -1.0, 1.0))  # about camera y (down): positive turns right
    rx = np.arctan2(R_rel[:, 2, 1], R_rel[:, 2, 2])
    rz = np.arctan2(R_rel[:, 1, 0], R_rel[:, 0, 0])
    return {"yaw_deg": -np.degrees(ry), "pitch_deg": np.degrees(rx), "roll_deg": np.degrees(rz),
            "step_m": np.linalg.norm(t_rel, axis=1)}


def motion_statistics(trajectories, frame_rate_hz: float = 10.0) -> dict:
    """Pooled statistics of the per-frame motion of several trajectories.

    Args:
        trajectories: list of ``(N_i, 4, 4)`` pose arrays (KITTI ``T_w_cam``).
        frame_rate_hz: to express speed changes as accelerations.

    Returns:
        ``dict`` of floats: ``frames`` (relative motions), ``distance_m``; ``yaw_abs_pXX_deg``
        for XX in :data:`YAW_PERCENTILES`; ``yaw_band_share`` (fraction of frames with ``|yaw|``
        in :data:`YAW_BAND_DEG`); ``yaw_left_deg`` / ``yaw_right_deg`` (total turning each way)
        and ``left_right_ratio``; ``step_p5_m``, ``step_p50_m``, ``step_p95_m``, ``step_max_m``;
        ``stopped_share`` (steps below :data:`STOPPED_STEP_M`); ``pitch_abs_p90_deg``;
        ``decel_p1_mps2`` and ``accel_p99_mps2`` (from changes of the step length).
    """
    motions = [relative_motion(p) for p in trajectories]
    if not motions:
        raise ValueError("no trajectories")
    yaw = np.concatenate([m["yaw_deg"] for m in motions])
    pitch = np.concatenate([m["pitch_deg"] for m in motions])
    step = np.concatenate([m["step_m"] for m in motions])
    accel = np.concatenate([np.diff(m["step_m"]) * frame_rate_hz**2 for m in motions])
    left, right = float(yaw[yaw > 0].sum()), float(-yaw[yaw < 0].sum())
    abs_yaw = np.abs(yaw)
    stats = {"frames": float(len(yaw)), "distance_m": float(step.sum())}
    for q in YAW_PERCENTILES:
        stats[f"yaw_abs_p{q}_deg"] = float(np.percentile(abs_yaw, q))
    stats["yaw_band_share"] = float(((abs_yaw >= YAW_BAND_DEG[0]) & (abs_yaw <= YAW_BAND_DEG[1])).mean())
    stats["yaw_left_deg"], stats["yaw_right_deg"] = left, right
    stats["left_right_ratio"] = left / right if right > 0 else float("inf")
    for q in (5, 50, 95):
        stats[f"step_p{q}_m"] = float(np.percentile(step, q))
    stats["step_max_m"] = float(step.max())
    stats["stopped_share"] = float((step < STOPPED_STEP_M).mean())
    stats["pitch_abs_p90_deg"] = float(np.percentile(np.abs(pitch), 90))
    stats["decel_p1_mps2"] = float(np.percentile(accel, 1)) if len(accel) else 0.0
    stats["accel_p99_mps2"] = float(np.percentile(accel, 99)) if len(accel) else 0.0
    return stats


@dataclass(frozen=True)
class Criterion:
    """One acceptance check on a statistic: a ratio to the reference's value, or a bound.

    ``kind``: ``"ratio"`` (``lo <= value / reference <= hi``), ``"min"`` (``value >= lo``),
    ``"max"`` (``value <= hi``) or ``"range"`` (``lo <= value <= hi``).
    """

    key: str
    kind: str
    lo: float = -np.inf
    hi: float = np.inf

    def check(self, value: float, reference: float | None) -> bool:
        if self.kind == "ratio":
            if reference is None or reference == 0:
                return False
            return self.lo <= value / reference <= self.hi
        return self.lo <= value <= self.hi

    def describe(self) -> str:
        if self.kind == "ratio":
            return f"{self.lo:g}-{self.hi:g}x ref"
        if self.kind == "min":
            return f">= {self.lo:g}"
        if self.kind == "max":
            return f"<= {self.hi:g}"
        return f"{self.lo:g}-{self.hi:g}"


# The acceptance of issue 9: a synthetic training split that moves like KITTI.
KITTI_LIKE = (
    *(Criterion(f"yaw_abs_p{q}_deg", "ratio", 0.5, 2.0) for q in YAW_PERCENTILES),
    Criterion("yaw_band_share", "min", lo=0.20),
    Criterion("left_right_ratio", "range", 0.8, 1.25),
    Criterion("step_p5_m", "max", hi=0.45),
    Criterion("step_p95_m", "min", lo=1.35),
    Criterion("step_max_m", "min", lo=2.2),
    Criterion("stopped_share", "min", lo=0.005),
    Criterion("pitch_abs_p90_deg", "ratio", 0.5, 2.0),
)

_LABELS = {
    "frames": "frames (relative motions)",
    "distance_m": "distance (m)",
    **{f"yaw_abs_p{q}_deg": f"\\|yaw\\| p{q} (deg)" for q in YAW_PERCENTILES},
    "yaw_band_share": f"share of \\|yaw\\| in {YAW_BAND_DEG[0]:g}-{YAW_BAND_DEG[1]:g} deg",
    "yaw_left_deg": "total left yaw (deg)",
    "yaw_right_deg": "total right yaw (deg)",
    "left_right_ratio": "left / right total yaw",
    "step_p5_m": "step p5 (m)",
    "step_p50_m": "step p50 (m)",
    "step_p95_m": "step p95 (m)",
    "step_max_m": "step max (m)",
    "stopped_share": f"stopped frames (step < {STOPPED_STEP_M:g} m)",
    "pitch_abs_p90_deg": "\\|pitch\\| p90 (deg)",
    "decel_p1_mps2": "braking p1 (m/s^2)",
    "accel_p99_mps2": "acceleration p99 (m/s^2)",
}


def check_criteria(stats: dict, reference: dict, criteria=KITTI_LIKE) -> dict:
    """``{key: passed}`` for each criterion (``reference``: the statistics ratios refer to)."""
    return {c.key: c.check(stats[c.key], reference.get(c.key)) for c in criteria}


def _fmt(key: str, value: float) -> str:
    if key == "frames":
        return f"{value:.0f}"
    if key.endswith("_share"):
        return f"{100 * value:.1f} %"
    if key in ("distance_m", "yaw_left_deg", "yaw_right_deg"):
        return f"{value:.0f}"
    return f"{value:.2f}"


def format_motion_table(stats_a: dict, stats_b: dict, names=("candidate", "reference"), criteria=KITTI_LIKE) -> str:
    """A Markdown table of two sets of statistics, with the criteria checked on ``stats_a``.

    Args:
        stats_a: the statistics being judged (e.g. a synthetic split).
        stats_b: the reference (e.g. KITTI 00-10); ratio criteria refer to it.
        names: column headers for ``stats_a`` and ``stats_b``.

    Returns:
        Markdown text: one row per statistic, columns ``statistic | a | b | target | pass``,
        and a last line saying how many criteria pass.
    """
    by_key = {c.key: c for c in criteria}
    rows = [f"| per frame | {names[0]} | {names[1]} | target | pass |", "|---|---|---|---|---|"]
    passed = check_criteria(stats_a, stats_b, criteria)
    for key, label in _LABELS.items():
        if key not in stats_a and key not in stats_b:
            continue
        a = _fmt(key, stats_a[key]) if key in stats_a else ""
        b = _fmt(key, stats_b[key]) if key in stats_b else ""
        target = by_key[key].describe() if key in by_key else ""
        ok = ("yes" if passed[key] else "**NO**") if key in by_key else ""
        rows.append(f"| {label} | {a} | {b} | {target} | {ok} |")
    rows.append("")
    rows.append(f"{sum(passed.values())} of {len(passed)} criteria pass.")
    return "\n".join(rows)
