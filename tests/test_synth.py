"""The synthetic stereo world: layout, exact ground truth, photometric consistency, determinism."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from undeepvo.cli import main as cli_main
from undeepvo.data.kitti import KittiSequence, read_calib, read_depth_png, read_poses, read_times
from undeepvo.errors import ConfigError, DataError
from undeepvo.geometry import backproject, depth_to_disparity, project, sample_image, transform_points, warp_stereo
from undeepvo.geometry import warp_with_pose
from undeepvo.synth import (
    DEFAULT_TEST_SEQUENCES,
    DEFAULT_TRAIN_SEQUENCES,
    build_route,
    build_world,
    read_manifest,
    render_frame,
    render_views,
    stereo_poses,
    synth_camera,
    synthesize,
)
from undeepvo.synth import render as render_module
from undeepvo.synth.world import CAMERA_HEIGHT_M, Material, Primitives

SIZE = (416, 128)
FRAMES = 4


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # The renderer runs many mid-sized ops; on a shared 2-core machine one thread is both
    # faster and immune to OpenMP busy-waiting (synthesize() does the same internally).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Sequence "00", 4 frames at 416x128, written through the public API."""
    root = tmp_path_factory.mktemp("synth")
    summary = synthesize(root, sequences=["00"], frames=FRAMES, size=SIZE, seed=3, progress=False)
    return root, summary


def _tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 -> ``(1, 3, H, W)`` float in [0, 1]."""
    return torch.from_numpy(np.array(image)).permute(2, 0, 1)[None].float() / 255.0


def _mean_error(warped, target, mask) -> float:
    return float((warped - target).abs().mean(1, keepdim=True)[mask].mean())


# ---------------------------------------------------------------------------------------------
# Photometric consistency with the exact ground truth
# ---------------------------------------------------------------------------------------------


def test_stereo_warp_with_gt_depth_reproduces_left_image(dataset, record_property):
    root, _ = dataset
    seq = KittiSequence(root, "00")
    fx = torch.tensor([seq.camera.fx])
    baseline = torch.tensor([seq.baseline])
    errors = {1.0: [], 1.2: []}
    for k in range(len(seq)):
        left, right = _tensor(seq.read_left(k)), _tensor(seq.read_right(k))
        depth = torch.from_numpy(np.array(seq.read_depth(k)))[None, None]
        has_depth = depth > 0
        for scale in errors:
            disparity = depth_to_disparity(torch.where(has_depth, depth * scale, 1e6), fx, baseline)
            warped, inside = warp_stereo(right, disparity, target_is_left=True)
            errors[scale].append(_mean_error(warped, left, inside & has_depth))
    gt, wrong = np.mean(errors[1.0]), np.mean(errors[1.2])
    record_property("stereo_error_gt_depth", gt)
    record_property("stereo_error_depth_x1.2", wrong)
    print(f"\nstereo photometric error: GT depth {gt:.4f}, depth x 1.2 {wrong:.4f} (ratio {gt / wrong:.2f})")
    assert gt < 0.5 * wrong
    assert gt < 0.02  # about 5 grey levels: only occlusion borders and aliased edges disagree


def test_temporal_warp_with_gt_depth_and_pose_reproduces_frame(dataset, record_property):
    root, _ = dataset
    seq = KittiSequence(root, "00")
    T_w_left = torch.from_numpy(seq.poses_left()).float()
    K = torch.from_numpy(seq.camera.K).float()[None]
    errors = {(1.0, False): [], (1.2, False): [], (1.0, True): [], (1.2, True): []}
    for k in range(len(seq) - 1):
        target, source = _tensor(seq.read_left(k)), _tensor(seq.read_left(k + 1))
        depth = torch.from_numpy(seq.read_depth(k))[None, None]
        depth_next = torch.from_numpy(seq.read_depth(k + 1))[None, None]
        has_depth = depth > 0
        T_k1_k = (torch.linalg.inv(T_w_left[k + 1]) @ T_w_left[k])[None]  # frame-k points -> frame k+1
        # Pixels whose surface frame k+1 sees (not occluded there), from the exact depth of k+1.
        points = transform_points(T_k1_k, backproject(torch.where(has_depth, depth, 1e6), K))
        pix, _ = project(points, K)
        seen_depth, _ = sample_image(torch.where(depth_next > 0, depth_next, 1e6), pix)
        not_occluded = points[:, 2:3] < seen_depth * 1.03 + 0.05
        for scale in (1.0, 1.2):
            warped, valid = warp_with_pose(source, torch.where(has_depth, depth * scale, 1e6), T_k1_k, K)
            mask = valid & has_depth
            errors[(scale, False)].append(_mean_error(warped, target, mask))
            errors[(scale, True)].append(_mean_error(warped, target, mask & not_occluded))
    mean = {key: float(np.mean(v)) for key, v in errors.items()}
    record_property("temporal_error_gt", mean[(1.0, False)])
    record_property("temporal_error_x1.2", mean[(1.2, False)])
    print(
        f"\ntemporal photometric error: GT {mean[(1.0, False)]:.4f}, depth x 1.2 {mean[(1.2, False)]:.4f} "
        f"(ratio {mean[(1.0, False)] / mean[(1.2, False)]:.2f}); without pixels occluded in frame k+1: "
        f"GT {mean[(1.0, True)]:.4f}, x 1.2 {mean[(1.2, True)]:.4f} (ratio {mean[(1.0, True)] / mean[(1.2, True)]:.2f})"
    )
    # Disocclusions are real (the warp cannot fix them), so the strict check excludes them.
    assert mean[(1.0, True)] < 0.5 * mean[(1.2, True)]
    assert mean[(1.0, False)] < 0.65 * mean[(1.2, False)]


def test_depth_is_exact_z_depth_of_a_known_box():
    """A box face 10 m ahead and the ground plane: every pixel's depth is known in closed form."""
    world, _ = build_world(0, "00", 2, populate=False)
    app = np.zeros((1, 12))
    app[0, 0] = Material.PLASTER
    app[0, 1:4] = 0.5
    app[0, 7:11] = (3.0, 2.5, 1.2, 1.5)
    box = np.array([[-20.0, 30.0, 0.0, 20.0, 40.0, 15.0]])  # front face y = 30, facing south
    world = _with_primitives(world, Primitives(box, np.zeros((0, 5)), np.zeros((0, 4)), app))
    camera = synth_camera(64, 32)
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # x east, y down = -z world, z forward = north
    T[:3, 3] = [0.0, 20.0, CAMERA_HEIGHT_M]
    rgb, depth = render_frame(world, T, camera)
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    ray_y = (v - camera.cy) / camera.fy  # downward slope of each pixel ray
    ground = np.where(ray_y > 0, CAMERA_HEIGHT_M / np.where(ray_y > 0, ray_y, 1), np.inf)
    expected = np.minimum(ground, 10.0)  # the face is 10 m ahead and covers the whole image width
    assert rgb.shape == (32, 64, 3) and rgb.dtype == np.uint8
    np.testing.assert_allclose(depth, expected, rtol=1e-5)


def _with_primitives(world, prims):
    return dataclasses.replace(world, primitives=prims)


def test_binning_is_conservative(monkeypatch):
    """Intersecting every nearby primitive with every tile gives exactly the same images."""
    world, route = build_world(1, "05", 30)
    camera = synth_camera(104, 32)
    T = stereo_poses(route.T_world_cam0[20], 0.06, 0.54)
    rgb, depth = render_views(world, T, camera)

    def every_tile(bounds, R, c, cam, tiles_x):  # same distance culling, no screen-space binning
        n_tiles = tiles_x * -(-cam.height // render_module.TILE)
        gap = np.maximum(np.maximum(bounds[:, :3] - c, c - bounds[:, 3:]), 0.0)
        near = np.nonzero(np.linalg.norm(gap, axis=1) <= render_module.CULL_DISTANCE_M)[0]
        return np.repeat(near, n_tiles), np.tile(np.arange(n_tiles), len(near))

    monkeypatch.setattr(render_module, "_bin_pairs", every_tile)
    rgb_all, depth_all = render_views(world, T, camera)
    both_sky = torch.isinf(depth) & torch.isinf(depth_all)
    assert bool(((depth == depth_all) | both_sky).all())
    assert torch.equal(rgb, rgb_all)
    assert bool(torch.isfinite(rgb).all()) and float(rgb.min()) >= 0.0 and float(rgb.max()) <= 1.0
    assert bool(torch.isinf(depth).any()) and bool((depth[torch.isfinite(depth)] > 0).all())


def test_view_rendered_alone_equals_view_in_a_pair():
    world, route = build_world(0, "02", 10)
    camera = synth_camera(104, 32)
    T = stereo_poses(route.T_world_cam0[5], 0.06, 0.54)
    rgb_pair, depth_pair = render_views(world, T, camera)
    rgb_right, depth_right = render_frame(world, T[1], camera)
    assert np.array_equal(render_module.to_uint8(rgb_pair[1]), rgb_right)
    assert np.array_equal(depth_pair[1].numpy(), depth_right)


# ---------------------------------------------------------------------------------------------
# Files and readers
# ---------------------------------------------------------------------------------------------


def test_calib_and_poses_round_trip(dataset):
    root, _ = dataset
    calib = read_calib(root / "sequences" / "00" / "calib.txt")
    camera = synth_camera(*SIZE)
    for cam in range(4):
        np.testing.assert_allclose(calib.projection(cam)[:, :3], camera.K, rtol=1e-12)
    np.testing.assert_allclose(calib.center(2), [0.06, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(calib.center(3), [0.60, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(calib.center(1), [0.54, 0.0, 0.0], atol=1e-12)
    assert calib.baseline(2, 3) == pytest.approx(0.54, abs=1e-12)
    assert calib.baseline(0, 1) == pytest.approx(0.54, abs=1e-12)
    assert calib.Tr is not None and np.allclose(calib.Tr[:, :3] @ calib.Tr[:, :3].T, np.eye(3))
    assert calib.camera(2, *SIZE).fx == pytest.approx(0.58 * SIZE[0])

    poses = read_poses(root / "poses" / "00.txt")
    expected = build_route(3, "00", FRAMES).kitti_poses()
    np.testing.assert_allclose(poses, expected, rtol=1e-8, atol=1e-8)  # written with %.9e
    np.testing.assert_array_equal(poses[0], np.eye(4))
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-7)


def test_kitti_sequence_reads_synthesized_dataset(dataset):
    root, summary = dataset
    seq = KittiSequence(root, "00")
    assert len(seq) == FRAMES and (seq.width, seq.height) == SIZE
    assert seq.read_left(0).shape == (SIZE[1], SIZE[0], 3) and seq.read_right(FRAMES - 1).dtype == np.uint8
    np.testing.assert_allclose(seq.times, np.arange(FRAMES) * 0.1)
    assert seq.has_depth()
    for k in range(FRAMES):
        depth = seq.read_depth(k)
        assert depth.shape == (SIZE[1], SIZE[0])
        assert depth.min() >= 0 and depth.max() <= 80.0
        assert (depth > 0).mean() > 0.5  # road and buildings
        assert (depth == 0).any()  # sky or beyond 80 m
    manifest = read_manifest(root)
    assert manifest["sequences"] == ["00"] and manifest["frames"] == {"00": FRAMES}
    assert (manifest["width"], manifest["height"]) == SIZE and manifest["seed"] == 3
    assert manifest["train_sequences"] == ["00"] and manifest["test_sequences"] == []
    assert summary["frames"] == {"00": FRAMES} and summary["frames_per_second"] > 0


def test_depth_png_holds_the_rendered_depth(dataset):
    root, _ = dataset
    world, route = build_world(3, "00", FRAMES)
    camera = synth_camera(*SIZE)
    k = 2
    _, _, depth = render_module.render_stereo(world, route.T_world_cam0[k], camera)
    stored = read_depth_png(root / "sequences" / "00" / "depth_2" / f"{k:06d}.png")
    valid = np.isfinite(depth) & (depth <= 80.0)
    assert np.all(stored[~valid] == 0)
    assert np.abs(stored[valid] - depth[valid]).max() <= 0.5 / 256 + 1e-6


def test_default_split_is_kitti_like():
    assert DEFAULT_TRAIN_SEQUENCES == tuple(f"{i:02d}" for i in range(9))
    assert DEFAULT_TEST_SEQUENCES == ("09", "10")


def test_missing_manifest_is_reported(tmp_path):
    with pytest.raises(DataError, match="manifest"):
        read_manifest(tmp_path)


# ---------------------------------------------------------------------------------------------
# Determinism
# ---------------------------------------------------------------------------------------------


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files(tmp_path):
    kwargs = dict(sequences=["00", "07"], frames=2, size=(64, 32), seed=11, progress=False)
    synthesize(tmp_path / "a", **kwargs)
    synthesize(tmp_path / "b", workers=1, **kwargs)
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a.keys() == b.keys() and len(a) == 1 + 2 * (3 + 3 * 2)  # manifest; per seq calib, times, poses, 6 PNGs
    assert all(a[name] == b[name] for name in a)
    assert a[Path("sequences/00/image_2/000000.png")] != a[Path("sequences/07/image_2/000000.png")]

    synthesize(tmp_path / "c", **{**kwargs, "seed": 12})
    c = _files(tmp_path / "c")
    assert c[Path("sequences/00/image_2/000000.png")] != a[Path("sequences/00/image_2/000000.png")]


def test_calls_into_one_root_merge_their_manifests(tmp_path):
    small = dict(size=(32, 16), seed=4, progress=False, test_sequences=["09"])
    synthesize(tmp_path, sequences=["00", "01"], frames=3, **small)
    synthesize(tmp_path, sequences=["09"], frames=2, **small)
    manifest = read_manifest(tmp_path)
    assert manifest["frames"] == {"00": 3, "01": 3, "09": 2}
    assert manifest["train_sequences"] == ["00", "01"] and manifest["test_sequences"] == ["09"]
    with pytest.raises(ConfigError, match="other settings|seed"):
        synthesize(tmp_path, sequences=["09"], frames=2, **{**small, "seed": 5})
    synthesize(tmp_path, sequences=["00", "01", "09"], frames=2, **{**small, "seed": 5})  # rewrites all: fine
    assert read_manifest(tmp_path)["seed"] == 5


def test_rerun_with_fewer_frames_leaves_no_stale_frames(tmp_path):
    synthesize(tmp_path, sequences=["01"], frames=3, size=(32, 16), progress=False)
    synthesize(tmp_path, sequences=["01"], frames=2, size=(32, 16), progress=False)
    seq = KittiSequence(tmp_path, "01")
    assert len(seq) == 2 and len(list((tmp_path / "sequences" / "01" / "depth_2").iterdir())) == 2


# ---------------------------------------------------------------------------------------------
# Motion statistics
# ---------------------------------------------------------------------------------------------


def _turns(yaw_deg: np.ndarray, min_turn: float = 45.0) -> list[float]:
    """Net heading change of each turn: maximal runs of frames turning the same way."""
    rate = np.diff(yaw_deg)
    turning = np.where(np.abs(rate) > 0.5, np.sign(rate), 0)
    turns, start = [], None
    for i, s in enumerate(np.append(turning, 0)):
        if start is not None and s != turning[start]:
            turns.append(yaw_deg[i] - yaw_deg[start])
            start = None
        if start is None and s != 0 and i < len(turning):
            start = i
    return [t for t in turns if abs(t) >= min_turn]


def test_route_moves_like_a_car():
    route = build_route(0, "00", 1500)
    poses = route.kitti_poses()
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert step.min() >= 0.5 and step.max() <= 1.5
    assert step.max() - step.min() > 0.4  # the speed really varies

    # Heading in frame-0 camera coordinates (x right, z forward): positive = turning right.
    forward = poses[:, :3, 2]
    yaw = np.rad2deg(np.unwrap(np.arctan2(forward[:, 0], forward[:, 2])))
    turns = _turns(yaw)
    assert any(t > 80 for t in turns) and any(t < -80 for t in turns), turns
    assert all(abs(t) < 100 for t in turns), turns
    assert np.abs(np.diff(yaw)).max() < 6.0  # smooth arcs, no instant rotations

    # Height above the road and small pitch/roll jitter, from the world-frame poses.
    height = route.T_world_cam0[:, 2, 3]
    assert np.all(np.abs(height - 1.65) < 0.03)
    down = route.T_world_cam0[:, :3, 1]  # camera y axis in the world (z up)
    tilt = np.rad2deg(np.arccos(np.clip(-down[:, 2], -1, 1)))
    assert tilt.max() < 2.0 and tilt.max() > 0.05


def test_routes_differ_between_sequences():
    a, b = build_route(0, "00", 300), build_route(0, "01", 300)
    assert not np.allclose(a.kitti_poses(), b.kitti_poses())
    assert np.array_equal(build_route(0, "00", 300).T_world_cam0, a.T_world_cam0)


# ---------------------------------------------------------------------------------------------
# Arguments and CLI
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(frames=1), "frames"),
        (dict(size=(8, 8)), "size"),
        (dict(seed=-1), "seed"),
        (dict(sequences=["a/b"]), "sequence name"),
        (dict(sequences=["00", "00"]), "repeat"),
        (dict(exposure_jitter=2.0), "exposure"),
    ],
)
def test_bad_arguments_raise_config_error(tmp_path, kwargs, message):
    with pytest.raises(ConfigError, match=message):
        synthesize(tmp_path, **{"sequences": ["00"], "frames": 2, "size": (32, 16), "progress": False, **kwargs})


def test_cli_writes_dataset_and_reports(tmp_path, capsys):
    out = tmp_path / "ds"
    code = cli_main(["synth", "--out", str(out), "--sequences", "09", "--frames", "2", "--size", "48x32",
                     "--seed", "5", "--exposure-jitter", "0.1"])
    assert code == 0
    captured = capsys.readouterr()
    assert "09" in captured.out and "48x32" in captured.out and "frames/s" in captured.out
    manifest = json.loads((out / "synth.json").read_text())
    assert manifest["train_sequences"] == [] and manifest["test_sequences"] == ["09"]
    assert manifest["exposure_jitter"] == 0.1
    assert read_times(out / "sequences" / "09" / "times.txt").tolist() == [0.0, 0.1]


@pytest.mark.parametrize("argv, message", [(["--size", "416-128"], "WIDTHxHEIGHT"), (["--frames", "1"], "frames")])
def test_cli_rejects_bad_arguments(tmp_path, capsys, argv, message):
    code = cli_main(["synth", "--out", str(tmp_path), "--sequences", "00", *argv])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
