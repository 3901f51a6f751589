"""Sliding-window photometric back end (undeepvo.inference.window) on exact synthetic depth."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from undeepvo.geometry.camera import Camera
from undeepvo.geometry.pose import matrix_to_pose_vec, pose_vec_to_matrix
from undeepvo.inference.engine import Engine, chain_poses
from undeepvo.inference.odometry import infer_frames
from undeepvo.inference.window import WindowEngine, WindowSettings, is_keyframe

SKY_DEPTH_M = 1000.0
W, H = 256, 80
CAMERA = Camera(0.58 * W, 0.58 * W, (W - 1) / 2, (H - 1) / 2, W, H)
TURN_DEG, STEP_M = 2.5, 0.7


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: the back end's tensors are small, and on shared cores a second thread
    mostly waits (these tests ran 5-10x slower with two)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def s_curve():
    """16 frames of the synthetic world along an S: 0.7 m forward a frame, turning 2.5 deg a frame
    right for 8 frames, then left; exact depth; GT ``T_k_k1`` as pose vectors ``(15, 6)``."""
    from undeepvo.synth.render import render_views
    from undeepvo.synth.world import build_world

    world, route = build_world(seed=0, sequence="00", frames=400)
    n = 16
    steps = torch.zeros(n - 1, 6, dtype=torch.float64)
    steps[:, 2] = STEP_M
    steps[:, 4] = math.radians(TURN_DEG) * torch.tensor([1.0] * (n // 2) + [-1.0] * (n - 1 - n // 2), dtype=torch.float64)
    poses = [route.T_world_cam0[20]]
    for T in pose_vec_to_matrix(steps).numpy():
        poses.append(poses[-1] @ T)
    rgb, depth = render_views(world, np.stack(poses), CAMERA)
    depth = torch.where(torch.isfinite(depth), depth, torch.full_like(depth, SKY_DEPTH_M))
    return {"images": rgb.permute(0, 3, 1, 2).float().contiguous(), "depth": depth[:, None].float(), "gt": steps.float()}


class StubEngine(Engine):
    """Exact depth of the rendered frames and ``shrink`` x the GT pose; finds frames by content."""

    size, train_camera, device, precision = (W, H), CAMERA, torch.device("cpu"), "fp32"

    def __init__(self, sequence, shrink=1.0):
        self.sequence, self.shrink, self.depth_frames = sequence, shrink, 0

    def _index(self, frames):
        images = self.sequence["images"]
        return [next(i for i in range(len(images)) if torch.equal(images[i], f)) for f in frames]

    def depth(self, frames, camera=None):
        self.depth_frames += len(frames)
        return self.sequence["depth"][self._index(frames)]

    def pose_vectors(self, frames_k, frames_k1, camera=None):
        return self.shrink * self.sequence["gt"][self._index(frames_k)]


def _stream(engine, images, batch=1):
    """Relative poses ``(n - 1, 4, 4)`` from feeding ``images`` through infer_frames ``batch`` at a time."""
    out, previous = [], None
    for s in range(0, len(images), batch):
        relative, _ = infer_frames(engine, images[s : s + batch], previous, CAMERA, with_depth=False)
        out.append(relative)
        previous = images[s + batch - 1 : s + batch]
    return np.concatenate(out)


def _trajectory_errors(relative, gt):
    """Largest position error (m) and final heading error (deg) of the chained trajectory."""
    T, T_gt = chain_poses(relative), chain_poses(pose_vec_to_matrix(gt.double()).numpy())
    position = np.linalg.norm(T[:, :3, 3] - T_gt[:, :3, 3], axis=1).max()
    heading = np.degrees(matrix_to_pose_vec(torch.from_numpy(np.linalg.inv(T_gt[-1:]) @ T[-1:]))[0, 4].item())
    return float(position), float(heading)


@pytest.mark.parametrize("shrink", [0.6, 0.0])
def test_window_recovers_the_s_curve(s_curve, shrink):
    """From a network that predicts 60 % of the motion, or none: over 10.4 m the chained position
    stays within 3.2 cm and the heading within 0.1 deg. Measured (both starts): 2.1 cm, 0.054 deg.
    Broken on purpose in a throwaway run: cx off by 0.5 px gave 4.4 / 19.5 cm (start 0.6 / 0),
    the host Jacobian's translation with the wrong sign 9.3 / 16.6 cm and 0.22 / 0.24 deg, the
    target Jacobian's rotation with the wrong sign 1.4 / 10.7 m."""
    engine = WindowEngine(StubEngine(s_curve, shrink))
    position, heading = _trajectory_errors(_stream(engine, s_curve["images"]), s_curve["gt"])
    assert position < 0.032 and abs(heading) < 0.1, (position, heading)


def test_streaming_equals_batches_and_each_depth_is_computed_once(s_curve):
    one, eight = WindowEngine(StubEngine(s_curve, 0.6)), WindowEngine(StubEngine(s_curve, 0.6))
    streamed, batched = _stream(one, s_curve["images"], 1), _stream(eight, s_curve["images"], 8)
    np.testing.assert_array_equal(streamed, batched)
    assert one.base.depth_frames == eight.base.depth_frames == len(s_curve["images"])
    assert one.keyframe_indices == eight.keyframe_indices


def test_a_call_that_does_not_continue_the_stream_starts_a_new_window(s_curve):
    images = s_curve["images"]
    engine = WindowEngine(StubEngine(s_curve, 0.6))
    _stream(engine, images[:6])
    restarted = engine.relative_poses(images[8:10], images[9:11], CAMERA)
    fresh = WindowEngine(StubEngine(s_curve, 0.6)).relative_poses(images[8:10], images[9:11], CAMERA)
    np.testing.assert_array_equal(restarted, fresh)
    assert engine.keyframe_indices[0] == 0  # stream indices count from the new window's first frame


def test_keyframe_rule_and_window_size(s_curve):
    settings = WindowSettings(window=4, keyframe_translation=1.0, keyframe_rotation_deg=3.0)
    step = pose_vec_to_matrix(torch.tensor([[0.0, 0.0, 0.7, 0.0, math.radians(2.5), 0.0]], dtype=torch.float64))[0]
    assert not is_keyframe(step, 1.0, settings)
    assert is_keyframe(step @ step, 1.0, settings)  # 1.4 m, 5 deg
    assert is_keyframe(torch.eye(4, dtype=torch.float64), 0.5, settings)  # most points lost from view
    engine = WindowEngine(StubEngine(s_curve, 0.6), settings)
    windows = []
    for j in range(1, len(s_curve["images"])):
        engine.relative_poses(s_curve["images"][j - 1 : j], s_curve["images"][j : j + 1], CAMERA)
        windows.append(engine.keyframe_indices)
    assert max(len(w) for w in windows) == 4 and windows[-1] == [8, 10, 12, 14]  # every second frame: 1.4 m, 5 deg


def test_stationary_frames_give_no_motion(s_curve):
    """Five copies of one frame (the stub then finds frame 0 and predicts a 0.42 m step each):
    the photometric fit pulls every frame back to where it was."""
    images = s_curve["images"][:1].expand(5, -1, -1, -1).clone()
    images[1:] += 1e-6 * torch.arange(1, 5).view(4, 1, 1, 1)  # distinct frames, the same picture
    engine = WindowEngine(StubEngine({"images": images, "depth": s_curve["depth"][:1].expand(5, -1, -1, -1),
                                      "gt": s_curve["gt"][:1].expand(5, -1)}, 0.6))
    poses = matrix_to_pose_vec(torch.from_numpy(_stream(engine, images)))
    assert poses[:, :3].abs().max() < 0.01 and torch.rad2deg(poses[:, 3:]).abs().max() < 0.02, poses
    assert engine.keyframe_indices == [0]


def test_window_engine_mirrors_the_base_engine_and_runs_non_consecutive_pairs(s_curve):
    base = StubEngine(s_curve, 0.6)
    engine = WindowEngine(base)
    assert (engine.size, engine.train_camera, engine.device, engine.precision) == (base.size, base.train_camera, base.device, base.precision)
    images = s_curve["images"]
    pose = engine.pose_vectors(images[[0, 4]], images[[1, 5]], CAMERA)  # not consecutive: pair by pair
    torch.testing.assert_close(pose, s_curve["gt"][[0, 4]], atol=0.03, rtol=0.0)
    with pytest.raises(ValueError, match="frames_k and frames_k1"):
        engine.pose_vectors(images[:2], images[1:2], CAMERA)


@pytest.mark.parametrize("field, value, message", [
    ("window", 1, "at least 2 keyframes"),
    ("keyframe_translation", 0.0, "keyframe_translation"),
    ("keyframe_visible_share", 1.5, "keyframe_visible_share"),
    ("levels", (), "levels"),
    ("window_levels", (-1,), "window_levels"),
    ("track_iterations", 0, "iterations"),
    ("huber", 0.0, "Huber"),
    ("points", 0, "points"),
    ("max_depth", -1.0, "max_depth"),
])
def test_settings_are_checked(field, value, message):
    with pytest.raises(ValueError, match=message):
        WindowSettings(**{field: value})
    assert "--" not in str(pytest.raises(ValueError, WindowSettings, **{field: value}).value)
