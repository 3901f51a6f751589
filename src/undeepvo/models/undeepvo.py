"""Both networks in one module, so one DDP wrapper and one optimizer cover them."""

from __future__ import annotations

import torch
import torch.nn as nn

from undeepvo.models.factory import build_models

IMAGE_KEYS = ("left_k", "left_k1", "right_k", "right_k1")


class UnDeepVO(nn.Module):
    """Depth for all four images of a stereo pair of frames, and the pose of each sequence.

    forward(batch) with ``batch[key]`` ``(B, 3, H, W)`` for ``key`` in :data:`IMAGE_KEYS` returns
    ``(depths, poses)``: ``depths[key]`` a list of 4 scales ``(B, 1, H_s, W_s)`` and
    ``poses["left" | "right"]`` ``(B, 6)`` = ``T_k_k1`` of that camera.
    """

    def __init__(self, config: dict):
        super().__init__()
        self.depth_net, self.pose_net = build_models(config)

    def forward(self, batch: dict):
        B = batch["left_k"].shape[0]
        images = torch.cat([batch[k] for k in IMAGE_KEYS], 0)  # one depth pass for all four views
        pyramid = self.depth_net(images)
        depths = {key: [d[i * B : (i + 1) * B] for d in pyramid] for i, key in enumerate(IMAGE_KEYS)}
        pose = self.pose_net(
            torch.cat([batch["left_k"], batch["right_k"]], 0), torch.cat([batch["left_k1"], batch["right_k1"]], 0)
        )
        return depths, {"left": pose[:B], "right": pose[B:]}
