"""Photometric comparison of images: SSIM + L1, as in Monodepth and UnDeepVO."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def ssim(x: torch.Tensor, y: torch.Tensor, c1: float = 0.01**2, c2: float = 0.03**2) -> torch.Tensor:
    """Per-pixel SSIM over 3x3 windows (Monodepth's variant: box window, reflection padding).

    Args:
        x, y: ``(B, C, H, W)`` images in [0, 1].

    Returns:
        ``(B, C, H, W)`` SSIM in [-1, 1] (1 = identical).
    """
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"ssim expects two (B, C, H, W) tensors of one shape, got {tuple(x.shape)}, {tuple(y.shape)}")
    C = x.shape[1]
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    # All five local means in one depthwise 3x3 box filter: on CPUs this is ~1.5x faster than
    # five avg_pool2d calls, forward and backward.
    stats = torch.cat([x, y, x * x, y * y, x * y], 1)
    box = torch.full((5 * C, 1, 3, 3), 1.0 / 9.0, dtype=stats.dtype, device=stats.device)
    mu_x, mu_y, xx, yy, xy = F.conv2d(stats, box, groups=5 * C).split(C, 1)
    sigma_x = xx - mu_x**2
    sigma_y = yy - mu_y**2
    sigma_xy = xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
    return num / den


def photometric_error(synthesized: torch.Tensor, target: torch.Tensor, ssim_weight: float = 0.85) -> torch.Tensor:
    """The paper's per-pixel appearance error ``l_s (1 - SSIM) / 2 + (1 - l_s) |I - I'|``.

    Args:
        synthesized, target: ``(B, C, H, W)`` images in [0, 1].
        ssim_weight: ``lambda_s`` (0.85 in the paper).

    Returns:
        ``(B, 1, H, W)`` error, averaged over channels.
    """
    l1 = (synthesized - target).abs().mean(1, keepdim=True)
    if ssim_weight == 0:
        return l1
    dssim = ((1 - ssim(synthesized, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return ssim_weight * dssim + (1 - ssim_weight) * l1


def masked_photometric_loss(synthesized, target, valid, ssim_weight: float = 0.85) -> torch.Tensor:
    """Mean photometric error over the ``valid`` pixels of a synthesised view.

    Invalid pixels (sampled from outside the other view) are replaced by the target before the
    comparison. Otherwise the 3x3 SSIM windows of their valid neighbours would compare zeros
    against the image: an error no depth can explain, whose gradient pulls the depth of the
    out-of-view border strips towards values that bring them into view (too far, for forward
    motion and for the stereo strip).

    Args:
        synthesized, target: ``(B, C, H, W)`` in [0, 1].
        valid: ``(B, 1, H, W)`` bool.

    Returns:
        scalar.
    """
    filled = torch.where(valid, synthesized, target)
    return masked_mean(photometric_error(filled, target, ssim_weight), valid)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` ``(B, C, H, W)`` over pixels where ``mask`` ``(B, 1, H, W)`` is true.

    Returns 0 (with a gradient path) when the mask is empty, so a batch with no valid pixel
    cannot turn the loss into NaN.
    """
    m = mask.to(values.dtype).expand_as(values)
    return (values * m).sum() / m.sum().clamp(min=1.0)
