"""The complete UnDeepVO loss: every term a pure function, combined by :class:`UnDeepVOLoss`."""

from undeepvo.losses.photometric import masked_mean, photometric_error, ssim
from undeepvo.losses.terms import (
    disparity_consistency_loss,
    edge_aware_smoothness,
    geometric_registration_loss,
    pose_consistency_loss,
    spatial_photometric_loss,
    temporal_losses,
)
from undeepvo.losses.undeepvo import UnDeepVOLoss, undeepvo_loss

__all__ = [
    "ssim",
    "photometric_error",
    "masked_mean",
    "spatial_photometric_loss",
    "disparity_consistency_loss",
    "pose_consistency_loss",
    "temporal_losses",
    "geometric_registration_loss",
    "edge_aware_smoothness",
    "UnDeepVOLoss",
    "undeepvo_loss",
]
