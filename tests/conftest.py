"""Shared fixtures: tiny configs and checkpoints, and the real KITTI data beside the checkout."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
KITTI = SHARED_DATA / "kitti"
REAL = SHARED_DATA / "real"


def require(path: Path) -> Path:
    """Skip the test with a clear reason when shared data is absent."""
    if not path.exists():
        pytest.skip(f"shared KITTI data not found at {path} (expected ../shared/data beside the checkout)")
    return path


@pytest.fixture(autouse=True)
def _few_threads():
    # Two cores are shared by everything on the CI machine; small tensors run best on one thread.
    previous = torch.get_num_threads()
    torch.set_num_threads(min(previous, 2))
    yield
    torch.set_num_threads(previous)


def tiny_config(size=(64, 32), width=0.125) -> dict:
    from undeepvo.config import resolve_config

    return resolve_config("cpu", overrides=[f"data.size=[{size[0]}, {size[1]}]", f"model.width={width}"])


@pytest.fixture
def tiny_checkpoint(tmp_path) -> Path:
    """An inference checkpoint of randomly initialised tiny networks at 64x32."""
    from undeepvo.geometry.camera import Camera
    from undeepvo.models import build_models
    from undeepvo.models.checkpoint import save_model_checkpoint

    torch.manual_seed(0)
    config = tiny_config()
    depth_net, pose_net = build_models(config)
    camera = Camera(fx=37.0, fy=37.0, cx=31.5, cy=15.5, width=64, height=32)
    return save_model_checkpoint(tmp_path / "tiny.pt", config, depth_net, pose_net, camera)


def make_tiny_kitti(root: Path, sequences=("00", "01"), frames: int = 10, size=(64, 32), seed: int = 0) -> Path:
    """A small KITTI-layout dataset of random textures (for mechanics, not accuracy).

    The right image is the left one shifted by 4 px and each frame moves the texture by 2 px, so
    the images are consistent with some depth and motion; GT poses move 1 m forward per frame.
    """
    import numpy as np

    from undeepvo.data.kitti import write_calib, write_depth_png, write_image, write_poses, write_times

    rng = np.random.default_rng(seed)
    W, H = size
    fx = 0.58 * W
    K = np.array([[fx, 0, (W - 1) / 2], [0, fx, (H - 1) / 2], [0, 0, 1.0]])
    for seq in sequences:
        d = root / "sequences" / seq
        for sub in ("image_2", "image_3", "depth_2"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        P2 = np.hstack([K, np.zeros((3, 1))])
        P3 = P2.copy()
        P3[0, 3] = -fx * 0.54
        write_calib(d / "calib.txt", {"P0": P2, "P1": P3, "P2": P2, "P3": P3})
        texture = (rng.random((H, W + 2 * frames + 8, 3)) * 255).astype(np.uint8)
        poses = np.tile(np.eye(4), (frames, 1, 1))
        for i in range(frames):
            write_image(d / "image_2" / f"{i:06d}.png", texture[:, 2 * i + 4 : 2 * i + 4 + W])
            write_image(d / "image_3" / f"{i:06d}.png", texture[:, 2 * i + 8 : 2 * i + 8 + W])
            write_depth_png(d / "depth_2" / f"{i:06d}.png", np.full((H, W), 10.0))
            poses[i, 2, 3] = float(i)
        write_poses(root / "poses" / f"{seq}.txt", poses)
        write_times(d / "times.txt", np.arange(frames) * 0.1)
    return root


@pytest.fixture(scope="session")
def tiny_kitti(tmp_path_factory) -> Path:
    return make_tiny_kitti(tmp_path_factory.mktemp("tiny_kitti"))
