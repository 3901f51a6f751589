"""The two UnDeepVO networks: a VGG-style pose estimator and a depth encoder-decoder."""

from undeepvo.models.depth_net import DepthNet
from undeepvo.models.pose_net import PoseNet
from undeepvo.models.factory import build_models
from undeepvo.models.undeepvo import UnDeepVO

__all__ = ["DepthNet", "PoseNet", "UnDeepVO", "build_models"]
