"""Top-view plot of an estimated trajectory, as PNG (matplotlib's Agg canvas; never a window)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_top_view(poses: np.ndarray, path, title: str = "", reference: np.ndarray | None = None, reference_label: str = "") -> Path:
    """Bird's-eye view of camera positions: x (right) against z (forward), equal axes, in metres.

    Args:
        poses: ``(N, 4, 4)`` ``T_w_k``.
        path: PNG to write.
        reference: optional ``(M, 4, 4)`` trajectory drawn underneath as given (no alignment),
            e.g. KITTI ground truth in the same frame as ``poses``.

    Returns:
        ``path``.
    """
    # Figure + FigureCanvasAgg directly: no pyplot, so no global backend or figure list is touched.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"poses must be (N, 4, 4) with N >= 1, got {poses.shape}")
    figure = Figure(figsize=(6, 6), dpi=100)
    FigureCanvasAgg(figure)
    ax = figure.add_subplot(1, 1, 1)
    if reference is not None:
        reference = np.asarray(reference, dtype=np.float64)
        ax.plot(reference[:, 0, 3], reference[:, 2, 3], color="#d62728", lw=1.5, label=reference_label or "reference")
    x, z = poses[:, 0, 3], poses[:, 2, 3]
    length = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
    ax.plot(x, z, color="#1f77b4", lw=1.2, label=f"estimate ({length:.4g} m)")
    ax.plot(x[0], z[0], "ks", ms=6, mfc="none", label="start")
    ax.plot(x[-1], z[-1], "k^", ms=6, label="end")
    ax.set_xlabel("x [m] (right)")
    ax.set_ylabel("z [m] (forward)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    return path
