"""The UnDeepVO loss terms (Li et al., ICRA 2018, Sec. III), each a pure function at one scale.

Notation: ``I`` images ``(B, 3, H, W)`` in [0, 1]; ``D`` depth ``(B, 1, H, W)`` in metres;
``K`` ``(B, 3, 3)`` intrinsics at this scale; ``baseline`` ``(B,)`` metres; ``T_k_k1``
``(B, 4, 4)`` the pose of frame k+1 in frame k (see :mod:`undeepvo`). Every function returns a
scalar loss and, where useful for logging, the synthesised images.

Batching: ``groups > 1`` says the batch holds ``groups`` independent batches stacked along dim 0
(the full loss stacks the pairs that share one computation, so each op runs once, on a bigger
tensor). The result is then the sum of what each group alone would give.

Masks: a synthesised pixel counts only when its source position falls inside the other image
(and, for the temporal terms, in front of the other camera). Pixels that leave the view are the
ones no depth or pose could explain. Optional pixel masks ``(B, 1, H, W)`` of each camera (1 where
the camera sees the scene; 0 on rectification borders and on the car's own bonnet, see
:mod:`undeepvo.data.masks`) also drop a pixel whose target or source position is masked.

Exposure: with ``exposure=True`` each synthesised view is first scaled by the per-channel gain
that matches its mean to the target's (:func:`~undeepvo.losses.photometric.exposure_gain`), so a
brightness difference between the two cameras, or between two frames, is not read as depth or motion.
"""

from __future__ import annotations

import torch

from undeepvo.geometry.pose import invert_se3
from undeepvo.geometry.warp import (
    backproject,
    depth_to_disparity,
    full_precision,
    project,
    sample_image,
    transform_points,
    warp_stereo,
)
from undeepvo.losses.photometric import masked_mean, masked_photometric_loss

# ---------------------------------------------------------------------------------------------
# Spatial (stereo) terms
# ---------------------------------------------------------------------------------------------


def stereo_disparities(depth_left, depth_right, K, baseline):
    """Disparity maps ``D_p = B f / D`` of both views, ``(B, 1, H, W)`` pixels each."""
    fx = K[:, 0, 0]
    return depth_to_disparity(depth_left, fx, baseline), depth_to_disparity(depth_right, fx, baseline)


# A pixel counts when its (bilinearly sampled, or area-downsampled) mask value is at least this:
# only pixels with no masked neighbour in their footprint.
MASK_WHOLE = 0.999


def _with_mask(image, mask):
    """``image`` with ``mask`` as one more channel, so one sampling warps both (None: ``image``)."""
    return image if mask is None else torch.cat([image, mask.to(image.dtype)], 1)


def _split_mask(sampled, valid, channels: int, target_mask):
    """Undo :func:`_with_mask` after sampling: ``(image, valid)``, where ``valid`` also needs the
    sampled source mask and the target's own mask to be whole (1) at the pixel."""
    if target_mask is None:
        return sampled, valid
    whole = (sampled[:, channels:] > MASK_WHOLE) & (target_mask > MASK_WHOLE)
    return sampled[:, :channels], valid & whole



def spatial_photometric_loss(left, right, disp_left, disp_right, ssim_weight: float = 0.85, groups: int = 1,
                             exposure: bool = False, mask_left=None, mask_right=None):
    """Left-right photometric consistency in both directions.

    The left view is synthesised from the right one with the left disparity, and vice versa.

    Args:
        left, right: ``(B, 3, H, W)`` a rectified stereo pair.
        disp_left, disp_right: ``(B, 1, H, W)`` disparities in pixels.
        exposure: compensate a brightness difference between the cameras (module docstring).
        mask_left, mask_right: optional ``(B, 1, H, W)`` pixel masks of the cameras (both or neither).

    Returns:
        ``(loss, left_from_right, right_from_left)``.
    """
    if (mask_left is None) != (mask_right is None):
        raise ValueError("give both camera masks or neither")
    C = left.shape[1]
    left_from_right, valid_l = warp_stereo(_with_mask(right, mask_right), disp_left, target_is_left=True)
    right_from_left, valid_r = warp_stereo(_with_mask(left, mask_left), disp_right, target_is_left=False)
    left_from_right, valid_l = _split_mask(left_from_right, valid_l, C, mask_left)
    right_from_left, valid_r = _split_mask(right_from_left, valid_r, C, mask_right)
    loss = masked_photometric_loss(left_from_right, left, valid_l, ssim_weight, groups, exposure) + masked_photometric_loss(
        right_from_left, right, valid_r, ssim_weight, groups, exposure
    )
    return loss, left_from_right, right_from_left


def disparity_consistency_loss(disp_left: torch.Tensor, disp_right: torch.Tensor, groups: int = 1) -> torch.Tensor:
    """The paper's disparity consistency: each disparity map against the other one synthesised.

    ``D_dis`` of one view is the other view's disparity map warped with this view's disparity.
    Compared by L1 and expressed as a fraction of the image width, so the weight does not depend
    on resolution or scale.

    Args:
        disp_left, disp_right: ``(B, 1, H, W)`` disparities in pixels.
    """
    width = disp_left.shape[-1]
    right_in_left, valid_l = warp_stereo(disp_right, disp_left, target_is_left=True)
    left_in_right, valid_r = warp_stereo(disp_left, disp_right, target_is_left=False)
    return (
        masked_mean((right_in_left - disp_left).abs(), valid_l, groups)
        + masked_mean((left_in_right - disp_right).abs(), valid_r, groups)
    ) / width


def pose_consistency_loss(pose_left: torch.Tensor, pose_right: torch.Tensor, lambda_p: float = 1.0, lambda_o: float = 1.0):
    """``L_pos = lambda_p |x_l - x_r| + lambda_o |phi_l - phi_r|`` (mean over the batch).

    Args:
        pose_left, pose_right: ``(B, 6)`` pose vectors ``(t, euler)`` predicted from the left and
            from the right image sequence.
    """
    if pose_left.shape != pose_right.shape or pose_left.shape[-1] != 6:
        raise ValueError(f"pose vectors must both be (B, 6), got {tuple(pose_left.shape)}, {tuple(pose_right.shape)}")
    dt = (pose_left[:, :3] - pose_right[:, :3]).abs().sum(1)
    dr = (pose_left[:, 3:] - pose_right[:, 3:]).abs().sum(1)
    return (lambda_p * dt + lambda_o * dr).mean()


# ---------------------------------------------------------------------------------------------
# Temporal terms
# ---------------------------------------------------------------------------------------------


@full_precision
def _reproject(depth_target, T_source_target, K):
    """Lift target pixels, move them into the source frame and project them.

    Returns:
        ``(points_in_source (B,3,H,W), pix (B,2,H,W), in_front (B,1,H,W))``.
    """
    points_source = transform_points(T_source_target, backproject(depth_target, K))
    pix, in_front = project(points_source, K)
    return points_source, pix, in_front


def _temporal_one_way(image_target, depth_target, image_source, depth_source, T_source_target, K, ssim_weight, relative, groups,
                      exposure=False, mask_target=None, mask_source=None):
    """Photometric and 3D registration error of one direction (target <- source).

    One bilinear sampling fetches the source image, the source's own 3D points and its mask.
    """
    points_target_in_source, pix, in_front = _reproject(depth_target, T_source_target, K)
    source_points = backproject(depth_source, K)
    sampled, inside = sample_image(_with_mask(torch.cat([image_source.float(), source_points], 1), mask_source), pix)
    sampled, valid = _split_mask(sampled, inside & in_front, 6, mask_target)
    synthesized, sampled_points = sampled[:, :3], sampled[:, 3:]
    photo = masked_photometric_loss(synthesized, image_target.float(), valid, ssim_weight, groups, exposure)
    # The paper's L_geo: the target's points transformed into the source frame against the
    # source's own points at the corresponding pixel (L1 over x, y, z).
    residual = (points_target_in_source - sampled_points).abs().sum(1, keepdim=True)
    if relative:
        # Divided by the mean z of the two points: see temporal_losses for why.
        residual = residual / (0.5 * (points_target_in_source[:, 2:3] + sampled_points[:, 2:3])).clamp(min=1e-3)
    geo = masked_mean(residual, valid, groups)
    return photo, geo, synthesized


def temporal_losses(image_k, image_k1, depth_k, depth_k1, T_k_k1, K, ssim_weight: float = 0.85, relative_registration: bool = True,
                    groups: int = 1, exposure: bool = False, mask=None):
    """Temporal photometric and 3D geometric registration losses, both directions.

    ``I'_k`` is synthesised from ``I_{k+1}`` with ``D_k`` and the transform taking frame-k points
    into frame k+1 (``T_k1_k``), ``I'_{k+1}`` from ``I_k`` with ``D_{k+1}`` and ``T_k_k1``.

    The registration residual ``|T P_k - P_{k+1}|_1`` is in metres in the paper. In metres it is
    dominated by far points and by depth edges (where bilinear sampling mixes a near and a far
    depth), and since every residual grows with depth it prefers a scene that is *too near*: on
    the synthetic world's exact GT it is lowest at depth x0.8-0.9, not x1.0. With
    ``relative_registration`` (the default) each residual is divided by the mean z of the two
    points, which keeps the paper's 3D comparison (points moved by T, all three coordinates) but
    weighs every pixel by relative error; on GT it is then minimal at x1.0.

    Args:
        image_k, image_k1: ``(B, 3, H, W)``.
        depth_k, depth_k1: ``(B, 1, H, W)``.
        T_k_k1: ``(B, 4, 4)``.
        K: ``(B, 3, 3)``.
        groups: see the module docstring.
        exposure: compensate a brightness change between the frames (module docstring).
        mask: optional ``(B, 1, H, W)`` pixel mask of the camera (the same at ``k`` and ``k+1``).

    Returns:
        ``(photometric, geometric, synthesized_k, synthesized_k1)``: each loss the sum over both
        directions (and groups) of its masked mean.
    """
    T_k_k1 = T_k_k1.float()
    # Both directions in one pass: targets (k, k+1) from sources (k+1, k), stacked as two more groups.
    N = image_k.shape[0]
    masks = None if mask is None else torch.cat([mask, mask])
    photo, geo, synthesized = _temporal_one_way(
        torch.cat([image_k, image_k1]), torch.cat([depth_k, depth_k1]), torch.cat([image_k1, image_k]),
        torch.cat([depth_k1, depth_k]), torch.cat([invert_se3(T_k_k1), T_k_k1]), torch.cat([K, K]), ssim_weight,
        relative_registration, 2 * groups, exposure, masks, masks,
    )
    return photo, geo, synthesized[:N], synthesized[N:]


def geometric_registration_loss(depth_k, depth_k1, T_k_k1, K, relative: bool = True) -> torch.Tensor:
    """The 3D geometric registration loss alone (both directions), for tests and analysis.

    Args as :func:`temporal_losses`; returns a scalar (metres when ``relative`` is False).
    """
    zeros_k = torch.zeros(depth_k.shape[0], 3, *depth_k.shape[-2:], dtype=torch.float32, device=depth_k.device)
    zeros_k1 = torch.zeros(depth_k1.shape[0], 3, *depth_k1.shape[-2:], dtype=torch.float32, device=depth_k1.device)
    _, geo, _, _ = temporal_losses(zeros_k, zeros_k1, depth_k, depth_k1, T_k_k1, K, 0.0, relative)
    return geo


# ---------------------------------------------------------------------------------------------
# Regulariser
# ---------------------------------------------------------------------------------------------


def edge_aware_smoothness(depth: torch.Tensor, image: torch.Tensor, space: str = "depth", groups: int = 1) -> torch.Tensor:
    """Edge-aware first-order smoothness of depth (the paper's L_smo).

    The map is divided by its per-image mean first, so the term does not favour shrinking (or
    growing) the scene, which would otherwise lower every gradient.

    Args:
        depth: ``(B, 1, H, W)`` metres.
        image: ``(B, 3, H, W)``.
        space: ``"depth"`` smooths mean-normalised depth; ``"disparity"`` smooths mean-normalised
            inverse depth (Monodepth2's choice). In depth, a far surface beside a near one pays in
            proportion to its depth difference, so the term pulls far depth towards near depth
            where the photometric loss is weakest (a pixel of disparity spans tens of metres);
            in disparity the far surfaces cost almost nothing.
        groups: see the module docstring (every group has the same size, so the sum of their
            means is ``groups`` times the mean over all).
    """
    if space == "disparity":
        depth = 1.0 / depth.clamp(min=1e-6)
    elif space != "depth":
        raise ValueError(f"smoothness space must be 'depth' or 'disparity', got {space!r}")
    d = depth / depth.mean(dim=(2, 3), keepdim=True).clamp(min=1e-6)
    dx = (d[..., :, 1:] - d[..., :, :-1]).abs()
    dy = (d[..., 1:, :] - d[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return ((dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()) * groups
