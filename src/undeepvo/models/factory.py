"""Build both networks from a resolved config (see :mod:`undeepvo.config`)."""

from __future__ import annotations

from undeepvo.models.depth_net import DepthNet
from undeepvo.models.pose_net import PoseNet


def build_models(config: dict) -> tuple[DepthNet, PoseNet]:
    """``(depth_net, pose_net)`` for ``config["data"]["size"]`` and ``config["model"]``."""
    size = tuple(config["data"]["size"])
    m = config["model"]
    norm, padding = m["norm"], m["padding"]  # stored configs are completed first (config.complete_config)
    depth_net = DepthNet(size, width=m["width"], min_depth=m["min_depth"], max_depth=m["max_depth"], norm=norm, padding=padding)
    pose_width = m["width"] if m.get("pose_width") is None else m["pose_width"]
    pose_net = PoseNet(
        size, width=pose_width, translation_scale=m["translation_scale"], rotation_scale=m["rotation_scale"],
        norm=norm, padding=padding, mirror_equivariant=m["pose_mirror_equivariant"],
        head_activation=m["pose_head_activation"],
    )
    return depth_net, pose_net
