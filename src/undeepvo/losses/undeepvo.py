"""The complete UnDeepVO objective over all scales, weighted by the config's ``loss`` section."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from undeepvo.geometry.camera import scale_intrinsics
from undeepvo.geometry.pose import pose_vec_to_matrix
from undeepvo.losses.terms import (
    disparity_consistency_loss,
    edge_aware_smoothness,
    pose_consistency_loss,
    spatial_photometric_loss,
    stereo_disparities,
    temporal_losses,
)
from undeepvo.utils.precision import fp32_region

TERMS = (
    "spatial_photometric",
    "disparity_consistency",
    "pose_consistency",
    "temporal_photometric",
    "geometric_registration",
    "smoothness",
)


def _resize(image: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    if image.shape[-2:] == like.shape[-2:]:
        return image
    return F.interpolate(image, size=like.shape[-2:], mode="area")


def _upsample(depth: torch.Tensor, size) -> torch.Tensor:
    if depth.shape[-2:] == tuple(size):
        return depth
    return F.interpolate(depth, size=size, mode="bilinear", align_corners=False)


def _stack(tensors: dict, *names: str) -> torch.Tensor:
    """``tensors[name]`` for each name, stacked along the batch (one group each)."""
    return torch.cat([tensors[name] for name in names])


def undeepvo_loss(images: dict, depths: dict, poses: dict, K: torch.Tensor, baseline: torch.Tensor, weights: dict,
                  masks: dict | None = None):
    """Total loss and its terms.

    Args:
        images: ``{"left_k", "left_k1", "right_k", "right_k1"}`` -> ``(B, 3, H, W)`` in [0, 1].
        depths: the same keys -> list over scales of ``(B, 1, H_s, W_s)`` depth, finest first.
        poses: ``{"left", "right"}`` -> ``(B, 6)`` pose vectors ``T_k_k1`` from each sequence.
        K: ``(B, 3, 3)`` intrinsics at the input resolution; baseline: ``(B,)`` metres.
        weights: the config's ``loss`` section.
        masks: optional ``{"left", "right"}`` -> ``(B, 1, H, W)`` pixel mask of each camera (1 where
            it sees the scene), applied to every image term (see :mod:`undeepvo.losses.terms`).

    Returns:
        ``(total, terms, visuals)``: scalar loss, dict of detached per-term values (weighted sums
        over scales, before the term weight) and finest-scale synthesised images for logging.
    """
    num_scales = int(weights["num_scales"])
    full_resolution = bool(weights["full_resolution"])
    smoothness_space = weights["smoothness_space"]
    # Without temporal_trains_depth the temporal terms train the pose network only: depth is then
    # learnt from the stereo terms alone, as a constant during the temporal warps.
    temporal_trains_depth = bool(weights.get("temporal_trains_depth", True))
    exposure = bool(weights.get("exposure_compensation", False))
    H, W = images["left_k"].shape[-2:]
    sums = {name: images["left_k"].new_zeros(()) for name in TERMS}
    sides = ("left", "right") if weights.get("temporal_both_sides", True) else ("left",)
    T = {side: pose_vec_to_matrix(poses[side].float()) for side in sides}
    visuals = {}
    for s in range(num_scales):
        if full_resolution:
            # The paper's last stage (and Monodepth2's): every scale's depth is upsampled to the
            # input size and compared there, so coarse scales no longer see blurred images.
            K_s = K.float()
            img = {name: im.float() for name, im in images.items()}
            d = {name: _upsample(pyramid[s].float(), (H, W)) for name, pyramid in depths.items()}
            m = masks
        else:
            like = depths["left_k"][s]
            h, w = like.shape[-2:]
            K_s = scale_intrinsics(K.float(), w / W, h / H)
            img = {name: _resize(im.float(), like) for name, im in images.items()}
            d = {name: pyramid[s].float() for name, pyramid in depths.items()}
            m = None if masks is None else {side: _resize(mask.float(), like) for side, mask in masks.items()}
        # Each image's camera mask, stacked like the images (None: every pixel counts).
        mask_of = (lambda *names: None) if m is None else (lambda *names: torch.cat([m[n.split("_")[0]] for n in names]))
        # The pairs that share a computation are stacked along the batch (groups of B), so each op
        # runs once per scale on a bigger tensor: a quarter of the ops for eager, and a graph a
        # quarter the size for torch.compile. Each group keeps its own masked mean (losses/terms.py).
        # Stereo: the pairs at k and at k+1.
        disp_l, disp_r = stereo_disparities(_stack(d, "left_k", "left_k1"), _stack(d, "right_k", "right_k1"),
                                            K_s.repeat(2, 1, 1), baseline.float().repeat(2))
        photo, l_from_r, _ = spatial_photometric_loss(_stack(img, "left_k", "left_k1"), _stack(img, "right_k", "right_k1"),
                                                      disp_l, disp_r, weights["ssim_weight"], groups=2, exposure=exposure,
                                                      mask_left=mask_of("left_k", "left_k1"),
                                                      mask_right=mask_of("right_k", "right_k1"))
        sums["spatial_photometric"] = sums["spatial_photometric"] + photo
        sums["disparity_consistency"] = sums["disparity_consistency"] + disparity_consistency_loss(disp_l, disp_r, groups=2)
        # Temporal: the left and the right sequence (each both directions, see temporal_losses).
        d_t = d if temporal_trains_depth else {name: v.detach() for name, v in d.items()}
        photo, geo, synth_k, _ = temporal_losses(
            _stack(img, *(f"{side}_k" for side in sides)), _stack(img, *(f"{side}_k1" for side in sides)),
            _stack(d_t, *(f"{side}_k" for side in sides)), _stack(d_t, *(f"{side}_k1" for side in sides)),
            torch.cat([T[side] for side in sides]), K_s.repeat(len(sides), 1, 1), weights["ssim_weight"],
            weights.get("relative_registration", True), groups=len(sides), exposure=exposure,
            mask=mask_of(*(f"{side}_k" for side in sides)),
        )
        sums["temporal_photometric"] = sums["temporal_photometric"] + photo
        sums["geometric_registration"] = sums["geometric_registration"] + geo
        if s == 0:
            B = images["left_k"].shape[0]
            visuals["left_from_right"] = l_from_r[:B].detach()
            visuals["left_k_from_k1"] = synth_k[:B].detach()
        # Smoothness always at each scale's own resolution (as Monodepth2 does): an upsampled
        # depth map is smooth by construction.
        native = {name: pyramid[s].float() for name, pyramid in depths.items()}
        native_img = {name: _resize(im.float(), native[name]) for name, im in images.items()} if full_resolution else img
        smooth = edge_aware_smoothness(_stack(native, *native), _stack(native_img, *native), smoothness_space, groups=len(native)) / 2**s
        sums["smoothness"] = sums["smoothness"] + smooth
    sums = {k: v / num_scales for k, v in sums.items()}
    sums["pose_consistency"] = pose_consistency_loss(
        poses["left"].float(), poses["right"].float(), weights["pose_lambda_p"], weights["pose_lambda_o"]
    )
    total = sum(weights[name] * sums[name] for name in TERMS)
    return total, {k: v.detach() for k, v in sums.items()}, visuals


class UnDeepVOLoss(nn.Module):
    """Thin module wrapper around :func:`undeepvo_loss` holding the term weights."""

    def __init__(self, weights: dict):
        super().__init__()
        missing = [k for k in TERMS + ("ssim_weight", "num_scales", "pose_lambda_p", "pose_lambda_o", "full_resolution", "smoothness_space") if k not in weights]
        if missing:
            raise ValueError(f"loss weights missing: {missing}")
        self.weights = dict(weights)

    def forward(self, images, depths, poses, K, baseline, masks=None):
        with fp32_region(K.device.type):
            return undeepvo_loss(images, depths, poses, K, baseline, self.weights, masks)
