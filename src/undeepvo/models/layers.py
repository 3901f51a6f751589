"""Small building blocks shared by the networks."""

from __future__ import annotations

import torch
import torch.nn as nn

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
    layers = [nn.Conv2d(in_ch, out_ch, kernel, stride, padding=kernel // 2, bias=not batch, padding_mode=check_padding(padding))]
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
