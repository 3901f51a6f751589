"""Colour maps for depth (TensorBoard images, infer's PNGs, the demo report)."""

from __future__ import annotations

import numpy as np
import torch


def colorize_depth(depth, max_depth: float | None = None, cmap: str = "magma") -> torch.Tensor:
    """Colour-map depth by inverse depth (near = bright), as is usual for KITTI figures.

    Args:
        depth: ``(H, W)`` metres (tensor or array); values <= 0 are drawn black.
        max_depth: clip far depths; None uses the 95th percentile.

    Returns:
        ``(3, H, W)`` float tensor in [0, 1].
    """
    import matplotlib

    d = np.asarray(depth.detach().cpu() if isinstance(depth, torch.Tensor) else depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {d.shape}")
    valid = d > 0
    if not valid.any():
        return torch.zeros(3, *d.shape)
    inv = np.where(valid, 1.0 / np.maximum(d, 1e-6), 0.0)
    lo = 1.0 / (max_depth if max_depth else np.percentile(d[valid], 95))
    hi = inv[valid].max()
    norm = np.clip((inv - lo) / max(hi - lo, 1e-9), 0, 1)
    rgb = matplotlib.colormaps[cmap](norm)[..., :3]
    rgb[~valid] = 0
    return torch.from_numpy(rgb.transpose(2, 0, 1).astype(np.float32))


def depth_to_png_array(depth, max_depth: float | None = None) -> np.ndarray:
    """``(H, W, 3)`` uint8 colour image of a depth map (see :func:`colorize_depth`)."""
    rgb = colorize_depth(depth, max_depth).numpy().transpose(1, 2, 0)
    return (rgb * 255 + 0.5).astype(np.uint8)
