"""The UnDeepVO pose estimator.

VGG-style (the paper's Fig. 2): two consecutive frames stacked to 6 channels, seven stride-2
convolutions (16-32-64-128-256-256-512, kernels 7-5-3-3-3-3-3, ReLU), then two separate fully
connected branches, 512-512-3 each, for translation and for rotation (Euler angles, see
:mod:`undeepvo.geometry.pose`). The first fully connected layer's input size follows from the
input resolution the network is built for.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from undeepvo.models.layers import check_input, conv, normalize_images, scaled_channels

POSE_CHANNELS = (16, 32, 64, 128, 256, 256, 512)
POSE_KERNELS = (7, 5, 3, 3, 3, 3, 3)
FC_WIDTH = 512


class PoseNet(nn.Module):
    """Predicts ``T_k_k1`` (the pose of frame ``k+1`` in frame ``k``) as a 6-vector.

    Args:
        size: input ``(W, H)`` in pixels.
        width: channel multiplier for the convolutions and the fully connected layers.
        translation_scale, rotation_scale: output scaling. Raw outputs start near zero, so these
            set the initial step size in metres and radians; they keep the two heads well conditioned.
        norm: "none" (the paper) or "batch" (BatchNorm after each convolution).
        padding: "zeros" (the paper) or "replicate" (see :func:`undeepvo.models.layers.conv`).

    Shapes:
        forward(frame_k ``(B, 3, H, W)``, frame_k1 ``(B, 3, H, W)``) -> ``(B, 6)`` as
        ``(tx, ty, tz, rx, ry, rz)`` in metres and radians.
    """

    def __init__(self, size=(416, 128), width: float = 1.0, translation_scale: float = 0.1, rotation_scale: float = 0.01, norm: str = "none", padding: str = "zeros"):
        super().__init__()
        self.size = (int(size[0]), int(size[1]))
        self.translation_scale = float(translation_scale)
        self.rotation_scale = float(rotation_scale)
        layers, in_ch = [], 6
        for ch, k in zip(POSE_CHANNELS, POSE_KERNELS):
            out_ch = scaled_channels(ch, width)
            layers.append(conv(in_ch, out_ch, k, 2, nn.ReLU, norm, padding))
            in_ch = out_ch
        self.encoder = nn.Sequential(*layers)
        # Each stride-2 convolution with padding k//2 maps n -> ceil(n / 2).
        h, w = self.size[1], self.size[0]
        for _ in POSE_CHANNELS:
            h, w = math.ceil(h / 2), math.ceil(w / 2)
        fc_in = in_ch * h * w
        fc = scaled_channels(FC_WIDTH, width)
        self.translation_head = self._head(fc_in, fc)
        self.rotation_head = self._head(fc_in, fc)

    @staticmethod
    def _head(fc_in: int, fc: int) -> nn.Sequential:
        head = nn.Sequential(nn.Linear(fc_in, fc), nn.ReLU(inplace=True), nn.Linear(fc, fc), nn.ReLU(inplace=True), nn.Linear(fc, 3))
        # Start from (almost) no motion, a good prior at 10 Hz.
        nn.init.normal_(head[-1].weight, std=1e-3)
        nn.init.zeros_(head[-1].bias)
        return head

    def forward(self, frame_k: torch.Tensor, frame_k1: torch.Tensor) -> torch.Tensor:
        check_input(frame_k, 3, self.size, "PoseNet")
        check_input(frame_k1, 3, self.size, "PoseNet")
        x = normalize_images(torch.cat([frame_k, frame_k1], 1))
        features = self.encoder(x).flatten(1)
        t = self.translation_head(features) * self.translation_scale
        r = self.rotation_head(features) * self.rotation_scale
        return torch.cat([t, r], 1).float()
