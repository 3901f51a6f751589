"""The UnDeepVO depth estimator: Monodepth's VGG encoder-decoder, predicting depth directly.

Encoder: 7 blocks of two convolutions (stride 1 then stride 2), 32-64-128-256-512-512-512
channels, kernels 7-5-3-3-3-3-3. Decoder: 7 up-convolutions (nearest x2 + 3x3 conv),
512-512-256-128-64-32-16 channels, each followed by a 3x3 convolution over the skip connection
(and, at the four finest levels, the upsampled coarser depth, as in Monodepth).

Output: depth in metres at 4 scales (1, 1/2, 1/4, 1/8 of the input). The paper insists on
depth, not disparity. We bound it in log space,

    depth = min_depth * (max_depth / min_depth) ** sigmoid(x),

so it lies in ``(min_depth, max_depth)`` (default 0.5 m to 100 m), and a unit change of ``x``
changes depth by a constant *factor*. A linear ``min + sigmoid * (max - min)`` head gives near
objects (the ones that dominate disparity and photometric gradients) a tiny slice of the output
range and very small gradients; the log form keeps relative precision equal at every range.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from undeepvo.config import DEFAULT_CONFIG, DEFAULT_SIZE
from undeepvo.models.layers import Conv2d, check_input, conv, normalize_images, scaled_channels, upsample

_MODEL = DEFAULT_CONFIG["model"]

ENCODER_CHANNELS = (32, 64, 128, 256, 512, 512, 512)
ENCODER_KERNELS = (7, 5, 3, 3, 3, 3, 3)
DECODER_CHANNELS = (512, 512, 256, 128, 64, 32, 16)
NUM_SCALES = 4


class DepthNet(nn.Module):
    """Single-image metric depth.

    Args:
        size: input ``(W, H)`` in pixels.
        width: channel multiplier.
        min_depth, max_depth: output bounds in metres.
        norm: "none" (the paper) or "batch" (BatchNorm after every convolution but the heads).
        padding: "zeros" (the paper) or "replicate", for every convolution including the heads.

    Shapes:
        forward(image ``(B, 3, H, W)`` in [0, 1]) -> list of 4 depth maps, finest first:
        ``(B, 1, H, W)``, ``(B, 1, H/2, W/2)``, ``(B, 1, H/4, W/4)``, ``(B, 1, H/8, W/8)``
        (sizes rounded up for odd dimensions). In eval mode, :meth:`predict` returns only the finest.
    """

    # Defaults are the config's (DEFAULT_CONFIG["model"]): a network built directly is the documented one.
    def __init__(self, size=DEFAULT_SIZE, width: float = _MODEL["width"], min_depth: float = _MODEL["min_depth"],
                 max_depth: float = _MODEL["max_depth"], norm: str = _MODEL["norm"], padding: str = _MODEL["padding"]):
        super().__init__()
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.size = (int(size[0]), int(size[1]))
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        act = nn.ELU
        enc, in_ch, skip_ch = [], 3, []
        for ch, k in zip(ENCODER_CHANNELS, ENCODER_KERNELS):
            out_ch = scaled_channels(ch, width)
            enc.append(nn.Sequential(conv(in_ch, out_ch, k, 1, act, norm, padding), conv(out_ch, out_ch, k, 2, act, norm, padding)))
            skip_ch.append(out_ch)
            in_ch = out_ch
        self.encoder = nn.ModuleList(enc)
        # Decoder level i upsamples to the resolution of encoder block (6 - i)'s input.
        self.upconvs, self.iconvs, self.heads = nn.ModuleList(), nn.ModuleList(), nn.ModuleDict()
        skips = [skip_ch[i] for i in range(5, -1, -1)] + [0]  # image-resolution level has no skip
        for level, ch in enumerate(DECODER_CHANNELS):
            out_ch = scaled_channels(ch, width)
            self.upconvs.append(conv(in_ch, out_ch, 3, 1, act, norm, padding))
            scale = len(DECODER_CHANNELS) - 1 - level  # 6 .. 0: output is 1/2**scale of the input
            extra = 1 if 0 <= scale < NUM_SCALES - 1 else 0  # upsampled coarser depth
            self.iconvs.append(conv(out_ch + skips[level] + extra, out_ch, 3, 1, act, norm, padding))
            if scale < NUM_SCALES:
                self.heads[str(scale)] = Conv2d(out_ch, 1, 3, 1, 1, padding_mode=padding)
            in_ch = out_ch
        self._log_min = math.log(self.min_depth)
        self._log_range = math.log(self.max_depth) - math.log(self.min_depth)

    def to_depth(self, logits: torch.Tensor) -> torch.Tensor:
        """Map raw outputs to metres in ``(min_depth, max_depth)``."""
        return torch.exp(self._log_min + self._log_range * torch.sigmoid(logits.float()))

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        check_input(image, 3, self.size, "DepthNet")
        x = normalize_images(image)
        skips = []
        for block in self.encoder:
            skips.append(x)
            x = block(x)
        # skips[j] is the input of encoder block j, at 1/2**j resolution.
        depths: dict[int, torch.Tensor] = {}
        previous_logits = None
        for level, (upconv, iconv) in enumerate(zip(self.upconvs, self.iconvs)):
            scale = len(self.upconvs) - 1 - level
            target = skips[scale]
            x = upconv(upsample(x, target.shape[-2:], "nearest"))
            parts = [x] if scale == 0 else [x, target]
            if previous_logits is not None:
                parts.append(upsample(previous_logits, target.shape[-2:], "bilinear"))
            x = iconv(torch.cat(parts, 1))
            if str(scale) in self.heads:
                previous_logits = self.heads[str(scale)](x)
                depths[scale] = self.to_depth(previous_logits)
        return [depths[s] for s in range(NUM_SCALES)]

    @torch.no_grad()
    def predict(self, image: torch.Tensor) -> torch.Tensor:
        """Finest-scale depth ``(B, 1, H, W)`` in metres."""
        return self.forward(image)[0]
