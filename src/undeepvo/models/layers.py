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
        layers.append(nn.BatchNorm2d(out_ch))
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
