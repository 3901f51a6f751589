"""Turn direction end to end: the mirror-equivariant pose network, pose chaining, and learning.

The failure these guard against: a trajectory that turns right at every corner. It can come from
the network (a sign-blind local minimum of the photometric loss), from a sign error in chaining
relative poses, or from a mirror augmentation that mirrors images but not poses.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from undeepvo.evaluation.turns import headings_deg
from undeepvo.geometry.camera import Camera
from undeepvo.geometry.pose import euler_to_matrix, pose_vec_to_matrix
from undeepvo.inference.engine import InferenceEngine
from undeepvo.inference.odometry import Odometry
from undeepvo.models.pose_net import MIRROR_SIGNS, PoseNet

from conftest import tiny_config


@pytest.mark.parametrize("train_mode", [False, True])
def test_mirror_equivariant_pose_net_mirrors_its_output_exactly(train_mode):
    torch.manual_seed(0)
    net = PoseNet((64, 32), width=0.25, norm="batch", padding="replicate", mirror_equivariant=True).train(train_mode)
    with torch.no_grad():  # non-zero outputs, so that the check is not 0 == -0
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    a, b = torch.rand(3, 3, 32, 64), torch.rand(3, 3, 32, 64)
    with torch.no_grad():
        out = net(a, b)
        mirrored = net(a.flip(-1), b.flip(-1))
    assert out.abs().min() > 1e-6
    torch.testing.assert_close(mirrored, out * torch.tensor(MIRROR_SIGNS), atol=1e-6, rtol=1e-5)


def test_plain_pose_net_is_not_equivariant():
    torch.manual_seed(0)
    net = PoseNet((64, 32), width=0.25, mirror_equivariant=False).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
        a, b = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
        gap = (net(a.flip(-1), b.flip(-1)) - net(a, b) * torch.tensor(MIRROR_SIGNS)).abs().max()
    assert gap > 1e-3  # so the test above checks something the plain network does not do


def test_mirror_signs_are_the_conjugation_by_the_mirror():
    """``S p`` is the pose vector of ``M T M`` with ``M = diag(-1, 1, 1)``."""
    p = torch.tensor([[0.3, -0.1, 1.2, 0.02, -0.05, 0.01]], dtype=torch.float64)
    M = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    expected = M @ pose_vec_to_matrix(p)[0] @ M
    torch.testing.assert_close(pose_vec_to_matrix(p * torch.tensor(MIRROR_SIGNS, dtype=torch.float64))[0], expected)


class _ConstantPose(nn.Module):
    """A stand-in pose network: the same ``T_k_k1`` for every pair."""

    def __init__(self, pose, size):
        super().__init__()
        self.register_buffer("pose", torch.tensor(pose, dtype=torch.float32))
        self.size = size

    def forward(self, frame_k, frame_k1):
        return self.pose.expand(frame_k.shape[0], 6)


class _FlatDepth(nn.Module):
    def __init__(self, size):
        super().__init__()
        self.size = size

    def forward(self, image):
        return [torch.full((image.shape[0], 1, image.shape[2], image.shape[3]), 10.0)]


def test_a_constant_left_turn_draws_a_left_circle():
    size, steps, yaw = (64, 32), 36, math.radians(-10.0)  # ry < 0: the camera turns left
    camera = Camera(37.0, 37.0, 31.5, 15.5, 64, 32)
    engine = InferenceEngine(_FlatDepth(size), _ConstantPose([0.0, 0.0, 1.0, 0.0, yaw, 0.0], size), camera)
    vo = Odometry(engine, camera)
    image = np.zeros((32, 64, 3), np.uint8)
    poses = np.stack([vo.step(image, with_depth=False)[0] for _ in range(steps + 1)])
    heading = headings_deg(poses)
    assert np.allclose(np.diff(heading), -10.0, atol=1e-4)  # heading decreases: left (headings_deg: + = right)
    x = poses[:, 0, 3]
    assert np.all(x[2 : steps // 2 + 1] < 0)  # the first half of the circle lies to the left (-x)
    assert np.allclose(poses[-1, :3, 3], 0.0, atol=1e-4)  # 36 x 10 deg: back at the start
    # The positions are a regular 36-gon of 1 m sides: vertices 0 and 1 at z = 0 and z = 1 on
    # a circle whose centre lies to their left.
    radius = 0.5 / math.sin(math.radians(5.0))
    centre = np.array([-math.sqrt(radius**2 - 0.25), 0.5])
    assert np.allclose(np.hypot(poses[:, 0, 3] - centre[0], poses[:, 2, 3] - centre[1]), radius, atol=1e-3)


def test_left_turn_euler_convention():
    """A negative rotation about +y (down) turns the forward axis towards -x (left)."""
    R = euler_to_matrix(torch.tensor([0.0, -0.2, 0.0], dtype=torch.float64))
    forward = R[:, 2]
    assert forward[0] < 0 and forward[2] > 0


def test_a_short_training_run_lowers_the_loss(tiny_kitti, tmp_path):
    from undeepvo.training.trainer import Trainer

    config = tiny_config()
    config["data"]["root"] = str(tiny_kitti)
    config["data"]["augment"] = False
    # fp32, not the preset's "auto" (bf16 where the CPU has it), so the arithmetic and the margin do
    # not depend on the host. 60 steps passed on Zen 4 hosts (bf16), but on an AVX2 Zen 3 they gave
    # x0.88 (fp32) and x0.83 (emulated bf16); 100 steps in fp32 give x0.57 there, but x0.85 on an
    # AVX-512 Zen 5 (x0.81 with exposure compensation). A run that does not learn stays at x1.00.
    config["train"].update({"compile": False, "val_every": 0, "checkpoint_every": 1000, "log_every": 1000,
                            "image_every": 0, "batch_size": 4, "precision": "fp32"})
    config["data"]["val_sequences"] = []
    trainer = Trainer(config, tmp_path / "run", progress=False)
    batch = trainer._to_device(next(iter(trainer.loader)))

    def loss_on_batch():
        trainer.model.eval()  # fixed BatchNorm statistics, so only the weights change the value
        with torch.no_grad():
            value = float(trainer.compute_loss(batch)[0])
        trainer.model.train()
        return value

    before = loss_on_batch()
    trainer.run(steps=100)
    after = loss_on_batch()
    assert after < 0.9 * before, (before, after)


def _turning_pairs(yaws_deg, size=(64, 32), depth_m=6.0, forward_m=0.5, seed=0):
    """Exact pairs ``(I_k, I_k1)`` of a textured wall at ``depth_m``: ``I_k1`` is smooth noise and
    ``I_k`` is synthesised from it with the true ``T_k1_k`` (forward motion plus a yaw), so the
    photometric loss is exactly zero at the true pose. Returns images, depth, K and the GT yaws."""
    from undeepvo.geometry.pose import invert_se3
    from undeepvo.geometry.warp import warp_with_pose

    W, H = size
    generator = torch.Generator().manual_seed(seed)
    n = len(yaws_deg)
    coarse = torch.rand(n, 3, H // 4, W // 4, generator=generator)
    image_k1 = torch.nn.functional.interpolate(coarse, size=(H, W), mode="bicubic", align_corners=False).clamp(0, 1)
    K = torch.tensor([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]]).expand(n, 3, 3)
    depth = torch.full((n, 1, H, W), depth_m)
    vec = torch.zeros(n, 6)
    vec[:, 2] = forward_m
    vec[:, 4] = torch.deg2rad(torch.tensor(yaws_deg, dtype=torch.float32))
    T_k1_k = invert_se3(pose_vec_to_matrix(vec))
    image_k, valid = warp_with_pose(image_k1, depth, T_k1_k, K)
    return image_k, image_k1, depth, K, valid, torch.tensor(yaws_deg)


def test_the_pose_network_learns_left_and_right_turns_from_the_photometric_loss():
    """Overfit the shipped pose network on two left and two right turns, with the temporal
    photometric loss and exact depth: it must learn both signs, not one sign for all."""
    from undeepvo.geometry.pose import invert_se3
    from undeepvo.geometry.warp import warp_with_pose
    from undeepvo.losses.photometric import masked_photometric_loss

    image_k, image_k1, depth, K, gt_valid, yaws = _turning_pairs([-3.0, -2.0, 2.5, 3.0])
    torch.manual_seed(0)
    config = tiny_config()
    net = PoseNet((64, 32), width=0.5, translation_scale=config["model"]["translation_scale"],
                  rotation_scale=config["model"]["rotation_scale"], norm="batch", padding="replicate",
                  mirror_equivariant=True).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3, betas=(0.9, 0.99))
    for _ in range(150):
        pose = net(image_k, image_k1)
        warped, valid = warp_with_pose(image_k1, depth, invert_se3(pose_vec_to_matrix(pose)), K)
        loss = masked_photometric_loss(warped, image_k, valid & gt_valid)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    net.eval()
    with torch.no_grad():
        yaw = torch.rad2deg(net(image_k, image_k1)[:, 4])
    assert torch.equal(torch.sign(yaw), torch.sign(yaws)), f"predicted yaws {yaw.tolist()} for {yaws.tolist()}"
    assert (yaw - yaws).abs().max() < 1.0, f"predicted yaws {yaw.tolist()} for {yaws.tolist()}"
