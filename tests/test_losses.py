"""Every loss term on the synthetic world's exact ground truth: at (or next to) its minimum at the
GT depth and pose, and larger when depth or pose is perturbed."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from undeepvo.geometry.camera import Camera
from undeepvo.geometry.pose import euler_to_matrix, matrix_to_pose_vec
from undeepvo.losses.terms import (
    disparity_consistency_loss,
    edge_aware_smoothness,
    geometric_registration_loss,
    pose_consistency_loss,
    spatial_photometric_loss,
    stereo_disparities,
    temporal_losses,
)
from undeepvo.losses.photometric import masked_photometric_loss
from undeepvo.losses.undeepvo import UnDeepVOLoss
from undeepvo.config import DEFAULT_CONFIG

SKY_DEPTH_M = 1000.0  # the sky is at infinity; any far value works for warping
SCALES = (0.8, 0.9, 1.0, 1.1, 1.25)


@pytest.fixture(scope="module")
def scene():
    """Four views (left/right at k and k+1) with exact depth, and the left camera's T_k_k1."""
    from undeepvo.synth.render import render_views, stereo_poses
    from undeepvo.synth.world import build_world

    world, route = build_world(seed=3, sequence="00", frames=30)
    W, H = 208, 64
    camera = Camera(0.58 * W, 0.58 * W, (W - 1) / 2, (H - 1) / 2, W, H)
    k = 12
    T_world = np.concatenate([stereo_poses(route.T_world_cam0[k], 0.06, 0.54), stereo_poses(route.T_world_cam0[k + 1], 0.06, 0.54)])
    rgb, depth = render_views(world, T_world, camera)  # views: left_k, right_k, left_k1, right_k1
    depth = torch.where(torch.isfinite(depth), depth, torch.full_like(depth, SKY_DEPTH_M))
    img = rgb.permute(0, 3, 1, 2).float()
    d = depth[:, None].float()
    T_k_k1 = torch.as_tensor(np.linalg.inv(T_world[0]) @ T_world[2], dtype=torch.float32)[None]
    assert 0.4 < float(T_k_k1[0, :3, 3].norm()) < 1.6  # a real motion between the frames
    return {
        "left_k": img[0:1], "right_k": img[1:2], "left_k1": img[2:3], "right_k1": img[3:4],
        "d_left_k": d[0:1], "d_right_k": d[1:2], "d_left_k1": d[2:3], "d_right_k1": d[3:4],
        "T_k_k1": T_k_k1, "T_right_k_k1": torch.as_tensor(np.linalg.inv(T_world[1]) @ T_world[3], dtype=torch.float32)[None],
        "K": camera.K_tensor()[None], "baseline": torch.tensor([0.54]),
    }


def argmin_scale(values: dict) -> float:
    return min(values, key=values.get)


def assert_minimum_at_gt(values: dict, name: str) -> None:
    assert argmin_scale(values) == 1.0, f"{name}: minimum at depth x{argmin_scale(values)}: {values}"
    assert values[0.8] > values[1.0] * 1.05 and values[1.25] > values[1.0] * 1.05, f"{name}: not clearly minimal: {values}"


def test_spatial_photometric_is_minimal_at_gt_depth(scene):
    values = {}
    for s in SCALES:
        dl, dr = stereo_disparities(scene["d_left_k"] * s, scene["d_right_k"] * s, scene["K"], scene["baseline"])
        values[s] = float(spatial_photometric_loss(scene["left_k"], scene["right_k"], dl, dr)[0])
    assert_minimum_at_gt(values, "spatial photometric")


def test_photometric_loss_ignores_what_was_sampled_outside_the_view():
    """Values synthesised at invalid pixels reach neither the loss nor its gradient, not even
    through the 3x3 SSIM windows of their valid neighbours (with zeros there, the border strip
    that leaves the other view was pulled towards depths that bring it into view)."""
    torch.manual_seed(0)
    target = torch.rand(1, 3, 8, 12)
    synthesized = (target + 0.05 * torch.randn_like(target)).clamp(0, 1)
    valid = torch.ones(1, 1, 8, 12, dtype=torch.bool)
    valid[..., :3] = False  # the left strip that maps outside the other view
    other = synthesized.clone()
    other[..., :3] = 0.0  # what bilinear sampling with zero padding returns there
    a = masked_photometric_loss(synthesized, target, valid)
    b = masked_photometric_loss(other, target, valid)
    assert float(a) == float(b) and float(a) > 0
    x = synthesized.clone().requires_grad_(True)
    masked_photometric_loss(x, target, valid).backward()
    assert (x.grad[..., :3] == 0).all() and (x.grad[..., 3:] != 0).any()


def test_stereo_loss_at_gt_does_not_pull_the_out_of_view_strip(scene):
    """On exact GT the gradient of the stereo loss w.r.t. log depth vanishes on the left image's
    out-of-view strip and at its boundary column (before the strict mask, that column alone
    pulled the strip towards far depths)."""
    log_depth = scene["d_left_k"].log().clone().requires_grad_(True)
    dl, dr = stereo_disparities(log_depth.exp(), scene["d_right_k"], scene["K"], scene["baseline"])
    spatial_photometric_loss(scene["left_k"], scene["right_k"], dl, dr)[0].backward()
    u = torch.arange(dl.shape[-1], dtype=dl.dtype).view(1, 1, 1, -1)
    out_of_view = (u - dl) < 0
    boundary = (u - dl >= 0) & (u - dl < 1)
    grad = log_depth.grad
    assert out_of_view.any() and boundary.any()
    assert (grad[out_of_view] == 0).all()
    # At the boundary column, no more than the interior's typical pull per pixel.
    interior = ~out_of_view & ~boundary
    assert float(grad[boundary].abs().mean()) < 3 * float(grad[interior].abs().mean())


def test_disparity_consistency_is_minimal_when_both_views_agree(scene):
    values = {}
    for s in SCALES:  # perturb the left depth only: the two disparity maps stop agreeing
        dl, dr = stereo_disparities(scene["d_left_k"] * s, scene["d_right_k"], scene["K"], scene["baseline"])
        values[s] = float(disparity_consistency_loss(dl, dr))
    assert_minimum_at_gt(values, "disparity consistency")


def test_pose_consistency_zero_for_equal_and_grows_with_difference(scene):
    left = matrix_to_pose_vec(scene["T_k_k1"])
    right = matrix_to_pose_vec(scene["T_right_k_k1"])
    # The right camera's motion equals the left's up to the baseline lever arm under rotation.
    assert float(pose_consistency_loss(left, left)) == 0.0
    true_gap = float(pose_consistency_loss(left, right))
    bumped = right + torch.tensor([[0.1, 0, 0, 0, 0.01, 0]])
    assert float(pose_consistency_loss(left, bumped)) > true_gap + 0.1


def _temporal(scene, depth_scale=1.0, T=None):
    photo, geo, _, _ = temporal_losses(
        scene["left_k"], scene["left_k1"], scene["d_left_k"] * depth_scale, scene["d_left_k1"] * depth_scale,
        scene["T_k_k1"] if T is None else T, scene["K"],
    )
    return float(photo), float(geo)


def test_temporal_photometric_and_registration_minimal_at_gt_depth(scene):
    photo = {s: _temporal(scene, depth_scale=s)[0] for s in SCALES}
    geo = {s: _temporal(scene, depth_scale=s)[1] for s in SCALES}
    assert_minimum_at_gt(photo, "temporal photometric")
    assert_minimum_at_gt(geo, "3D geometric registration")
    alone = float(geometric_registration_loss(scene["d_left_k"], scene["d_left_k1"], scene["T_k_k1"], scene["K"]))
    assert alone == pytest.approx(geo[1.0], rel=1e-5)


@pytest.mark.parametrize("kind", ["translation", "yaw"])
def test_temporal_terms_grow_when_the_pose_is_perturbed(scene, kind):
    def perturbed(amount):
        T = scene["T_k_k1"].clone()
        if kind == "translation":
            T[0, :3, 3] *= 1 + amount
        else:
            T[0, :3, :3] = euler_to_matrix(torch.tensor([[0.0, math.radians(2.0) * amount, 0.0]]))[0] @ T[0, :3, :3]
        return _temporal(scene, T=T)

    gt_photo, gt_geo = _temporal(scene)
    for amount in (-0.25, 0.25):
        photo, geo = perturbed(amount)
        assert photo > gt_photo * 1.05, (kind, amount, photo, gt_photo)
        assert geo > gt_geo * 1.05, (kind, amount, geo, gt_geo)


def test_registration_compares_transformed_points_not_just_depths(scene):
    # A pure rotation about the optical axis keeps every depth but moves the points: a loss that
    # only compared sampled depths would not see it; the paper's 3D registration must.
    T = scene["T_k_k1"].clone()
    T[0, :3, :3] = euler_to_matrix(torch.tensor([[0.0, 0.0, math.radians(3.0)]]))[0] @ T[0, :3, :3]
    assert _temporal(scene, T=T)[1] > _temporal(scene)[1] * 1.2


def test_smoothness_grows_with_depth_noise(scene):
    torch.manual_seed(0)
    d = scene["d_left_k"].clamp(max=80)
    noisy = d * (1 + 0.1 * torch.randn_like(d))
    assert float(edge_aware_smoothness(noisy, scene["left_k"])) > float(edge_aware_smoothness(d, scene["left_k"])) * 1.5
    # Scale-free: multiplying depth by a constant does not change it.
    assert float(edge_aware_smoothness(d * 3, scene["left_k"])) == pytest.approx(float(edge_aware_smoothness(d, scene["left_k"])), rel=1e-5)


def test_full_loss_minimal_at_gt(scene):
    loss = UnDeepVOLoss({**DEFAULT_CONFIG["loss"], "num_scales": 1})
    images = {k: scene[k] for k in ("left_k", "left_k1", "right_k", "right_k1")}
    poses = {"left": matrix_to_pose_vec(scene["T_k_k1"]), "right": matrix_to_pose_vec(scene["T_right_k_k1"])}
    totals = {}
    for s in SCALES:
        depths = {k: [scene[f"d_{k}"] * s] for k in images}
        totals[s] = float(loss(images, depths, poses, scene["K"], scene["baseline"])[0])
    assert_minimum_at_gt(totals, "total loss")


@pytest.mark.parametrize("trains_depth", [True, False])
def test_temporal_terms_train_depth_only_when_asked(scene, trains_depth):
    # Only the temporal terms weigh: their gradient reaches depth only with temporal_trains_depth,
    # and the pose either way. The loss value itself does not change.
    weights = {**DEFAULT_CONFIG["loss"], "num_scales": 1, "spatial_photometric": 0.0, "disparity_consistency": 0.0,
               "pose_consistency": 0.0, "smoothness": 0.0, "temporal_trains_depth": trains_depth}
    images = {k: scene[k] for k in ("left_k", "left_k1", "right_k", "right_k1")}
    depths = {k: [(scene[f"d_{k}"] * 1.1).requires_grad_()] for k in images}
    pose = matrix_to_pose_vec(scene["T_k_k1"]) + 0.01
    poses = {"left": pose.clone().requires_grad_(), "right": matrix_to_pose_vec(scene["T_right_k_k1"]).requires_grad_()}
    total = UnDeepVOLoss(weights)(images, depths, poses, scene["K"], scene["baseline"])[0]
    total.backward()
    depth_grad = sum(float(depths[k][0].grad.abs().sum()) if depths[k][0].grad is not None else 0.0 for k in images)
    assert (depth_grad > 0) == trains_depth
    assert float(poses["left"].grad.abs().sum()) > 0 and float(poses["right"].grad.abs().sum()) > 0
    reference = UnDeepVOLoss({**weights, "temporal_trains_depth": True})(images, depths, poses, scene["K"], scene["baseline"])[0]
    assert float(total) == pytest.approx(float(reference), rel=1e-6)


def test_loss_is_finite_and_differentiable_with_masks_out_of_view(scene):
    # Depth so small that most pixels project outside the other view: masked, still finite.
    d = torch.full_like(scene["d_left_k"], 0.6).requires_grad_()
    dl, dr = stereo_disparities(d, d, scene["K"], scene["baseline"])
    loss = spatial_photometric_loss(scene["left_k"], scene["right_k"], dl, dr)[0]
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(d.grad).all()


def test_registration_known_value_in_metres_and_relative():
    # Identity motion; frame k sees a fronto-parallel plane at 10 m, frame k+1 claims 11 m.
    K = torch.tensor([[[20.0, 0, 7.5], [0, 20.0, 3.5], [0, 0, 1]]])
    d_k, d_k1 = torch.full((1, 1, 8, 16), 10.0), torch.full((1, 1, 8, 16), 11.0)
    T = torch.eye(4)[None]
    from undeepvo.geometry.warp import backproject

    p = backproject(d_k, K)
    # Per pixel, |P_k - P_k1| = (|x| + |y|) / 10 + 1 in both directions (same pixel, scaled ray).
    expected_m = float(((p[:, 0].abs() + p[:, 1].abs()) / 10 + 1).mean()) * 2
    got_m = float(geometric_registration_loss(d_k, d_k1, T, K, relative=False))
    assert got_m == pytest.approx(expected_m, rel=1e-5)
    got_rel = float(geometric_registration_loss(d_k, d_k1, T, K, relative=True))
    assert got_rel == pytest.approx(expected_m / 10.5, rel=1e-5)


def test_ssim_known_values_and_kornia_agreement():
    torch.manual_seed(0)
    from undeepvo.losses.photometric import ssim

    x = torch.rand(2, 3, 12, 17)
    assert torch.allclose(ssim(x, x), torch.ones_like(x), atol=1e-5)
    y = torch.rand(2, 3, 12, 17)
    # Reference: the five local means with avg_pool2d (Monodepth's formulation).
    xp, yp = (torch.nn.functional.pad(t, (1, 1, 1, 1), mode="reflect") for t in (x, y))
    pool = lambda t: torch.nn.functional.avg_pool2d(t, 3, 1)  # noqa: E731
    mx, my = pool(xp), pool(yp)
    sx, sy, sxy = pool(xp * xp) - mx**2, pool(yp * yp) - my**2, pool(xp * yp) - mx * my
    ref = (2 * mx * my + 1e-4) * (2 * sxy + 9e-4) / ((mx**2 + my**2 + 1e-4) * (sx + sy + 9e-4))
    torch.testing.assert_close(ssim(x, y), ref, atol=1e-4, rtol=0)


@pytest.mark.parametrize("compiling", [False, True])
def test_box_mean_both_forms_equal_avg_pool_with_gradients(monkeypatch, compiling):
    """The 3x3 box mean of SSIM has an eager form (a depthwise convolution) and a form for
    torch.compile (9 shifted views, fused by inductor); both must be avg_pool2d, values and gradients."""
    from undeepvo.losses.photometric import box_mean_3x3

    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: compiling)
    x = torch.rand(2, 5, 7, 9, dtype=torch.float64, requires_grad=True)
    out = box_mean_3x3(x)
    ref = torch.nn.functional.avg_pool2d(x, 3, 1)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    g = torch.randn_like(ref)
    torch.testing.assert_close(torch.autograd.grad(out, x, g)[0], torch.autograd.grad(ref, x, g)[0], rtol=0, atol=1e-12)


def test_ssim_hand_written_gradient_equals_autograd(monkeypatch):
    """Under torch.compile, SSIM's gradient for the synthesised view is hand-written
    (_SSIMOfFirst); it must be autograd's, values and gradients, and pass gradcheck."""
    from undeepvo.losses.photometric import _SSIMOfFirst, ssim

    generator = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 6, 9, dtype=torch.float64, generator=generator, requires_grad=True)
    y = torch.rand(2, 3, 6, 9, dtype=torch.float64, generator=generator)
    g = torch.randn(2, 3, 6, 9, dtype=torch.float64, generator=generator)
    ref = ssim(x, y)
    ref_grad = torch.autograd.grad(ref, x, g)[0]
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    out = ssim(x, y)
    assert out.grad_fn is not None and "SSIMOfFirst" in type(out.grad_fn).__name__
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.autograd.grad(out, x, g)[0], ref_grad, rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(lambda t: _SSIMOfFirst.apply(t, y, 0.01**2, 0.03**2), (x,))
    # A target that needs a gradient too keeps autograd's path, which gives both.
    y.requires_grad_(True)
    both = ssim(x, y)
    assert "SSIMOfFirst" not in type(both.grad_fn).__name__
    gx, gy = torch.autograd.grad(both, (x, y), g)
    torch.testing.assert_close(gx, ref_grad, rtol=0, atol=1e-12)
    assert gy.abs().sum() > 0


@pytest.mark.parametrize("space", ["depth", "disparity"])
def test_smoothness_is_scale_free_in_either_space(scene, space):
    d = scene["d_left_k"].clamp(max=80)
    base = float(edge_aware_smoothness(d, scene["left_k"], space))
    assert float(edge_aware_smoothness(d * 3, scene["left_k"], space)) == pytest.approx(base, rel=1e-5)
    noisy = d * (1 + 0.1 * torch.randn(d.shape, generator=torch.Generator().manual_seed(0)))
    assert float(edge_aware_smoothness(noisy, scene["left_k"], space)) > base * 1.5


def test_disparity_smoothness_barely_pulls_on_far_depth():
    # A ground plane seen from 1.65 m: depth grows from 5 m at the bottom row to 60 m near the
    # horizon. First-order L1 smoothness of a monotone column only sees its two ends, so compare
    # the gradient at the far end with the one at the near end. In depth space the far end is
    # pulled (towards the camera) about half as hard as the near end; in disparity space about
    # (5/60)**2 as hard, so the photometric loss alone decides far depth.
    rows = torch.linspace(1 / 5.0, 1 / 60.0, 12, dtype=torch.float64)  # disparity is linear in the row
    depth = (1 / rows).flip(0).view(1, 1, 12, 1).repeat(1, 1, 1, 4).requires_grad_(True)
    image = torch.full((1, 3, 12, 4), 0.5, dtype=torch.float64)
    ratios = {}
    for space in ("depth", "disparity"):
        (grad,) = torch.autograd.grad(edge_aware_smoothness(depth, image, space), depth)
        far, near = grad[0, 0, 0].abs().mean(), grad[0, 0, -1].abs().mean()
        ratios[space] = float(far / near)
        if space == "depth":
            assert float(grad[0, 0, 0].mean()) > 0  # descent shortens the far end
    assert ratios["depth"] > 0.3  # 0.54
    assert ratios["disparity"] < 0.05  # 0.009


def test_smoothness_space_is_checked(scene):
    with pytest.raises(ValueError, match="disparity"):
        edge_aware_smoothness(scene["d_left_k"], scene["left_k"], "inverse")
