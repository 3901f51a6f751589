"""The full loss stacks the pairs that share a computation along the batch (``groups``). These
tests hold it to what separate calls, one pair at a time, add up to: a mixed-up pair (the right
camera's pose applied to the left sequence, k and k+1 swapped) changes the value and fails them."""

from __future__ import annotations

import pytest
import torch

from undeepvo.config import DEFAULT_CONFIG
from undeepvo.geometry.camera import scale_intrinsics
from undeepvo.geometry.pose import pose_vec_to_matrix
from undeepvo.losses.photometric import masked_mean
from undeepvo.losses.terms import (
    disparity_consistency_loss,
    edge_aware_smoothness,
    pose_consistency_loss,
    spatial_photometric_loss,
    stereo_disparities,
    temporal_losses,
)
from undeepvo.losses.undeepvo import TERMS, undeepvo_loss

KEYS = ("left_k", "left_k1", "right_k", "right_k1")


def test_masked_mean_of_groups_is_the_sum_of_each_groups_own_mean():
    generator = torch.Generator().manual_seed(0)
    values = torch.rand(6, 2, 5, 7, generator=generator)
    mask = torch.rand(6, 1, 5, 7, generator=generator) > 0.4
    mask[4:] = False  # the third group has no valid pixel: it adds 0, not NaN
    expected = sum(masked_mean(values[i : i + 2], mask[i : i + 2]) for i in (0, 2, 4))
    got = masked_mean(values, mask, groups=3)
    assert torch.allclose(got, expected, rtol=1e-6)
    assert float(masked_mean(values[4:], mask[4:])) == 0.0
    # not the mean over the whole batch, which weighs groups by their valid pixel counts
    assert not torch.allclose(got, 3 * masked_mean(values, mask), rtol=1e-3)
    with pytest.raises(ValueError, match="6 cannot be split into 4 groups"):
        masked_mean(values, mask, groups=4)


def _inputs(B=2, H=24, W=64, scales=2, seed=0):
    generator = torch.Generator().manual_seed(seed)
    images = {key: torch.rand(B, 3, H, W, generator=generator) for key in KEYS}
    depths = {key: [2.0 + 20.0 * torch.rand(B, 1, H // 2**s, W // 2**s, generator=generator) for s in range(scales)] for key in KEYS}
    # Distinct poses with turns of a few degrees, so a pose applied to the wrong sequence or direction shows.
    poses = {side: torch.cat([0.3 * torch.randn(B, 3, generator=generator), 0.05 * torch.randn(B, 3, generator=generator)], 1)
             for side in ("left", "right")}
    K = torch.tensor([[0.6 * W, 0.0, W / 2], [0.0, 0.6 * W, H / 2], [0.0, 0.0, 1.0]]).expand(B, 3, 3).contiguous()
    return images, depths, poses, K, torch.full((B,), 0.54)


def _one_pair_at_a_time(images, depths, poses, K, baseline, weights):
    """The loss as separate calls per pair and direction (groups=1 everywhere)."""
    H, W = images["left_k"].shape[-2:]
    sums = dict.fromkeys(TERMS, 0.0)
    T = {side: pose_vec_to_matrix(poses[side]) for side in ("left", "right")}
    scales = len(depths["left_k"])
    for s in range(scales):
        d = {key: depths[key][s] for key in KEYS}
        h, w = d["left_k"].shape[-2:]
        K_s = scale_intrinsics(K, w / W, h / H)
        img = {key: torch.nn.functional.interpolate(images[key], size=(h, w), mode="area") if s else images[key] for key in KEYS}
        for t in ("k", "k1"):
            dl, dr = stereo_disparities(d[f"left_{t}"], d[f"right_{t}"], K_s, baseline)
            sums["spatial_photometric"] += spatial_photometric_loss(img[f"left_{t}"], img[f"right_{t}"], dl, dr, weights["ssim_weight"],
                                                                    exposure=weights["exposure_compensation"])[0]
            sums["disparity_consistency"] += disparity_consistency_loss(dl, dr)
        for side in ("left", "right"):
            photo, geo, _, _ = temporal_losses(img[f"{side}_k"], img[f"{side}_k1"], d[f"{side}_k"], d[f"{side}_k1"], T[side], K_s,
                                               weights["ssim_weight"], weights["relative_registration"],
                                               exposure=weights["exposure_compensation"])
            sums["temporal_photometric"] += photo
            sums["geometric_registration"] += geo
        sums["smoothness"] += sum(edge_aware_smoothness(d[key], img[key], weights["smoothness_space"]) for key in KEYS) / 2**s
    sums = {k: v / scales for k, v in sums.items()}
    sums["pose_consistency"] = pose_consistency_loss(poses["left"], poses["right"], weights["pose_lambda_p"], weights["pose_lambda_o"])
    return sum(weights[name] * sums[name] for name in TERMS), sums


def test_stacked_loss_equals_one_pair_at_a_time_in_every_term():
    weights = {**DEFAULT_CONFIG["loss"], "num_scales": 2}
    inputs = _inputs()
    total, terms, visuals = undeepvo_loss(*inputs, weights)
    ref_total, ref_terms = _one_pair_at_a_time(*inputs, weights)
    for name in TERMS:
        assert torch.allclose(terms[name], ref_terms[name], rtol=1e-5), name
    assert torch.allclose(total, ref_total, rtol=1e-5)
    assert visuals["left_from_right"].shape == inputs[0]["left_k"].shape


def test_a_pair_mixed_up_in_the_stack_would_show():
    """The reference is sensitive to the pairing the stack must keep: swapping the two sequences'
    poses, or k and k+1 of one side, changes the temporal terms."""
    weights = {**DEFAULT_CONFIG["loss"], "num_scales": 2}
    images, depths, poses, K, baseline = _inputs()
    _, terms = _one_pair_at_a_time(images, depths, poses, K, baseline, weights)
    swapped_poses = {"left": poses["right"], "right": poses["left"]}
    _, swapped = _one_pair_at_a_time(images, depths, swapped_poses, K, baseline, weights)
    assert not torch.allclose(terms["temporal_photometric"], swapped["temporal_photometric"], rtol=1e-3)
    reversed_images = {**images, "left_k": images["left_k1"], "left_k1": images["left_k"]}
    _, rev = _one_pair_at_a_time(reversed_images, depths, poses, K, baseline, weights)
    assert not torch.allclose(terms["temporal_photometric"], rev["temporal_photometric"], rtol=1e-3)


def test_temporal_losses_of_stacked_groups_equal_separate_calls():
    images, depths, poses, K, _ = _inputs(B=1)
    T = {side: pose_vec_to_matrix(poses[side]) for side in ("left", "right")}
    separate = [temporal_losses(images[f"{side}_k"], images[f"{side}_k1"], depths[f"{side}_k"][0], depths[f"{side}_k1"][0], T[side], K)
                for side in ("left", "right")]
    stacked = temporal_losses(torch.cat([images["left_k"], images["right_k"]]), torch.cat([images["left_k1"], images["right_k1"]]),
                              torch.cat([depths["left_k"][0], depths["right_k"][0]]), torch.cat([depths["left_k1"][0], depths["right_k1"][0]]),
                              torch.cat([T["left"], T["right"]]), torch.cat([K, K]), groups=2)
    for i in range(2):  # photometric and registration
        assert torch.allclose(stacked[i], separate[0][i] + separate[1][i], rtol=1e-5)
    assert torch.allclose(stacked[2][:1], separate[0][2])  # synthesised k of the left sequence first
    assert torch.allclose(stacked[3][1:], separate[1][3])
