"""Photometric comparison of images: SSIM + L1, as in Monodepth and UnDeepVO."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def box_mean_3x3(x: torch.Tensor) -> torch.Tensor:
    """Means over 3x3 windows, no padding: ``(B, C, H, W)`` -> ``(B, C, H - 2, W - 2)``.

    Eager: one depthwise 3x3 convolution (on CPUs ~1.5x faster than avg_pool2d, forward and
    backward). Under ``torch.compile``: the sum of 9 shifted views, which inductor fuses with the
    rest of SSIM into one loop, where the convolution stays a separate library call (cpu preset,
    bf16, compiled loss, 2 cores: 0.427 -> 0.393 s a training step).
    """
    if torch.compiler.is_compiling():
        H, W = x.shape[-2:]
        return sum(x[..., i : H - 2 + i, j : W - 2 + j] for i in range(3) for j in range(3)) / 9.0
    box = torch.full((x.shape[1], 1, 3, 3), 1.0 / 9.0, dtype=x.dtype, device=x.device)
    return F.conv2d(x, box, groups=x.shape[1])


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
    stats = torch.cat([x, y, x * x, y * y, x * y], 1)
    mu_x, mu_y, xx, yy, xy = box_mean_3x3(stats).split(C, 1)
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


def masked_photometric_loss(synthesized, target, valid, ssim_weight: float = 0.85, groups: int = 1) -> torch.Tensor:
    """Mean photometric error over the ``valid`` pixels of a synthesised view.

    Invalid pixels (sampled from outside the other view) are replaced by the target before the
    comparison. Otherwise the 3x3 SSIM windows of their valid neighbours would compare zeros
    against the image: an error no depth can explain, whose gradient pulls the depth of the
    out-of-view border strips towards values that bring them into view (too far, for forward
    motion and for the stereo strip).

    Args:
        synthesized, target: ``(B, C, H, W)`` in [0, 1].
        valid: ``(B, 1, H, W)`` bool.
        groups: the batch is ``groups`` stacked batches of ``B / groups`` (see :func:`masked_mean`).

    Returns:
        scalar.
    """
    filled = torch.where(valid, synthesized, target)
    return masked_mean(photometric_error(filled, target, ssim_weight), valid, groups)


def masked_mean(values: torch.Tensor, mask: torch.Tensor, groups: int = 1) -> torch.Tensor:
    """Mean of ``values`` ``(B, C, H, W)`` over pixels where ``mask`` ``(B, 1, H, W)`` is true.

    ``groups > 1``: the batch is ``groups`` batches of ``B / groups`` stacked along dim 0 (the
    loss stacks the pairs that share a computation, so each op runs once on a bigger tensor);
    the result is the sum of each group's own masked mean, exactly what separate calls would add up to.

    Returns 0 (with a gradient path) for a group whose mask is empty, so a batch with no valid
    pixel cannot turn the loss into NaN.
    """
    m = mask.to(values.dtype).expand_as(values)
    if groups == 1:
        return (values * m).sum() / m.sum().clamp(min=1.0)
    if values.shape[0] % groups:
        raise ValueError(f"masked_mean: a batch of {values.shape[0]} cannot be split into {groups} groups")
    total = (values * m).reshape(groups, -1).sum(1)
    count = m.reshape(groups, -1).sum(1).clamp(min=1.0)
    return (total / count).sum()
