"""Test-time pose refinement (undeepvo.inference.refine) on exact ground truth of turning frames."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from undeepvo.geometry.camera import Camera
from undeepvo.geometry.pose import matrix_to_pose_vec
from undeepvo.inference.refine import RefineSettings, refine_pose
from undeepvo.models.pose_net import MIRROR_SIGNS

SKY_DEPTH_M = 1000.0


@pytest.fixture(scope="module")
def turning_pairs():
    """Three consecutive-frame pairs of the synthetic world that turn by 2 deg or more (left and
    right), with exact depth of the first frame and the GT ``T_k_k1`` as pose vectors."""
    from undeepvo.synth.render import render_views
    from undeepvo.synth.world import build_world

    world, route = build_world(seed=0, sequence="00", frames=400)
    T = route.T_world_cam0
    rel = np.linalg.inv(T[:-1]) @ T[1:]
    yaw = np.degrees(matrix_to_pose_vec(torch.from_numpy(rel))[:, 4].numpy())
    left, right = np.flatnonzero(yaw <= -2.0), np.flatnonzero(yaw >= 2.0)
    assert len(left) and len(right), "the test world must turn both ways"
    picks = [int(left[len(left) // 2]), int(right[len(right) // 2]), int(right[0])]
    W, H = 256, 80
    camera = Camera(0.58 * W, 0.58 * W, (W - 1) / 2, (H - 1) / 2, W, H)
    views = np.concatenate([np.stack([T[k], T[k + 1]]) for k in picks])
    rgb, depth = render_views(world, views, camera)
    depth = torch.where(torch.isfinite(depth), depth, torch.full_like(depth, SKY_DEPTH_M))
    img = rgb.permute(0, 3, 1, 2).float()
    return {
        "image_k": img[0::2], "image_k1": img[1::2], "depth_k": depth[0::2, None].float(), "depth_k1": depth[1::2, None].float(),
        "K": camera.K_tensor()[None].expand(len(picks), 3, 3),
        "gt": matrix_to_pose_vec(torch.from_numpy(rel[picks])).float(), "yaw_deg": yaw[picks],
    }


def _errors(pose, gt):
    t = (pose[:, :3] - gt[:, :3]).norm(dim=1) / gt[:, :3].norm(dim=1)
    r = torch.rad2deg((pose[:, 3:] - gt[:, 3:]).abs().max(dim=1).values)
    return t, r


@pytest.mark.parametrize("symmetric", [False, True])
@pytest.mark.parametrize("start", ["shrunk", "no_motion"])
def test_refinement_recovers_the_true_motion_of_turning_pairs(turning_pairs, start, symmetric):
    s = turning_pairs
    gt = s["gt"]
    assert np.all(np.abs(s["yaw_deg"]) >= 2.0)
    # "shrunk": what a pose network regressing to the mean predicts (60 % of the step, 60 % of the turn).
    init = 0.6 * gt if start == "shrunk" else torch.zeros_like(gt)
    pose = refine_pose(s["image_k"], s["image_k1"], s["depth_k"], s["K"], init, depth_k1=s["depth_k1"] if symmetric else None)
    t_err, r_err = _errors(pose, gt)
    t0, r0 = _errors(init, gt)
    assert torch.all(t_err < 0.05), f"translation error {t_err} (start {t0})"
    assert torch.all(r_err < 0.1), f"rotation error {r_err} deg (start {r0})"
    assert torch.all(torch.sign(pose[:, 4]) == torch.sign(gt[:, 4]))


def test_refinement_started_at_the_truth_stays_next_to_it(turning_pairs):
    """At 256x80 the photometric optimum lies within about 3 % of the true step (pixels are
    ~0.5 deg wide), so a start at the truth may move, but only that far."""
    s = turning_pairs
    pose = refine_pose(s["image_k"], s["image_k1"], s["depth_k"], s["K"], s["gt"])
    t_err, r_err = _errors(pose, s["gt"])
    assert torch.all(t_err < 0.04) and torch.all(r_err < 0.05), (t_err, r_err)


def test_refinement_of_the_mirrored_pair_gives_the_mirrored_pose(turning_pairs):
    s = turning_pairs
    K = s["K"].clone()
    K[:, 0, 2] = s["image_k"].shape[-1] - 1 - K[:, 0, 2]
    signs = torch.tensor(MIRROR_SIGNS)
    init = 0.6 * s["gt"]
    pose = refine_pose(s["image_k"], s["image_k1"], s["depth_k"], s["K"], init)
    mirrored = refine_pose(s["image_k"].flip(-1), s["image_k1"].flip(-1), s["depth_k"].flip(-1), K, init * signs)
    torch.testing.assert_close(mirrored * signs, pose, atol=0.02, rtol=0.0)
    assert torch.all(torch.sign(mirrored[:, 4]) == -torch.sign(s["gt"][:, 4]))


def test_refinement_checks_shapes_and_settings(turning_pairs):
    s = turning_pairs
    with pytest.raises(ValueError, match="depth_k"):
        refine_pose(s["image_k"], s["image_k1"], s["depth_k"][:, :, :-1], s["K"], s["gt"])
    with pytest.raises(ValueError, match="depth_k1"):
        refine_pose(s["image_k"], s["image_k1"], s["depth_k"], s["K"], s["gt"], depth_k1=s["depth_k1"][:1])
    with pytest.raises(ValueError, match="pose_init"):
        refine_pose(s["image_k"], s["image_k1"], s["depth_k"], s["K"], s["gt"][:, :5])
    with pytest.raises(ValueError, match="iterations"):
        RefineSettings(iterations=0)
    for bad in (dict(max_points=5), dict(occlusion=0.0), dict(outlier_sigmas=-1.0), dict(tolerance=-1e-6)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            RefineSettings(**bad)


def test_infer_refine_writes_refined_poses(tiny_checkpoint, tiny_kitti, tmp_path):
    from undeepvo.cli import main as cli
    from undeepvo.data.kitti import read_poses

    seq = tiny_kitti / "sequences" / "00"
    plain, refined = tmp_path / "plain", tmp_path / "refined"
    assert cli(["infer", str(seq), "--checkpoint", str(tiny_checkpoint), "--out", str(plain), "--no-progress", "--no-depth",
                "--no-refine"]) == 0
    # Refinement is the default: no flag needed.
    assert cli(["infer", str(seq), "--checkpoint", str(tiny_checkpoint), "--out", str(refined), "--no-progress",
                "--no-depth"]) == 0
    assert json.loads((plain / "infer.json").read_text())["pose_refinement"] is False
    assert json.loads((refined / "infer.json").read_text())["pose_refinement"] is True
    a, b = read_poses(plain / "poses.txt"), read_poses(refined / "poses.txt")
    assert a.shape == b.shape and np.all(np.isfinite(b))
    assert not np.allclose(a, b)  # refinement changed the untrained network's poses


@pytest.mark.parametrize("flags, backend", [(["--backend", "none"], "none"), (["--refine"], "pair"),
                                            (["--backend", "pair"], "pair"), (["--backend", "window"], "window")])
def test_infer_backend_flags_name_the_backend_in_infer_json(tiny_checkpoint, tiny_kitti, tmp_path, flags, backend):
    from undeepvo.cli import main as cli

    out = tmp_path / "out"
    assert cli(["infer", str(tiny_kitti / "sequences" / "00"), "--checkpoint", str(tiny_checkpoint), "--out", str(out),
                "--no-progress", "--no-depth", *flags]) == 0
    info = json.loads((out / "infer.json").read_text())
    assert info["backend"] == backend and info["pose_refinement"] is (backend != "none")


def test_infer_refuses_two_backend_flags(tiny_checkpoint, tiny_kitti, tmp_path, capsys):
    from undeepvo.cli import main as cli

    with pytest.raises(SystemExit):
        cli(["infer", str(tiny_kitti / "sequences" / "00"), "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "o"),
             "--no-refine", "--backend", "window"])
    assert "not allowed with" in capsys.readouterr().err


def _blur(x):
    k = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0])
    k = (k[:, None] * k[None]) / 256
    return torch.nn.functional.conv2d(torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate"),
                                      k.expand(x.shape[1], 1, 5, 5).contiguous(), groups=x.shape[1])


@pytest.mark.parametrize("backward", [False, True])
def test_analytic_jacobian_agrees_with_finite_differences(turning_pairs, backward):
    """Each of the six columns of ``d residual / d xi`` against central differences of the residual
    under the increment itself. A sign or axis error gives a correlation near -1 or 0."""
    from undeepvo.inference.refine import _evaluate, _increment, _level_inputs

    s = turning_pairs
    src, dst, depth = (s["image_k1"], s["image_k"], s["depth_k1"]) if backward else (s["image_k"], s["image_k1"], s["depth_k"])
    # Blurred twice, so that the bilinear interpolant the numeric side differentiates is smooth.
    points, target, source, usable, K = _level_inputs(_blur(_blur(src[:1])), _blur(_blur(dst[:1])), depth[:1], s["K"][:1], 0, 60.0)
    from undeepvo.geometry.pose import invert_se3, pose_vec_to_matrix

    T = invert_se3(pose_vec_to_matrix(s["gt"][:1]))
    directions = [None, (points, target, source, usable)] if backward else [(points, target, source, usable)]
    if backward:  # evaluate only the backward direction: a forward one with nothing usable
        empty = torch.zeros_like(usable)
        directions[0] = (points, target, source, empty)
    r, J, valid = _evaluate(T, directions, K)
    for j, h in enumerate([1e-2] * 3 + [1e-3] * 3):
        xi = torch.zeros(1, 6)
        xi[0, j] = h
        r_plus, _, v_plus = _evaluate(_increment(xi) @ T, directions, K)
        r_minus, _, v_minus = _evaluate(_increment(-xi) @ T, directions, K)
        both = (valid & v_plus & v_minus)[0]
        numeric = ((r_plus - r_minus) / (2 * h))[0, both]
        analytic = J[0, both, j]
        corr = torch.corrcoef(torch.stack([numeric, analytic]))[0, 1]
        slope = float((analytic * numeric).sum() / (analytic * analytic).sum())
        # Measured: correlation 0.985-0.994, slope 1.02-1.07 (central-difference image gradients
        # against the bilinear interpolant).
        assert both.sum() > 1000 and corr > 0.95 and 0.9 < slope < 1.15, f"column {j}: correlation {corr:.3f}, slope {slope:.3f}"


def test_refined_engine_computes_each_frames_depth_once_when_streaming(turning_pairs):
    """Odometry.step hands the engine one pair at a time; the frame the previous call ended with
    must not go through the depth network again, and the poses must not change for it."""
    from undeepvo.inference.engine import Engine
    from undeepvo.inference.odometry import infer_frames
    from undeepvo.inference.refine import RefinedEngine

    camera = Camera(0.58 * 256, 0.58 * 256, 127.5, 39.5, 256, 80)

    class StubEngine(Engine):  # exact depth of the rendered frames; counts what is asked of it
        size, train_camera, device, precision = (256, 80), camera, torch.device("cpu"), "fp32"

        def __init__(self):
            self.depth_frames = 0

        def depth(self, frames, camera=None):
            self.depth_frames += len(frames)
            out = []
            for f in frames:
                match = [i for i, im in enumerate(frames_all) if torch.equal(im, f)]
                out.append(depths_all[match[0]])
            return torch.stack(out)

        def pose_vectors(self, frames_k, frames_k1, camera=None):
            return torch.zeros(len(frames_k), 6)

    frames_all = torch.cat([turning_pairs["image_k"][:1], turning_pairs["image_k1"][:1]])
    depths_all = torch.cat([turning_pairs["depth_k"][:1], turning_pairs["depth_k1"][:1]])
    frames_all = torch.cat([frames_all, frames_all.flip(-1)])  # a 4-frame "stream"
    depths_all = torch.cat([depths_all, depths_all.flip(-1)])

    streamed = RefinedEngine(StubEngine())
    poses = []
    for i in range(1, len(frames_all)):
        relative, depth = infer_frames(streamed, frames_all[i : i + 1], frames_all[i - 1 : i], camera)
        poses.append(relative[0])
        torch.testing.assert_close(torch.from_numpy(depth), depths_all[i].float(), rtol=0, atol=0)
    assert streamed.base.depth_frames == len(frames_all)  # 4 frames, 4 depth passes (was 3 a step)
    for i in range(1, len(frames_all)):  # the same pose as from an engine that saw nothing before
        fresh = RefinedEngine(StubEngine()).relative_poses(frames_all[i - 1 : i], frames_all[i : i + 1], camera)[0]
        np.testing.assert_allclose(poses[i - 1], fresh, rtol=0, atol=1e-9)


def _render_segment(sequence: str, first: int, last: int):
    """Frames ``first..last`` of a synthetic sequence at 256x80, each rendered at its own time
    (so moving cars move), with exact depth and the GT pose vectors of ``T_k_k1``."""
    from undeepvo.synth.render import render_views
    from undeepvo.synth.world import FRAME_RATE_HZ, build_world

    world, route = build_world(seed=0, sequence=sequence, frames=300)
    T = route.T_world_cam0[first : last + 1]
    W, H = 256, 80
    camera = Camera(0.58 * W, 0.58 * W, (W - 1) / 2, (H - 1) / 2, W, H)
    views = [render_views(world, T[i], camera, time=(first + i) / FRAME_RATE_HZ) for i in range(len(T))]
    rgb, depth = torch.cat([v[0] for v in views]), torch.cat([v[1] for v in views])
    depth = torch.where(torch.isfinite(depth), depth, torch.full_like(depth, SKY_DEPTH_M))[:, None].float()
    gt = matrix_to_pose_vec(torch.from_numpy(np.linalg.inv(T[:-1]) @ T[1:])).float()
    return rgb.permute(0, 3, 1, 2).float(), depth, camera.K_tensor()[None].expand(len(gt), 3, 3), gt


@pytest.mark.parametrize("segment", [("00", 225, 247), ("03", 271, 285)], ids=["parked_cars", "moving_car"])
def test_refinement_from_the_truth_has_no_heading_drift_beside_near_and_moving_cars(segment):
    """The heading drift of the refined trajectories came from two places, both measured here with
    exact depth and poses: the background next to a near parked car, which the car covers in the
    other frame (sequence 00, 22 pairs), and a car that moves (sequence 03, 14 pairs). Both pull
    the yaw the same way for many frames. The occlusion test and the outlier cut take them out."""
    image, depth, K, gt = _render_segment(*segment)
    args = (image[:-1], image[1:], depth[:-1], K, gt)

    def yaw_error_sum(settings):
        pose = refine_pose(*args, settings, depth[1:])
        return float(torch.rad2deg((pose[:, 4] - gt[:, 4]).sum()))

    drift = yaw_error_sum(RefineSettings())
    assert abs(drift) < 0.3, f"{drift:.3f} deg of heading over {len(gt)} pairs"
    # The control: without the two, the same frames drift by 1 deg or more (-1.1 and -3.4 when
    # this test was written), so the bound above is one that the old refinement fails.
    assert abs(yaw_error_sum(RefineSettings(occlusion=None, outlier_sigmas=None, max_points=None))) > 0.8


def test_increment_is_the_rotation_of_its_axis_angle():
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    from undeepvo.inference.refine import _increment

    xi = torch.randn(64, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.5
    xi[0, 3:], xi[1, 3:] = 0.0, 1e-12  # no rotation, and next to none
    T = _increment(xi)
    assert torch.allclose(T[:, :3, :3], axis_angle_to_rotation_matrix(xi[:, 3:]), atol=1e-12)
    assert torch.equal(T[:, :3, 3], xi[:, :3]) and torch.equal(T[:, 3], torch.tensor([0.0, 0, 0, 1]).expand(64, 4))
    # A known value: a quarter turn about y maps the camera's z axis onto x.
    quarter = _increment(torch.tensor([[0.0, 0, 0, 0, math.pi / 2, 0]], dtype=torch.float64))[0, :3, :3]
    assert torch.allclose(quarter @ torch.tensor([0.0, 0, 1], dtype=torch.float64), torch.tensor([1.0, 0, 0], dtype=torch.float64), atol=1e-12)


def test_sparse_points_spread_over_the_image_and_still_recover_the_motion(turning_pairs):
    from undeepvo.inference.refine import _level_inputs

    s = turning_pairs
    points, _, _, usable, _ = _level_inputs(s["image_k"], s["image_k1"], s["depth_k"], s["K"], 0, 60.0, max_points=320)
    assert points.shape[-1] == 320  # 256x80 in blocks of sqrt(20480 / 320) = 8 pixels: 32 x 10
    # One point per block: their pixel columns cover the width, not one strong edge.
    u = (points[:, 0] / points[:, 2]) * s["K"][:, 0, 0, None] + s["K"][:, 0, 2, None]
    assert float(u.min()) < 16 and float(u.max()) > 240
    pose = refine_pose(s["image_k"], s["image_k1"], s["depth_k"], s["K"], 0.6 * s["gt"], RefineSettings(max_points=1024), s["depth_k1"])
    t_err, r_err = _errors(pose, s["gt"])
    assert torch.all(t_err < 0.05) and torch.all(r_err < 0.1), (t_err, r_err)
