"""Evaluation figures, written as PNG with matplotlib's Agg canvas (no window, no pyplot state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from undeepvo.evaluation.odometry import align_positions
from undeepvo.inference.plots import new_figure, plot_top_view, save_figure


def plot_trajectory_top_view(gt: np.ndarray, est: np.ndarray, path, title: str = "", align: str = "none") -> Path:
    """Bird's-eye view (x right, z forward) of GT and estimate, as the devkit's path plot.

    Args:
        gt, est: ``(N, 4, 4)`` ``T_w_cam``.
        path: PNG to write.
        align: also draw the estimate after this alignment ("se3"/"sim3"; "none" draws it as given).

    Returns:
        ``path``.
    """
    aligned = None
    if align != "none":
        positions, scale = align_positions(gt, est, align)
        aligned = (positions, f"estimate, {align} aligned" + (f" (scale {scale:.3f})" if align == "sim3" else ""))
    return plot_top_view(est, path, title, reference=gt, reference_label="ground truth", aligned=aligned)


def plot_errors_per_length(per_length: list[dict], path, title: str = "") -> Path:
    """Translation (%) and rotation (deg/100 m) error against segment length (devkit tl / rl plots).

    Args:
        per_length: the ``per_length`` rows of an odometry result; lengths with fewer than 3
            segments are left out, as in the devkit.

    Returns:
        ``path``.
    """
    rows = [r for r in per_length if r["segments"] >= 3]
    lengths = [r["length_m"] for r in rows]
    figure = new_figure(10, 3.5)
    for k, (key, label) in enumerate((("t_rel", "Translation error [%]"), ("r_rel", "Rotation error [deg/100 m]"))):
        ax = figure.add_subplot(1, 2, k + 1)
        ax.plot(lengths, [r[key] for r in rows], "s-", color="#1f77b4", mfc="none")
        ax.set_xlabel("Path length [m]")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        if not rows:
            ax.text(0.5, 0.5, "no length with >= 3 segments", ha="center", va="center", transform=ax.transAxes)
    figure.suptitle(title or "Relative error per segment length")
    figure.tight_layout()
    return save_figure(figure, path)


def save_odometry_plots(gt: dict, est: dict, result: dict, out_dir, align: str = "se3") -> list[Path]:
    """Top view and per-length plots of every sequence, plus the pooled per-length plot.

    Writes ``trajectory_NN.png``, ``errors_NN.png`` and ``errors_pooled.png`` into ``out_dir``.
    """
    out_dir = Path(out_dir)
    written = []
    for name, seq in result["sequences"].items():
        written.append(plot_trajectory_top_view(
            gt[name], est[name], out_dir / f"trajectory_{name}.png", title=f"Sequence {name}", align=align))
        written.append(plot_errors_per_length(
            seq["per_length"], out_dir / f"errors_{name}.png", title=f"Sequence {name}: relative error per length"))
    written.append(plot_errors_per_length(
        result["pooled"]["per_length"], out_dir / "errors_pooled.png", title="All sequences (pooled)"))
    return written
