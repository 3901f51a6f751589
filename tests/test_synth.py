"""The synthetic world: layout, exact ground truth (also on turns, slopes and with moving cars),
KITTI-like motion, the ray caster, determinism."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from undeepvo.cli import main as cli_main
from undeepvo.data.kitti import KittiSequence, read_calib, read_depth_png, read_image, read_poses, read_times
from undeepvo.errors import ConfigError, DataError
from undeepvo.evaluation.motion import check_criteria, motion_statistics, relative_motion
from undeepvo.evaluation.turns import find_turns, headings_deg
from undeepvo.geometry import backproject, depth_to_disparity, project, sample_image, transform_points, warp_stereo
from undeepvo.geometry import matrix_to_pose_vec, pose_vec_to_matrix, warp_with_pose
from undeepvo.synth import (
    DEFAULT_TEST_SEQUENCES,
    DEFAULT_TRAIN_SEQUENCES,
    build_route,
    build_world,
    cast_rays,
    read_manifest,
    render_frame,
    render_views,
    render_views_with_mask,
    stereo_poses,
    synth_camera,
    synthesize,
)
from undeepvo.synth import render as render_module
from undeepvo.synth.roads import SegmentIndex
from undeepvo.synth.terrain import TERRAIN_RANGE_M, Terrain, intersect_terrain, make_terrain, terrain_tensors
from undeepvo.synth.traffic import Traffic
from undeepvo.synth.world import CAMERA_HEIGHT_M, FRAME_RATE_HZ, Material, Primitives, has_traffic

SIZE = (416, 128)
FRAMES = 4
KITTI_POSES = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "poses"
# KITTI 00-10 per-frame motion (from ../shared/data/kitti/poses; used when that folder is absent).
KITTI_REFERENCE = {"yaw_abs_p50_deg": 0.154, "yaw_abs_p75_deg": 0.575, "yaw_abs_p90_deg": 1.792,
                   "yaw_abs_p95_deg": 2.624, "yaw_abs_p99_deg": 3.556, "pitch_abs_p90_deg": 0.278}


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
    """Sequence "00" (a city drive with traffic), 4 frames at 416x128, written through the public API."""
    root = tmp_path_factory.mktemp("synth")
    summary = synthesize(root, sequences=["00"], frames=FRAMES, size=SIZE, seed=3, progress=False)
    return root, summary


@pytest.fixture(scope="module")
def city():
    """A 400-frame city drive with traffic: corners, a red light, hills, moving cars."""
    assert has_traffic(3, "00")
    return build_world(3, "00", 400)


def _tensor(image: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 -> ``(1, 3, H, W)`` float in [0, 1]."""
    return torch.from_numpy(np.array(image)).permute(2, 0, 1)[None].float() / 255.0


def _mean_error(warped, target, mask) -> float:
    return float((warped - target).abs().mean(1, keepdim=True)[mask].mean())


def _static_mask(root: Path, k: int) -> torch.Tensor:
    """``(1, 1, H, W)`` True where frame ``k`` of sequence 00 shows no moving vehicle."""
    mask = read_image(root / "sequences" / "00" / "dynamic_2" / f"{k:06d}.png", grayscale=True)
    return torch.from_numpy(np.asarray(mask) == 0)[None, None]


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
        has_depth = depth > 0  # moving cars too: both views see them at the same instant
        for scale in errors:
            disparity = depth_to_disparity(torch.where(depth > 0, depth * scale, 1e6), fx, baseline)
            warped, inside = warp_stereo(right, disparity, target_is_left=True)
            errors[scale].append(_mean_error(warped, left, inside & has_depth))
    gt, wrong = np.mean(errors[1.0]), np.mean(errors[1.2])
    record_property("stereo_error_gt_depth", gt)
    record_property("stereo_error_depth_x1.2", wrong)
    print(f"\nstereo photometric error: GT depth {gt:.4f}, depth x 1.2 {wrong:.4f} (ratio {gt / wrong:.2f})")
    assert gt < 0.5 * wrong
    assert gt < 0.02  # about 5 grey levels: only occlusion borders and aliased edges disagree


def _temporal_errors(target, source, depth, depth_next, T_k1_k, K, static):
    """Mean temporal-warp errors with depth x1 and x1.2, all pixels and without pixels occluded
    in the source frame; ``static``: ``(1, 1, H, W)`` pixels to use."""
    has_depth = depth > 0
    points = transform_points(T_k1_k, backproject(torch.where(has_depth, depth, 1e6), K))
    pix, _ = project(points, K)
    seen_depth, _ = sample_image(torch.where(depth_next > 0, depth_next, 1e6), pix)
    not_occluded = points[:, 2:3] < seen_depth * 1.03 + 0.05
    out = {}
    for scale in (1.0, 1.2):
        warped, valid = warp_with_pose(source, torch.where(has_depth, depth * scale, 1e6), T_k1_k, K)
        mask = valid & has_depth & static
        out[(scale, False)] = _mean_error(warped, target, mask)
        out[(scale, True)] = _mean_error(warped, target, mask & not_occluded)
    return out


def test_temporal_warp_with_gt_depth_and_pose_reproduces_frame(dataset, record_property):
    root, _ = dataset
    seq = KittiSequence(root, "00")
    T_w_left = torch.from_numpy(seq.poses_left()).float()
    K = torch.from_numpy(seq.camera.K).float()[None]
    errors = []
    for k in range(len(seq) - 1):
        target, source = _tensor(seq.read_left(k)), _tensor(seq.read_left(k + 1))
        depth = torch.from_numpy(seq.read_depth(k))[None, None]
        depth_next = torch.from_numpy(seq.read_depth(k + 1))[None, None]
        T_k1_k = (torch.linalg.inv(T_w_left[k + 1]) @ T_w_left[k])[None]  # frame-k points -> frame k+1
        errors.append(_temporal_errors(target, source, depth, depth_next, T_k1_k, K, _static_mask(root, k)))
    mean = {key: float(np.mean([e[key] for e in errors])) for key in errors[0]}
    record_property("temporal_error_gt", mean[(1.0, False)])
    record_property("temporal_error_x1.2", mean[(1.2, False)])
    print(
        f"\ntemporal photometric error: GT {mean[(1.0, False)]:.4f}, depth x 1.2 {mean[(1.2, False)]:.4f}; "
        f"without pixels occluded in frame k+1: GT {mean[(1.0, True)]:.4f}, x 1.2 {mean[(1.2, True)]:.4f}"
    )
    # Disocclusions are real (the warp cannot fix them), so the strict check excludes them.
    assert mean[(1.0, True)] < 0.5 * mean[(1.2, True)]
    assert mean[(1.0, False)] < 0.65 * mean[(1.2, False)]


def _render_pair(world, route, k, camera):
    """Left k, right k, left k+1 (views at their frame times) with depth and moving masks."""
    T = stereo_poses(route.T_world_cam0[k], 0.06, 0.54)
    T_next = stereo_poses(route.T_world_cam0[k + 1], 0.06, 0.54)
    rgb, depth, moving = render_views_with_mask(world, T, camera, time=k / FRAME_RATE_HZ)
    rgb1, depth1, moving1 = render_views_with_mask(world, T_next[:1], camera, time=(k + 1) / FRAME_RATE_HZ)
    img = lambda x: render_module.to_uint8(x).astype(np.float32) / 255.0  # noqa: E731  (what the PNGs hold)
    as_image = lambda x: torch.from_numpy(img(x)).permute(2, 0, 1)[None]  # noqa: E731
    as_depth = lambda d: torch.where(torch.isfinite(d) & (d <= 80.0), d, torch.zeros(())).float()[None, None]  # noqa: E731
    T_k1_k = torch.from_numpy(np.linalg.inv(T_next[0]) @ T[0]).float()[None]
    return {"left": as_image(rgb[0]), "right": as_image(rgb[1]), "next": as_image(rgb1[0]),
            "depth": as_depth(depth[0]), "depth_right": depth[1], "depth_next": as_depth(depth1[0]),
            "static": ~moving[0][None, None], "moving": moving[0][None, None], "T_k1_k": T_k1_k}


def _check_exact_gt(frames: dict, camera, temporal: bool = True):
    """Stereo (and temporal) warps with GT depth and pose beat those with depth x 1.2."""
    K = torch.from_numpy(camera.K).float()[None]
    depth, static = frames["depth"], frames["static"]
    errors = {}
    for scale in (1.0, 1.2):
        disparity = depth_to_disparity(torch.where(depth > 0, depth * scale, 1e6), torch.tensor([camera.fx]),
                                       torch.tensor([0.54]))
        warped, inside = warp_stereo(frames["right"], disparity, target_is_left=True)
        errors[scale] = _mean_error(warped, frames["left"], inside & (depth > 0) & static)
    assert errors[1.0] < 0.5 * errors[1.2] and errors[1.0] < 0.025, errors
    if temporal:
        moved = _temporal_errors(frames["left"], frames["next"], depth, frames["depth_next"], frames["T_k1_k"], K,
                                 static)
        assert moved[(1.0, True)] < 0.5 * moved[(1.2, True)], moved


def test_exact_gt_holds_on_a_turning_frame(city):
    """In a corner (>= 2 degrees per frame) the GT pose warps far better than the same motion
    with the turn negated or removed, and the GT depth beats a wrong one in stereo."""
    world, route = city
    yaw = relative_motion(route.kitti_poses())["yaw_deg"]
    k = int(np.argmax(np.abs(yaw)))
    assert abs(yaw[k]) >= 2.0  # a 90-degree corner
    camera = synth_camera(*SIZE)
    frames = _render_pair(world, route, k, camera)
    K = torch.from_numpy(camera.K).float()[None]
    angles = matrix_to_pose_vec(frames["T_k1_k"])  # (tx, ty, tz, rx, ry, rz); ry is the yaw
    errors = {}
    for name, factor in (("gt", 1.0), ("negated", -1.0), ("no turn", 0.0)):
        pose = angles.clone()
        pose[:, 4] *= factor
        errors[name] = _temporal_errors(frames["left"], frames["next"], frames["depth"], frames["depth_next"],
                                        pose_vec_to_matrix(pose), K, frames["static"])[(1.0, True)]
    print(f"\ntemporal error in a {yaw[k]:.1f} deg/frame turn: {errors}")
    assert errors["gt"] < 0.015
    assert errors["gt"] < 0.5 * errors["no turn"] and errors["no turn"] < errors["negated"]
    _check_exact_gt(frames, camera, temporal=False)


def test_exact_gt_holds_on_a_slope(city):
    world, route = city
    xy, heading = route.T_world_cam0[:, :2, 3], route.heading
    grade = (world.terrain.gradient(xy) * np.stack([np.cos(heading), np.sin(heading)], 1)).sum(1)
    moving = route.speed_mps > 3.0
    k = int(np.argmax(np.where(moving[:-1], np.abs(grade[:-1]), 0.0)))
    assert abs(grade[k]) > 0.02  # a 2 % grade or more: the road climbs or descends
    pitch = relative_motion(route.kitti_poses())["pitch_deg"]
    assert np.abs(pitch).max() > 0.2  # and the camera pitches with it
    camera = synth_camera(*SIZE)
    _check_exact_gt(_render_pair(world, route, k, camera), camera)


def _car_ahead_frame(world, route, near=6.0, far=16.0) -> int:
    """A frame where a moving car is a few metres in front of the camera."""
    for k in range(len(route) - 1):
        T = route.T_world_cam0[k]
        for _, xy, _ in world.traffic.states(k / FRAME_RATE_HZ):
            rel = xy - T[:2, 3]
            if near < np.linalg.norm(rel) < far and rel @ T[:2, 2] > 0.9 * np.linalg.norm(rel):
                return k
    raise AssertionError("no moving car comes close in front of the camera")


def test_moving_object_mask_is_exact(city):
    world, route = city
    k = _car_ahead_frame(world, route)
    camera = synth_camera(208, 64)
    T = route.T_world_cam0[k]
    t = k / FRAME_RATE_HZ
    _, depth, moving = render_views_with_mask(world, T, camera, time=t)
    assert int(moving.sum()) > 100
    # Without the traffic, only the masked pixels change, and all of them do (a car is gone).
    _, depth_empty, moving_empty = render_views_with_mask(dataclasses.replace(world, traffic=Traffic.none()), T,
                                                          camera, time=t)
    assert not bool(moving_empty.any())
    # (Up to float32 rounding: the terrain's root finder runs on other batches of rays.)
    same = torch.isclose(depth, depth_empty, rtol=1e-6, atol=0.0) | (torch.isinf(depth) & torch.isinf(depth_empty))
    assert bool(same[~moving].all())
    assert bool((depth_empty[moving] > depth[moving] * 1.01).all())


def test_masked_temporal_warp_is_exact_and_moving_cars_are_not(city):
    world, route = city
    k = _car_ahead_frame(world, route)
    camera = synth_camera(*SIZE)
    frames = _render_pair(world, route, k, camera)
    K = torch.from_numpy(camera.K).float()[None]
    depth, static, moving = frames["depth"], frames["static"], frames["moving"]
    masked = _temporal_errors(frames["left"], frames["next"], depth, frames["depth_next"], frames["T_k1_k"], K, static)
    on_car = _temporal_errors(frames["left"], frames["next"], depth, frames["depth_next"], frames["T_k1_k"], K, moving)
    print(f"\ntemporal warp error with GT: static pixels {masked[(1.0, True)]:.4f}, moving car {on_car[(1.0, False)]:.4f}")
    assert masked[(1.0, True)] < 0.5 * masked[(1.2, True)]
    assert on_car[(1.0, False)] > 3.0 * masked[(1.0, True)]  # the static-scene warp cannot explain a moving car


def test_depth_is_exact_z_depth_of_a_known_box():
    """A box face 10 m ahead and a flat ground: every pixel's depth is known in closed form."""
    world, _ = build_world(0, "00", 2, populate=False)
    app = np.zeros((1, 12))
    app[0, 0] = Material.PLASTER
    app[0, 1:4] = 0.5
    app[0, 7:11] = (3.0, 2.5, 1.2, 1.5)
    box = np.array([[0.0, 35.0, 0.0, 20.0, 5.0, -0.3, 15.0, 0.0]])  # front face y = 30, facing south
    prims = Primitives(box, np.zeros((0, 6)), np.zeros((0, 4)), app)
    world = dataclasses.replace(world, primitives=prims, terrain=Terrain.flat(), traffic=Traffic.none())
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


def test_terrain_intersection_is_exact():
    # A plane of known slope: the hit has a closed form.
    slope = np.array([0.05, -0.03])
    plane = terrain_tensors(Terrain.flat(slope))
    rng = np.random.default_rng(0)
    origin = np.array([[120.0, -40.0, 0.0]])
    origin[0, 2] = origin[0, :2] @ slope + 1.7
    elevation, azimuth = rng.uniform(-0.5, 0.0, 500), rng.uniform(0.0, 2 * np.pi, 500)
    d = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], 1)
    t = intersect_terrain(plane, origin, torch.from_numpy(d.astype(np.float32)), torch.full((500,), 1e4)).double().numpy()
    expected = (origin[0, 2] - origin[0, :2] @ slope) / (d[:, :2] @ slope - d[:, 2])
    expected = np.where(expected > 0, expected, np.inf)
    finite = np.isfinite(expected) & (expected < 1e4)
    assert np.array_equal(np.isfinite(t), finite)
    np.testing.assert_allclose(t[finite], expected[finite], rtol=2e-6)

    # Rolling hills: the first root, against a float64 brute force (fine steps, then bisection).
    hills = make_terrain(np.random.default_rng(1), 0.08)
    tt = terrain_tensors(hills)
    origin = np.array([[-300.0, 450.0, 0.0]])
    origin[0, 2] = hills.height(origin[0, :2]) + 1.65
    n = 120
    elevation, azimuth = rng.uniform(-0.25, 0.02, n), rng.uniform(0.0, 2 * np.pi, n)
    d = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], 1)
    t = intersect_terrain(tt, origin, torch.from_numpy(d.astype(np.float32)), torch.full((n,), 300.0)).double().numpy()
    steps = np.linspace(0.0, 300.0, 60001)
    for i in range(n):
        p = origin[0] + steps[:, None] * d[i]
        below = np.nonzero(p[:, 2] <= hills.height(p[:, :2]))[0]
        if len(below) == 0:
            assert np.isinf(t[i]), (i, t[i])
            continue
        a, b = steps[below[0] - 1], steps[below[0]]
        for _ in range(50):
            m = 0.5 * (a + b)
            pm = origin[0] + m * d[i]
            a, b = (m, b) if pm[2] > hills.height(pm[:2]) else (a, m)
        assert t[i] == pytest.approx(a, rel=1e-5), i


def test_yawed_box_intersection_matches_brute_force():
    world, _ = build_world(0, "00", 2, populate=False)
    yaw = 0.6
    box = np.array([[40.0, 25.0, yaw, 6.0, 2.5, -0.3, 7.0, 0.0]])
    app = np.zeros((1, 12))
    app[0, 0] = Material.BRICK
    world = dataclasses.replace(world, primitives=Primitives(box, np.zeros((0, 6)), np.zeros((0, 4)), app),
                                terrain=Terrain.flat((0.0, 0.0)), traffic=Traffic.none())
    origin = np.array([20.0, 10.0, 1.7])
    rng = np.random.default_rng(2)
    target = box[0, :2] + rng.uniform(-8, 8, (300, 2))
    d = np.concatenate([target - origin[:2], rng.uniform(-2.0, 6.0, (300, 1)) - origin[2]], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > -0.05]  # rays that would hit the flat ground first are not about the box
    dist = cast_rays(world, origin, d)
    steps = np.arange(0.0, 60.0, 0.002)
    c, s = np.cos(yaw), np.sin(yaw)
    for i in range(len(d)):
        p = origin + steps[:, None] * d[i]
        lx = (p[:, 0] - box[0, 0]) * c + (p[:, 1] - box[0, 1]) * s
        ly = -(p[:, 0] - box[0, 0]) * s + (p[:, 1] - box[0, 1]) * c
        inside = (np.abs(lx) <= 6.0) & (np.abs(ly) <= 2.5) & (p[:, 2] >= -0.3) & (p[:, 2] <= 7.0)
        first = np.nonzero(inside)[0]
        ground = -origin[2] / d[i, 2] if d[i, 2] < 0 else np.inf
        if ground * np.hypot(d[i, 0], d[i, 1]) > TERRAIN_RANGE_M:
            ground = np.inf  # the ground is not seen that far
        expected = min(steps[first[0]] if len(first) else np.inf, ground)
        if np.isinf(expected):
            assert np.isinf(dist[i]) or dist[i] > 59.9
        else:
            assert abs(dist[i] - expected) <= 0.0025, (i, dist[i], expected)


def test_cast_rays_agrees_with_rendered_depth(city):
    world, route = city
    k = _car_ahead_frame(world, route)  # with a moving car in view
    camera = synth_camera(208, 64)
    T = route.T_world_cam0[k]
    _, depth, _ = render_views_with_mask(world, T, camera, time=k / FRAME_RATE_HZ)
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    dist = cast_rays(world, T[:3, 3], rays @ T[:3, :3].T, time=k / FRAME_RATE_HZ)
    expected = depth.numpy().reshape(-1).astype(np.float64) * np.linalg.norm(rays, axis=1)
    both = np.isfinite(expected) & np.isfinite(dist)
    assert (np.isfinite(expected) == np.isfinite(dist)).mean() > 0.999  # silhouettes may differ in float32
    relative = np.abs(dist[both] - expected[both]) / expected[both]
    # Float32 rays: a grazing surface turns a 1e-7 change of direction into ~1e-4 of distance.
    assert (relative < 1e-4).mean() > 0.999 and np.median(relative) < 1e-6


def test_binning_is_conservative(monkeypatch):
    """Intersecting every nearby primitive with every tile gives exactly the same images."""
    world, route = build_world(1, "05", 30)
    camera = synth_camera(104, 32)
    T = stereo_poses(route.T_world_cam0[20], 0.06, 0.54)
    rgb, depth = render_views(world, T, camera, time=2.0)

    def every_tile(bounds, corners, R, c, cam, tiles_x):  # same distance culling, no screen-space binning
        n_tiles = tiles_x * -(-cam.height // render_module.TILE)
        gap = np.maximum(np.maximum(bounds[:, :3] - c, c - bounds[:, 3:]), 0.0)
        near = np.nonzero(np.linalg.norm(gap, axis=1) <= render_module.CULL_DISTANCE_M)[0]
        return np.repeat(near, n_tiles), np.tile(np.arange(n_tiles), len(near))

    monkeypatch.setattr(render_module, "_bin_pairs", every_tile)
    rgb_all, depth_all = render_views(world, T, camera, time=2.0)
    both_sky = torch.isinf(depth) & torch.isinf(depth_all)
    assert bool(((depth == depth_all) | both_sky).all())
    assert torch.equal(rgb, rgb_all)
    assert bool(torch.isfinite(rgb).all()) and float(rgb.min()) >= 0.0 and float(rgb.max()) <= 1.0
    assert bool(torch.isinf(depth).any()) and bool((depth[torch.isfinite(depth)] > 0).all())


def test_view_rendered_alone_equals_view_in_a_pair():
    world, route = build_world(0, "02", 10)
    camera = synth_camera(104, 32)
    T = stereo_poses(route.T_world_cam0[5], 0.06, 0.54)
    rgb_pair, depth_pair = render_views(world, T, camera, time=0.5)
    rgb_right, depth_right = render_frame(world, T[1], camera, time=0.5)
    assert np.array_equal(render_module.to_uint8(rgb_pair[1]), rgb_right)
    assert np.array_equal(depth_pair[1].numpy(), depth_right)


# ---------------------------------------------------------------------------------------------
# The world around the route
# ---------------------------------------------------------------------------------------------


def test_objects_never_stand_where_cars_drive(city):
    world, route = city
    prims = world.primitives
    ego = route.T_world_cam0[:, :2, 3]
    lane = SegmentIndex.build([ego], radius=5.0)
    b = prims.boxes
    # Box footprints (corners and edge midpoints), cylinders' axes: clear of the driven path.
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    ax, ay = np.stack([c, s], 1) * b[:, 3:4], np.stack([-s, c], 1) * b[:, 4:5]
    pts = np.concatenate([b[:, :2] + i * ax + j * ay for i in (-1, 0, 1) for j in (-1, 0, 1)])
    assert lane.distance(pts).min() > 1.4
    assert lane.distance(prims.cylinders[:, :2]).min() > 1.9
    # Buildings and walls stand on lots: beyond every road's sidewalk.
    lots = np.isin(prims.appearance[: len(b), 0], [Material.BRICK, Material.PLASTER, Material.PANEL,
                                                    Material.STONE_WALL])
    corners = np.concatenate([b[lots, :2] + i * ax[lots] + j * ay[lots] for i in (-1, 1) for j in (-1, 1)])
    assert world.roads.clearance(corners).min() >= world.roads.lot_inset - 0.1
    # Buildings line the roads, straight or curved: each faces its nearest road's direction.
    index = world.roads.index
    nearest = index.nearest(b[lots, :2] - 0.0)
    segment = nearest["segment"][nearest["segment"] >= 0]
    direction = index.b[segment] - index.a[segment]
    road_yaw = np.arctan2(direction[:, 1], direction[:, 0])
    misalignment = np.abs(np.sin(2 * (b[lots, 2][nearest["segment"] >= 0] - road_yaw)))  # parallel or crossing
    assert len(segment) > 20 and np.median(misalignment) < 1e-6 and (misalignment < 0.1).mean() > 0.85
    # And everything stands on the terrain: ground levels (z_ref) at or below it, tops above it.
    ground = world.terrain.height(b[:, :2])
    assert np.all(b[:, 7] <= ground + 0.01) and np.all(b[:, 6] > ground)
    assert np.all(b[lots, 5] <= ground[lots] - 0.2)  # buildings and walls are buried a little


def test_traffic_moves_and_never_collides(city):
    world, route = city
    assert len(world.traffic) >= 2
    kinds = {v.kind for v in world.traffic.vehicles}
    assert "oncoming" in kinds
    times = np.arange(len(route)) / FRAME_RATE_HZ
    moved = 0.0
    for t in times[::5]:
        states = world.traffic.states(t)
        camera = route.T_world_cam0[int(round(t * FRAME_RATE_HZ)), :2, 3]
        for i, (_, xy, _) in enumerate(states):
            assert np.linalg.norm(xy - camera) > 2.0
            for _, other, _ in states[i + 1 :]:
                assert np.linalg.norm(xy - other) > 2.0
        later = {id(v): xy for v, xy, _ in world.traffic.states(t + 0.5)}
        moved = max([moved] + [np.linalg.norm(later[id(v)] - xy) for v, xy, _ in states if id(v) in later])
    assert moved > 2.0  # at least one car drives 4 m/s or more
    assert not has_traffic(3, "01") and len(build_world(3, "01", 30)[0].traffic) == 0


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
        mask = read_image(root / "sequences" / "00" / "dynamic_2" / f"{k:06d}.png", grayscale=True)
        assert mask.shape == (SIZE[1], SIZE[0]) and set(np.unique(mask)) <= {0, 255}
    manifest = read_manifest(root)
    assert manifest["sequences"] == ["00"] and manifest["frames"] == {"00": FRAMES}
    assert (manifest["width"], manifest["height"]) == SIZE and manifest["seed"] == 3
    assert manifest["train_sequences"] == ["00"] and manifest["test_sequences"] == []
    assert manifest["dynamic_png"] == {"camera": 2, "folder": "dynamic_2", "moving": 255, "static": 0}
    info = manifest["sequence_info"]["00"]
    assert info["moving_vehicles"] >= 1 and sum(info["profile_frames"].values()) == FRAMES
    assert summary["frames"] == {"00": FRAMES} and summary["frames_per_second"] > 0


def test_depth_png_holds_the_rendered_depth(dataset):
    root, _ = dataset
    world, route = build_world(3, "00", FRAMES)
    camera = synth_camera(*SIZE)
    k = 2
    _, _, depth = render_module.render_stereo(world, route.T_world_cam0[k], camera, time=k / FRAME_RATE_HZ)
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
    assert a.keys() == b.keys() and len(a) == 1 + 2 * (3 + 4 * 2)  # manifest; per seq calib, times, poses, 8 PNGs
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
    assert sorted(manifest["sequence_info"]) == ["00", "01", "09"]
    with pytest.raises(ConfigError, match="other settings|seed"):
        synthesize(tmp_path, sequences=["09"], frames=2, **{**small, "seed": 5})
    synthesize(tmp_path, sequences=["00", "01", "09"], frames=2, **{**small, "seed": 5})  # rewrites all: fine
    assert read_manifest(tmp_path)["seed"] == 5


def test_rerun_with_fewer_frames_leaves_no_stale_frames(tmp_path):
    synthesize(tmp_path, sequences=["01"], frames=3, size=(32, 16), progress=False)
    synthesize(tmp_path, sequences=["01"], frames=2, size=(32, 16), progress=False)
    seq = KittiSequence(tmp_path, "01")
    assert len(seq) == 2 and len(list((tmp_path / "sequences" / "01" / "depth_2").iterdir())) == 2
    assert len(list((tmp_path / "sequences" / "01" / "dynamic_2").iterdir())) == 2


# ---------------------------------------------------------------------------------------------
# Motion: like KITTI (issue 9)
# ---------------------------------------------------------------------------------------------


def _kitti_reference() -> dict:
    if KITTI_POSES.is_dir():
        return motion_statistics([read_poses(KITTI_POSES / f"{i:02d}.txt") for i in range(11)])
    return KITTI_REFERENCE


@pytest.mark.parametrize("seed", [0, 1])
def test_default_training_split_moves_like_kitti(seed):
    poses = [build_route(seed, name, 400).kitti_poses() for name in DEFAULT_TRAIN_SEQUENCES]
    stats = motion_statistics(poses)
    passed = check_criteria(stats, _kitti_reference())
    assert all(passed.values()), {key: round(stats[key], 3) for key, ok in passed.items() if not ok}


@pytest.mark.parametrize("seed", [0, 1])
def test_held_out_split_is_long_and_turns_both_ways(seed):
    for name in DEFAULT_TEST_SEQUENCES:
        poses = build_route(seed, name, 1000).kitti_poses()
        assert relative_motion(poses)["step_m"].sum() >= 1000.0
        heading = headings_deg(poses)
        turns = [heading[b] - heading[a] for a, b in find_turns(poses)]
        assert sum(t > 0 for t in turns) >= 2 and sum(t < 0 for t in turns) >= 2, turns
        assert any(abs(t) > 80 for t in turns)  # real 90-degree corners


def test_route_moves_like_a_car():
    world, route = build_world(0, "00", 1500, populate=False)
    poses = route.kitti_poses()
    motion = relative_motion(poses)
    step = motion["step_m"]
    assert step.max() <= 2.8 and step.max() > 2.2  # up to ~27 m/s on the highway
    assert (step == 0).any()  # waiting at a red light: exactly still
    speed_change = np.diff(step) * FRAME_RATE_HZ**2
    assert speed_change.min() > -2.6 and speed_change.max() < 2.0  # smooth braking and accelerating
    assert np.abs(motion["yaw_deg"]).max() < 5.0  # smooth corners, no instant rotations
    heading = headings_deg(poses)
    turns = [heading[b] - heading[a] for a, b in find_turns(poses)]
    assert any(t > 80 for t in turns) and any(t < -80 for t in turns), turns
    assert any(20 < abs(t) < 70 for t in turns), turns  # and gentler bends

    # Height above the terrain, and the tilt of hills plus a little suspension.
    xy = route.T_world_cam0[:, :2, 3]
    height = route.T_world_cam0[:, 2, 3] - world.terrain.height(xy)
    assert np.all(np.abs(height - CAMERA_HEIGHT_M) < 0.03)
    down = route.T_world_cam0[:, :3, 1]  # camera y axis in the world (z up)
    tilt = np.rad2deg(np.arccos(np.clip(-down[:, 2], -1, 1)))
    assert tilt.max() < 6.0 and tilt.max() > 1.0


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
