"""The CUDA paths: the networks, the refinement and an AMP training step on a GPU against the CPU.

Skipped where there is no CUDA device; ``make gpu-check`` (benchmarks/gpu_check.py) runs them with
``pytest -k cuda``, so every test here has "cuda" in its name.
"""

from __future__ import annotations

import pytest
import torch
from conftest import tiny_config

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _tiny_models():
    from undeepvo.models.factory import build_models

    torch.manual_seed(0)
    return [m.eval() for m in build_models(tiny_config())]


def _frames(n: int = 2, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, 32, 64, generator=generator), torch.rand(n, 3, 32, 64, generator=generator)


def test_cuda_networks_match_the_cpu_in_fp32():
    depth_net, pose_net = _tiny_models()
    k, k1 = _frames()
    with torch.inference_mode():
        pose_cpu, depth_cpu = pose_net(k, k1), depth_net(k)[0]
        pose_gpu = pose_net.cuda()(k.cuda(), k1.cuda()).cpu()
        depth_gpu = depth_net.cuda()(k.cuda())[0].cpu()
    # TF32 convolutions would be ~1e-3 apart; PyTorch keeps cuDNN convolutions in TF32 by default.
    torch.testing.assert_close(pose_gpu, pose_cpu, atol=2e-3, rtol=2e-3)
    torch.testing.assert_close(depth_gpu, depth_cpu, atol=2e-2, rtol=2e-3)


def test_cuda_refined_engine_matches_the_cpu():
    from undeepvo.geometry.camera import Camera
    from undeepvo.inference.engine import InferenceEngine
    from undeepvo.inference.refine import RefinedEngine

    depth_net, pose_net = _tiny_models()
    camera = Camera(37.0, 37.0, 31.5, 15.5, 64, 32)
    k, k1 = _frames(3, seed=1)
    frames = torch.cat([k, k1[-1:]])
    cpu = RefinedEngine(InferenceEngine(depth_net, pose_net, camera, "cpu")).relative_poses(frames[:-1], frames[1:], camera)
    depth_net, pose_net = _tiny_models()
    gpu = RefinedEngine(InferenceEngine(depth_net, pose_net, camera, "cuda")).relative_poses(frames[:-1], frames[1:], camera)
    assert gpu.shape == (3, 4, 4)
    torch.testing.assert_close(torch.from_numpy(gpu), torch.from_numpy(cpu), atol=5e-3, rtol=1e-3)


def test_cuda_fp16_training_step_applies_finite_updates():
    from undeepvo.bench.training import random_training_batch
    from undeepvo.losses.undeepvo import UnDeepVOLoss
    from undeepvo.models.undeepvo import UnDeepVO
    from undeepvo.training.distributed import DistInfo
    from undeepvo.training.step import TrainStep, adam

    config = tiny_config()
    torch.manual_seed(0)
    model = UnDeepVO(config).cuda().train()
    optimizer = adam(model.parameters(), config["train"])
    scaler = torch.amp.GradScaler("cuda")
    dist = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cuda"))
    step = TrainStep(model, model, UnDeepVOLoss(config["loss"]), optimizer, scaler, precision="fp16", dist=dist,
                     grad_clip=10.0)
    batch = {k: v.cuda() for k, v in random_training_batch(config).items()}
    before = [p.detach().clone() for p in model.parameters()]
    applied = [step(batch)[0] for _ in range(4)]
    # GradScaler may skip the first steps while it finds its scale; later ones must apply.
    assert applied[-1]
    assert any(not torch.equal(b, p.detach()) for b, p in zip(before, model.parameters()))
    assert all(torch.isfinite(p).all() for p in model.parameters())
