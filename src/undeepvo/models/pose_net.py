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

from undeepvo.config import DEFAULT_CONFIG, DEFAULT_SIZE
from undeepvo.models.layers import check_input, conv, normalize_images, scaled_channels

_MODEL = DEFAULT_CONFIG["model"]

POSE_CHANNELS = (16, 32, 64, 128, 256, 256, 512)
POSE_KERNELS = (7, 5, 3, 3, 3, 3, 3)
FC_WIDTH = 512
# How a pose vector (tx, ty, tz, rx, ry, rz) changes when the scene is mirrored left-right
# (x -> -x): T -> M T M with M = diag(-1, 1, 1). Translation x flips; of R = Rz Ry Rx, the
# rotations about y (yaw) and z (roll) flip and the one about x (pitch) stays.
MIRROR_SIGNS = (-1.0, 1.0, 1.0, 1.0, -1.0, -1.0)
# The fully connected layers' activation (``model.pose_head_activation``). With ReLU, most of their
# units never fire on held-out pairs after an hour of training (77-90 % in the cpu preset), so
# each head regresses pose through a few dozen units; ELU passes a gradient below zero too (README).
HEAD_ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU}


class PoseNet(nn.Module):
    """Predicts ``T_k_k1`` (the pose of frame ``k+1`` in frame ``k``) as a 6-vector.

    Args:
        size: input ``(W, H)`` in pixels.
        width: channel multiplier for the convolutions and the fully connected layers.
        translation_scale, rotation_scale: output scaling. Raw outputs start near zero, so these
            set the initial step size in metres and radians; they keep the two heads well conditioned.
        norm: "none" (the paper) or "batch" (BatchNorm after each convolution).
        padding: "zeros" (the paper) or "replicate" (see :func:`undeepvo.models.layers.conv`).
        mirror_equivariant: average the prediction for a pair with the mirrored prediction for the
            mirrored pair, ``p = (f(a, b) + S f(flip a, flip b)) / 2`` with ``S`` =
            :data:`MIRROR_SIGNS`, so that mirroring the input mirrors the output exactly. A network
            that cannot yet tell a left turn from a right one then predicts no turn, instead of one
            sign for every turn (a local minimum of the photometric loss: see the README). Costs a
            second pass of the encoder on the flipped pair.
        head_activation: "relu" (the paper) or "elu", in the fully connected layers (see :data:`HEAD_ACTIVATIONS`).

    Shapes:
        forward(frame_k ``(B, 3, H, W)``, frame_k1 ``(B, 3, H, W)``) -> ``(B, 6)`` as
        ``(tx, ty, tz, rx, ry, rz)`` in metres and radians.
    """

    # Defaults are the config's (DEFAULT_CONFIG["model"]): a network built directly is the documented one.
    def __init__(self, size=DEFAULT_SIZE, width: float = _MODEL["width"], translation_scale: float = _MODEL["translation_scale"],
                 rotation_scale: float = _MODEL["rotation_scale"], norm: str = _MODEL["norm"], padding: str = _MODEL["padding"],
                 mirror_equivariant: bool = _MODEL["pose_mirror_equivariant"],
                 head_activation: str = _MODEL["pose_head_activation"]):
        super().__init__()
        self.size = (int(size[0]), int(size[1]))
        self.mirror_equivariant = bool(mirror_equivariant)
        self.register_buffer("mirror_signs", torch.tensor(MIRROR_SIGNS), persistent=False)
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
        if head_activation not in HEAD_ACTIVATIONS:
            raise ValueError(f"head_activation must be one of {sorted(HEAD_ACTIVATIONS)}, got {head_activation!r}")
        act = HEAD_ACTIVATIONS[head_activation]
        self.translation_head = self._head(fc_in, fc, act)
        self.rotation_head = self._head(fc_in, fc, act)

    @staticmethod
    def _head(fc_in: int, fc: int, act: type[nn.Module]) -> nn.Sequential:
        head = nn.Sequential(nn.Linear(fc_in, fc), act(inplace=True), nn.Linear(fc, fc), act(inplace=True), nn.Linear(fc, 3))
        # Start from (almost) no motion, a good prior at 10 Hz.
        nn.init.normal_(head[-1].weight, std=1e-3)
        nn.init.zeros_(head[-1].bias)
        return head

    def forward(self, frame_k: torch.Tensor, frame_k1: torch.Tensor) -> torch.Tensor:
        check_input(frame_k, 3, self.size, "PoseNet")
        check_input(frame_k1, 3, self.size, "PoseNet")
        x = normalize_images(torch.cat([frame_k, frame_k1], 1))
        if not self.mirror_equivariant:
            return self._pose(x)
        B = x.shape[0]
        both = self._pose(torch.cat([x, x.flip(-1)], 0))  # one batched pass for both
        return 0.5 * (both[:B] + both[B:] * self.mirror_signs)

    def _pose(self, x: torch.Tensor) -> torch.Tensor:
        """Raw pose vectors ``(B, 6)`` float32 from normalised stacked pairs ``(B, 6, H, W)``."""
        features = self.encoder(x).flatten(1)
        t = self.translation_head(features) * self.translation_scale
        r = self.rotation_head(features) * self.rotation_scale
        return torch.cat([t, r], 1).float()
