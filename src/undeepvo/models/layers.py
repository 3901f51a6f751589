"""Small building blocks shared by the networks."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

# ImageNet-like statistics; networks take images in [0, 1] and normalise internally so that
# callers (training, inference, exported models) never need to know them.
IMAGE_MEAN = 0.45
IMAGE_STD = 0.225


def scaled_channels(channels: int, width: float) -> int:
    """Channel count after applying the width multiplier (at least 4)."""
    return max(4, int(round(channels * width)))


PADDINGS = ("zeros", "replicate")


def check_padding(padding: str) -> str:
    if padding not in PADDINGS:
        raise ValueError(f"padding must be one of {PADDINGS}, got {padding!r}")
    return padding


def replicate_pad(x: torch.Tensor, pad_h: int, pad_w: int | None = None) -> torch.Tensor:
    """``(B, C, H, W)`` -> ``(B, C, H + 2 pad_h, W + 2 pad_w)`` (``pad_w`` defaults to ``pad_h``), the
    border filled with the edge values (``F.pad(x, [pad_w, pad_w, pad_h, pad_h], mode="replicate")``),
    built from slices and concatenation."""
    pad_w = pad_h if pad_w is None else pad_w
    top, bottom = x[:, :, :1].expand(-1, -1, pad_h, -1), x[:, :, -1:].expand(-1, -1, pad_h, -1)
    x = torch.cat([top, x, bottom], 2)
    left, right = x[..., :1].expand(-1, -1, -1, pad_w), x[..., -1:].expand(-1, -1, -1, pad_w)
    return torch.cat([left, x, right], 3)


def _doubled(x: torch.Tensor, dim: int, stencil: bool) -> torch.Tensor:
    """``x`` with dimension ``dim`` (2 or 3 of ``(B, C, H, W)``) twice as long: each value repeated
    (``stencil=False``, nearest), or align_corners=False linear interpolation (``stencil=True``):
    output ``2 i`` is ``0.25 x[i - 1] + 0.75 x[i]`` and ``2 i + 1`` is ``0.75 x[i] + 0.25 x[i + 1]``,
    the edges clamped. Each new pair of values is stacked next to its source along a new axis, so
    the layout of the other dimensions (channels_last or not) is kept."""
    if stencil:
        n = x.shape[dim]
        padded = replicate_pad(x, 1, 0) if dim == 2 else replicate_pad(x, 0, 1)  # the clamped edges
        before, after = padded.narrow(dim, 0, n), padded.narrow(dim, 2, n)
        pair = (0.25 * before + 0.75 * x, 0.75 * x + 0.25 * after)
    else:
        pair = (x, x)
    if x.is_contiguous(memory_format=torch.channels_last) and x.shape[1] > 1:
        # Stack in (B, H, W, C) order: the new axis goes after the spatial dimension, before C.
        nhwc = [t.permute(0, 2, 3, 1) for t in pair]
        return torch.stack(nhwc, dim).flatten(dim - 1, dim).permute(0, 3, 1, 2)
    return torch.stack(pair, dim + 1).flatten(dim, dim + 1)


def upsample(x: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    """``(B, C, h, w)`` -> ``(B, C, H, W)``: ``F.interpolate(x, size, mode=mode)`` for ``mode`` in
    ``("nearest", "bilinear")`` (bilinear with ``align_corners=False``).

    Under ``torch.compile``, an exact doubling (``(H, W) == (2 h, 2 w)``) of a tensor that a backward
    pass will go through is written as stacked slices (:func:`_doubled`): the same values, to float
    rounding. Why: inductor lowers
    ``F.interpolate`` to an index gather whose backward is a scatter-add (``index_put`` with
    accumulation), and the stacked form's backward is a plain sum. Measured on a Zen 5, cpu preset,
    bf16, compiled, interleaved in one process: the networks alone 152.8 -> 136.8 ms forward +
    backward, the whole step 214.8 -> 193.6 ms (medians of 30 and 60 pairs). Eager keeps
    ``F.interpolate``, one ATen kernel each way: the stacked form made the eager networks 1.12x
    slower (201.2 -> 226.2 ms, 20 pairs). So do compiled inference and export (no gradient: the
    forward alone was not measured faster), whose graphs stay as they were.
    """
    if mode not in ("nearest", "bilinear"):
        raise ValueError(f"mode must be 'nearest' or 'bilinear', got {mode!r}")
    h, w = x.shape[-2:]
    if torch.compiler.is_compiling() and torch.is_grad_enabled() and x.requires_grad and tuple(size) == (2 * h, 2 * w):
        stencil = mode == "bilinear"
        return _doubled(_doubled(x, 2, stencil), 3, stencil)
    return F.interpolate(x, size=size, mode=mode, align_corners=None if mode == "nearest" else False)


class Conv2d(nn.Conv2d):
    """``nn.Conv2d`` (same parameters and state-dict keys) whose replicate padding compiles.

    Under ``torch.compile`` the padding is :func:`replicate_pad`: inductor fuses it into the
    neighbouring kernels, and the fake kernel of ``aten.replication_pad2d_backward`` reports NCHW
    strides for channels_last inputs, which fails inductor's stride check (torch 2.13). Eager
    keeps ``replication_pad2d``, one pass instead of two concatenations (0.54 against 0.71 s a
    cpu-preset training step, measured).
    """

    def _conv_forward(self, input, weight, bias):
        if self.padding_mode == "replicate" and torch.compiler.is_compiling():
            padded = replicate_pad(input, *self.padding)  # padding is (pad_h, pad_w)
            return F.conv2d(padded, weight, bias, self.stride, 0, self.dilation, self.groups)
        return super()._conv_forward(input, weight, bias)


# Channel counts below this get the row form of BatchNorm2d when compiled on the CPU: a 512-bit
# vector holds 16 float32 values, and inductor vectorises a channels_last loop over the channels.
ROW_BATCH_NORM_CHANNELS = 16


def _rows(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``(B, C, H, W)`` -> ``(B * H, W * C)`` in ``dtype``: a view of a channels_last tensor's memory."""
    B, C, H, W = t.shape
    return t.permute(0, 2, 3, 1).reshape(B * H, W * C).to(dtype)


def _tiling(channels: int, width: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(C, W * C)``: ``per_channel @ _tiling(...)`` tiles a ``(C,)`` vector to ``(W * C,)``, lane ``j``
    holding channel ``j mod C``. A matrix product, because inductor keeps its result as a buffer;
    ``repeat`` would be re-derived as ``j mod C`` in every element of the loops that use it, which
    do not vectorise then."""
    return torch.eye(channels, dtype=dtype, device=device).repeat(1, width)


class _BatchNormRows(torch.autograd.Function):
    """Training-mode batch normalisation on ``(B * H, W * C)`` rows, with its closed-form backward:
    it saves only the input (in its own dtype) and the ``(C,)`` mean and inverse deviation.
    ``forward(x, weight, bias, eps)`` returns the output and the batch mean and (biased) variance."""

    @staticmethod
    def forward(ctx, x, weight, bias, eps):
        B, C, H, W = x.shape
        dtype = torch.promote_types(x.dtype, torch.float32)  # float32 for bf16 / fp16 activations
        with torch.autocast(x.device.type, enabled=False):  # autocast would round the tiling products
            rows = _rows(x, dtype)
            var_lanes, mean_lanes = torch.var_mean(rows, dim=0, correction=0)  # (W * C,): a lane per (w, c)
            mean = mean_lanes.view(W, C).mean(0)
            var = (var_lanes + mean_lanes * mean_lanes).view(W, C).mean(0) - mean * mean  # total variance
            invstd = torch.rsqrt(var + eps)
            scale = weight.to(dtype) * invstd
            tile = _tiling(C, W, dtype, x.device)
            out = rows * (scale @ tile) + (bias.to(dtype) - mean * scale) @ tile
        ctx.save_for_backward(x, weight, mean, invstd)
        ctx.mark_non_differentiable(mean, var)
        # A copy, not a view of ``out``: the ELU after it works in place.
        return out.to(x.dtype).view(B, H, W, C).permute(0, 3, 1, 2).clone(memory_format=torch.channels_last), mean, var

    @staticmethod
    def backward(ctx, grad_out, _grad_mean, _grad_var):
        x, weight, mean, invstd = ctx.saved_tensors
        B, C, H, W = x.shape
        dtype, count = mean.dtype, B * H * W
        with torch.autocast(x.device.type, enabled=False):
            rows, grad_rows = _rows(x, dtype), _rows(grad_out, dtype)
            tile = _tiling(C, W, dtype, x.device)
            normalised = (rows - mean @ tile) * (invstd @ tile)
            grad_bias = grad_rows.sum(0).view(W, C).sum(0)
            grad_weight = (grad_rows * normalised).sum(0).view(W, C).sum(0)
            grad_rows = ((weight.to(dtype) * invstd) @ tile) * (
                grad_rows - (grad_bias / count) @ tile - normalised * ((grad_weight / count) @ tile))
        grad_x = grad_rows.to(x.dtype).view(B, H, W, C).permute(0, 3, 1, 2)
        return grad_x, grad_weight.to(weight.dtype), grad_bias.to(weight.dtype), None


def batch_norm_rows(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, running_mean: torch.Tensor,
                    running_var: torch.Tensor, momentum: float, eps: float) -> torch.Tensor:
    """Training-mode batch normalisation of a channels_last ``(B, C, H, W)`` tensor, computed on its
    memory seen as ``(B * H, W * C)`` rows; returns ``(B, C, H, W)`` channels_last, in ``x``'s dtype.

    The same function as ``F.batch_norm(x, running_mean, running_var, weight, bias, True, momentum,
    eps)``, including the in-place update of the ``(C,)`` running statistics (``running_var`` with the
    unbiased variance), computed in at least float32. Why: inductor vectorises channels_last loops
    over the channels, so at 4 or 8 channels three quarters or half of each AVX-512 vector is idle,
    in the forward and in the backward pass. On rows, every loop runs contiguously over ``W * C``
    values. The backward is written out (:class:`_BatchNormRows`): traced through autograd instead,
    it kept float32 copies of the rows for the backward, and the whole step did not get faster.
    Measured on a Zen 5, cpu preset, bf16, compiled, interleaved in one process: the networks alone
    140.9 -> 121.9 ms forward + backward, the whole step 229.1 -> 217.8 ms (medians of 80 pairs).
    """
    if not x.is_contiguous(memory_format=torch.channels_last):
        raise ValueError(f"batch_norm_rows needs a channels_last tensor, got strides {x.stride()}")
    out, mean, var = _BatchNormRows.apply(x, weight, bias, eps)
    count = x.shape[0] * x.shape[2] * x.shape[3]
    with torch.no_grad():
        running_mean.mul_(1 - momentum).add_(mean.to(running_mean.dtype), alpha=momentum)
        running_var.mul_(1 - momentum).add_((var * (count / max(count - 1, 1))).to(running_var.dtype), alpha=momentum)
    return out


class BatchNorm2d(nn.BatchNorm2d):
    """``nn.BatchNorm2d`` (same parameters, buffers and state-dict keys) that trains faster when
    compiled on the CPU with few channels: :func:`batch_norm_rows` for channels_last inputs of fewer
    than ``ROW_BATCH_NORM_CHANNELS`` channels in training mode under ``torch.compile``. Eager,
    evaluation (where inductor folds BatchNorm into the convolution) and every other case run
    ``nn.BatchNorm2d`` itself."""

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        if (self.training and torch.compiler.is_compiling() and input.device.type == "cpu" and input.dim() == 4
                and input.shape[1] < ROW_BATCH_NORM_CHANNELS and self.affine and self.track_running_stats
                and self.momentum is not None and input.is_contiguous(memory_format=torch.channels_last)):
            self.num_batches_tracked.add_(1)
            return batch_norm_rows(input, self.weight, self.bias, self.running_mean, self.running_var,
                                   self.momentum, self.eps)
        return super().forward(input)


def conv(
    in_ch: int, out_ch: int, kernel: int, stride: int, act: type[nn.Module], norm: str = "none", padding: str = "zeros"
) -> nn.Sequential:
    """Convolution with 'same'-style padding, optional batch norm, then an activation.

    ``norm="batch"`` adds BatchNorm2d (the convolution then has no bias). It is not in the paper;
    from scratch, without pretrained weights, it makes the networks use image structure far sooner.
    ``padding="replicate"`` pads with the edge values instead of zeros (TensorFlow's 'SAME',
    which the paper used, pads zeros). A zero border is a fake frame around every feature map;
    the cpu-preset depth network trained with it predicted a ~4%-wide band along the left and
    right image edges 1.2-1.5x too far (Abs Rel 0.56-0.80 there, 0.07-0.16 inside).
    """
    if norm not in ("none", "batch"):
        raise ValueError(f"norm must be 'none' or 'batch', got {norm!r}")
    batch = norm == "batch"
    layers = [Conv2d(in_ch, out_ch, kernel, stride, padding=kernel // 2, bias=not batch, padding_mode=check_padding(padding))]
    if batch:
        layers.append(BatchNorm2d(out_ch))
    return nn.Sequential(*layers, act(inplace=True))


def normalize_images(x: torch.Tensor) -> torch.Tensor:
    """Map images in ``[0, 1]`` to roughly zero mean, unit variance."""
    return (x - IMAGE_MEAN) / IMAGE_STD


def check_input(x: torch.Tensor, channels: int, size: tuple[int, int], name: str) -> None:
    """Raise a clear error unless ``x`` is ``(B, channels, H, W)`` with ``(W, H) == size``."""
    W, H = size
    if x.ndim != 4 or x.shape[1] != channels or tuple(x.shape[-2:]) != (H, W):
        raise ValueError(
            f"{name} expects (B, {channels}, {H}, {W}) images (the size it was built for, W x H = {W}x{H}), "
            f"got {tuple(x.shape)}"
        )
