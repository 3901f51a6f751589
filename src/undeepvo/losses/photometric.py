"""Photometric comparison of images: SSIM + L1, as in Monodepth and UnDeepVO."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _box_mean_views(x: torch.Tensor) -> torch.Tensor:
    """The 3x3 box mean as the sum of 9 shifted views: ``(B, C, H, W)`` -> ``(B, C, H - 2, W - 2)``."""
    H, W = x.shape[-2:]
    return sum(x[..., i : H - 2 + i, j : W - 2 + j] for i in range(3) for j in range(3)) / 9.0


def box_mean_3x3(x: torch.Tensor) -> torch.Tensor:
    """Means over 3x3 windows, no padding: ``(B, C, H, W)`` -> ``(B, C, H - 2, W - 2)``.

    Eager: one depthwise 3x3 convolution (on CPUs ~1.5x faster than avg_pool2d, forward and
    backward). Under ``torch.compile``: the sum of 9 shifted views, which inductor fuses with the
    rest of SSIM into one loop, where the convolution stays a separate library call (cpu preset,
    bf16, compiled loss, 2 cores: 0.427 -> 0.393 s a training step).
    """
    if torch.compiler.is_compiling():
        return _box_mean_views(x)
    box = torch.full((x.shape[1], 1, 3, 3), 1.0 / 9.0, dtype=x.dtype, device=x.device)
    return F.conv2d(x, box, groups=x.shape[1])


# SSIM's reflection padding: one pixel on each side, so its 3x3 windows cover the whole image.
_SSIM_PAD = (1, 1, 1, 1)


def _ssim_from_means(mu_x, mu_y, xx, yy, xy, c1: float, c2: float):
    """SSIM from the five local means ``E[x], E[y], E[x^2], E[y^2], E[xy]`` (each ``(B, C, H, W)``),
    with the parts its gradient needs: ``(ssim, A1, A2, B1, B2)``, where ``ssim = A1 A2 / (B1 B2)``,
    ``A1 = 2 mu_x mu_y + c1``, ``A2 = 2 sigma_xy + c2``, ``B1 = mu_x^2 + mu_y^2 + c1`` and
    ``B2 = sigma_x + sigma_y + c2``."""
    a1 = 2 * mu_x * mu_y + c1
    a2 = 2 * (xy - mu_x * mu_y) + c2
    b1 = mu_x**2 + mu_y**2 + c1
    b2 = (xx - mu_x**2) + (yy - mu_y**2) + c2
    return a1 * a2 / (b1 * b2), a1, a2, b1, b2


class _SSIMOfFirst(torch.autograd.Function):
    """SSIM with a hand-written gradient for ``x`` alone (``y``, the target view, is a constant).

    For ``torch.compile`` only: autograd's own gradient filters the 15-channel stack of all five
    statistics backwards and re-derives their forward values inside that loop; this one needs
    three adjoint box filters, of ``d/d mu_x``, ``d/d E[x^2]`` and ``d/d E[xy]``. Inductor fuses
    either, and the loss's forward + backward drops from 0.156 to 0.106 s, the compiled training
    step from 0.516 to 0.459 s (cpu preset, fp32, 2-core Zen 3, interleaved in one process). The
    forward values are recomputed in the backward from ``x`` and ``y`` instead of being stored:
    six fewer full-size tensors per call, at equal speed.
    """

    @staticmethod
    def _parts(x, y, c1, c2):
        """``(xp, yp, ssim, mu_x, mu_y, A1, A2, B1, B2)`` of ``x`` and ``y`` ``(B, C, H, W)``."""
        xp, yp = F.pad(x, _SSIM_PAD, mode="reflect"), F.pad(y, _SSIM_PAD, mode="reflect")
        mu_x, mu_y, xx, yy, xy = (_box_mean_views(t) for t in (xp, yp, xp * xp, yp * yp, xp * yp))
        s, a1, a2, b1, b2 = _ssim_from_means(mu_x, mu_y, xx, yy, xy, c1, c2)
        return xp, yp, s, mu_x, mu_y, a1, a2, b1, b2

    @staticmethod
    def forward(ctx, x, y, c1, c2):
        ctx.save_for_backward(x, y)
        ctx.constants = (c1, c2)
        return _SSIMOfFirst._parts(x, y, c1, c2)[2]

    @staticmethod
    def backward(ctx, grad):
        x, y = ctx.saved_tensors
        xp, yp, s, mu_x, mu_y, a1, a2, b1, b2 = _SSIMOfFirst._parts(x, y, *ctx.constants)
        den = b1 * b2
        # d ssim / d (mu_x, E[x^2], E[xy]), holding the other local means fixed:
        # sigma_x = E[x^2] - mu_x^2 and sigma_xy = E[xy] - mu_x mu_y both depend on mu_x.
        d_mu_x = 2 * mu_y * (a2 - a1) / den - s * 2 * mu_x * (1 / b1 - 1 / b2)
        d_xx = -s / b2
        d_xy = 2 * a1 / den

        def adjoint(g):  # of the valid box mean: (B, C, H, W) -> (B, C, H + 2, W + 2)
            return _box_mean_views(F.pad(g, (2, 2, 2, 2)))

        grad_xp = adjoint(grad * d_mu_x) + 2 * xp * adjoint(grad * d_xx) + yp * adjoint(grad * d_xy)
        return torch.ops.aten.reflection_pad2d_backward(grad_xp, x, list(_SSIM_PAD)), None, None, None


def ssim(x: torch.Tensor, y: torch.Tensor, c1: float = 0.01**2, c2: float = 0.03**2) -> torch.Tensor:
    """Per-pixel SSIM over 3x3 windows (Monodepth's variant: box window, reflection padding).

    Args:
        x, y: ``(B, C, H, W)`` images in [0, 1].

    Returns:
        ``(B, C, H, W)`` SSIM in [-1, 1] (1 = identical).

    Under ``torch.compile``, with gradients for ``x`` only (the loss's case: the synthesised view
    against a target image), the gradient is :class:`_SSIMOfFirst`'s, equal to autograd's to
    float rounding (``tests/test_losses.py``).
    """
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"ssim expects two (B, C, H, W) tensors of one shape, got {tuple(x.shape)}, {tuple(y.shape)}")
    if torch.compiler.is_compiling() and not y.requires_grad:
        return _SSIMOfFirst.apply(x, y, c1, c2)
    x = F.pad(x, _SSIM_PAD, mode="reflect")
    y = F.pad(y, _SSIM_PAD, mode="reflect")
    # Eager: the five statistics stacked, so one depthwise convolution filters them all.
    means = box_mean_3x3(torch.cat([x, y, x * x, y * y, x * y], 1)).split(x.shape[1], 1)
    return _ssim_from_means(*means, c1, c2)[0]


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


# Bounds of the exposure gain (see exposure_gain): real stereo pairs of KITTI differ by 0.4-3 %.
EXPOSURE_GAIN_RANGE = (0.5, 2.0)


def exposure_gain(synthesized: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per image and channel gain ``g`` that brings the synthesised view's mean to the target's.

    Two cameras (or one camera at two instants, under auto exposure) see the same surface with a
    different brightness: a global difference that no depth or pose explains, and which the
    photometric error would otherwise try to explain with them. ``g`` is the ratio of the means
    over the ``valid`` pixels, solved in closed form and detached (a nuisance, not a gradient
    path), clamped to :data:`EXPOSURE_GAIN_RANGE`; 1 where no pixel is valid.

    Args:
        synthesized, target: ``(B, C, H, W)``. valid: ``(B, 1, H, W)`` bool.

    Returns:
        ``(B, C, 1, 1)``.
    """
    m = valid.to(synthesized.dtype)
    num = (target.detach() * m).sum((2, 3), keepdim=True)
    den = (synthesized.detach() * m).sum((2, 3), keepdim=True)
    gain = torch.where(den > 1e-6, num / den.clamp(min=1e-6), torch.ones_like(den))
    return gain.clamp(*EXPOSURE_GAIN_RANGE)


def masked_photometric_loss(synthesized, target, valid, ssim_weight: float = 0.85, groups: int = 1,
                            exposure: bool = False) -> torch.Tensor:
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
        exposure: first scale the synthesised view by :func:`exposure_gain`.

    Returns:
        scalar.
    """
    if exposure:
        synthesized = synthesized * exposure_gain(synthesized, target, valid)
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
