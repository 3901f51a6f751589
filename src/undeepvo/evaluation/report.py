"""Text tables and JSON files for evaluation results (the dicts of odometry.py and depth.py)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

ALIGN_DESCRIPTIONS = {
    "none": "no alignment (positions compared as given, both in frame-0 coordinates)",
    "se3": "SE(3) alignment of positions (Umeyama, rotation + translation, no scale)",
    "sim3": "Sim(3) alignment of positions (Umeyama, rotation + translation + scale)",
}


def _num(value, digits: int = 3, width: int = 8) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return f"{'n/a':>{width}}"
    return f"{value:>{width}.{digits}f}"


def format_odometry_table(result: dict, align: str = "se3") -> str:
    """Per-sequence table in the layout of UnDeepVO's Table I (rows: sequences, then means).

    Columns: t_rel (%), r_rel (deg/100m), ATE RMSE (m) after ``align``, (Sim(3) scale), segments.
    The "pooled" row is the devkit's score (mean over all segments of all sequences); the
    "mean of seqs" row (shown for several sequences) averages the per-sequence values, as
    papers' "mean" rows usually do.
    """
    if align not in ALIGN_DESCRIPTIONS:
        raise ValueError(f"align must be one of {sorted(ALIGN_DESCRIPTIONS)}, got {align!r}")
    show_scale = align == "sim3"
    header = f"{'seq':<13}{'t_rel (%)':>10}{'r_rel (deg/100m)':>18}{'ATE ' + align + ' (m)':>14}"
    header += f"{'scale':>9}" if show_scale else ""
    header += f"{'segments':>10}"
    lines = [
        f"KITTI odometry: relative error of the official devkit ({result['precision']}), "
        f"segments {int(result['segment_lengths_m'][0])}-{int(result['segment_lengths_m'][-1])} m",
        f"ATE alignment: {align} = {ALIGN_DESCRIPTIONS[align]}",
        header,
        "-" * len(header),
    ]

    def row(label, rates, ate_entry, segments):
        text = f"{label:<13}{_num(rates.get('t_rel'), 3, 10)}{_num(rates.get('r_rel'), 3, 18)}"
        text += _num(ate_entry.get("rmse"), 3, 14)
        if show_scale:
            text += _num(ate_entry.get("scale"), 4, 9)
        return text + f"{segments:>10}"

    for name, seq in result["sequences"].items():
        lines.append(row(name, seq, seq["ate"][align], seq["segments"]))
    lines.append("-" * len(header))
    if len(result["sequences"]) > 1:
        mean = result["sequence_mean"]
        lines.append(row("mean of seqs", mean, {"rmse": mean["ate_rmse"][align]}, ""))
    pooled = result["pooled"]
    lines.append(row("pooled", pooled, pooled["ate"][align], pooled["segments"]))
    return "\n".join(lines)


def format_per_length_table(entry: dict, title: str = "pooled") -> str:
    """Errors per segment length of one ``sequences[name]`` or ``pooled`` entry."""
    lines = [
        f"per segment length ({title}):",
        f"{'length (m)':>10}{'t_rel (%)':>11}{'r_rel (deg/100m)':>18}{'segments':>10}",
    ]
    for row in entry["per_length"]:
        lines.append(
            f"{row['length_m']:>10.0f}{_num(row['t_rel'], 3, 11)}{_num(row['r_rel'], 3, 18)}{row['segments']:>10}"
        )
    return "\n".join(lines)


def format_odometry_extras(result: dict) -> str:
    """One line each for the pooled frame-to-frame RPE and the 5-frame snippet ATE."""
    pooled = result["pooled"]
    r, s = pooled["rpe"], pooled["snippet_ate"]
    return "\n".join([
        f"RPE frame to frame (no alignment): trans RMSE {_num(r['trans_rmse_m'], 4, 0)} m, "
        f"rot RMSE {_num(r['rot_rmse_deg'], 4, 0)} deg over {r['pairs']} pairs",
        f"{s['snippet_length']}-frame snippet ATE (SfMLearner convention, {s['scaling']}): "
        f"{_num(s['mean'], 4, 0)} +- {_num(s['std'], 4, 0)} m over {s['snippets']} snippets",
    ])


def format_speed_bins(rows: list[dict], title: str = "pooled") -> str:
    """The rows of :func:`undeepvo.evaluation.odometry.speed_bin_ratios` as a text table."""
    lines = [
        f"translation by speed ({title}; ratio = sum |t_est| / sum |t_gt|, 1.0 = right scale):",
        f"{'GT step':>12}{'pairs':>7}{'GT mean (m)':>13}{'est mean (m)':>14}{'ratio':>8}{'median':>8}",
    ]
    for r in rows:
        lines.append(
            f"{r['bin']:>12}{r['pairs']:>7}{_num(r['gt_mean_m'], 3, 13)}{_num(r['est_mean_m'], 3, 14)}"
            f"{_num(r['ratio'], 3, 8)}{_num(r['median_ratio'], 3, 8)}"
        )
    return "\n".join(lines)


def format_motion_fit(fit: dict, title: str = "pooled") -> str:
    """:func:`undeepvo.evaluation.odometry.motion_fit` as two lines (1.0 gains and 0 biases are right)."""
    return (
        f"frame-to-frame motion against GT ({title}, {fit['pairs']} pairs): yaw = {_num(fit['yaw_gain'], 3, 0).strip()} x GT "
        f"{fit['yaw_bias_deg']:+.4f} deg (heading drift {fit['yaw_bias_deg_per_100m']:+.2f} deg/100 m, + = right)\n"
        f"  step = {_num(fit['step_gain'], 3, 0).strip()} x GT {fit['step_offset_m']:+.3f} m "
        "(a gain below 1 with an offset above 0: motion shrunk towards the mean)"
    )


def format_depth_table(result: dict) -> str:
    """Depth metrics in the usual monodepth order, with the evaluation settings."""
    names = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"]
    labels = ["abs_rel", "sq_rel", "rmse", "rmse_log", "d<1.25", "d<1.25^2", "d<1.25^3"]
    scaling = result["scaling"]
    if scaling["median_scaling"]:
        scale_text = (
            f"per-image median scaling (scale mean {scaling['scale_mean']:.4f}, std {scaling['scale_std']:.4f})"
        )
    else:
        scale_text = "no scaling (absolute metric depth)"
    crop_text = f"crop {result['crop']}" if result["crop"] else "no crop"
    lines = [
        f"Depth: {result['num_images']} images, {result['valid_pixels']} valid pixels, "
        f"GT in ({result['min_depth']:g}, {result['max_depth']:g}] m, {crop_text}, {scale_text}; "
        "metrics averaged over images",
        "".join(f"{label:>10}" for label in labels),
        "".join(_num(result["metrics"][n], 4, 10) for n in names),
    ]
    if result.get("bands"):
        lines += ["by GT distance (the pixels of all images pooled):",
                  f"{'band (m)':>12}{'pixels':>10}{'abs_rel':>10}{'median pred/GT':>16}"]
        for band in result["bands"]:
            lines.append(f"{band['min_m']:>6g} - {band['max_m']:<3g}{100 * band['share']:>9.1f}%"
                         f"{_num(band['abs_rel'], 4, 10)}{_num(band['median_ratio'], 3, 16)}")
    if result.get("skipped_images"):
        lines.append(f"skipped (no valid GT pixel): {', '.join(result['skipped_images'])}")
    return "\n".join(lines)


def _json_safe(value):
    """NaN / inf -> None (JSON has no NaN), tuples -> lists, numpy scalars -> Python numbers."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path, result: dict) -> None:
    """Write ``result`` as indented JSON (NaN as null), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_json_safe(result), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
