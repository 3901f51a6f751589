"""Velodyne depth GT: the projection conventions, the synthetic HDL-64E-like lidar, the exported GT of a
split, and ``eval depth --split`` end to end on a synthetic raw drive."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import KITTI, require
from undeepvo.cli import main
from undeepvo.data.kitti_raw import RawDrive, read_raw_calib, read_split, write_cam_to_cam, write_velo_to_cam
from undeepvo.evaluation.depth import load_depth_frames
from undeepvo.evaluation.velodyne import annotated_depth_path, project_velodyne, scatter_nearest, velodyne_depth
from undeepvo.errors import DataError
from undeepvo.synth.lidar import hdl64_pattern, scan
from undeepvo.synth.raw_writer import T_RECT0_VELO, raw_calibration
from undeepvo.synth.writer import CAMERA_CENTRES_X, synth_camera

# KITTI cam0 looking along world +x from 1.65 m: columns are the camera's x (right), y (down), z (forward).
R_WORLD_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CAMERA_HEIGHT = 1.65
WALL_X = 23.0


def analytic_cast(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Ground z = 0 and a wall x = WALL_X with a box-shaped notch (a depth edge); +inf on a miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(directions[:, 2] < 0, -origins[:, 2] / directions[:, 2], np.inf)
        t_wall = np.where(directions[:, 0] > 0, (WALL_X - origins[:, 0]) / directions[:, 0], np.inf)
        t_box = np.where(directions[:, 0] > 0, (WALL_X - 8.0 - origins[:, 0]) / directions[:, 0], np.inf)
    hit_box = origins[:, 1] + t_box * directions[:, 1]
    t_box = np.where((np.abs(hit_box) < 1.5) & (origins[:, 2] + t_box * directions[:, 2] < 2.5), t_box, np.inf)
    return np.minimum(np.minimum(t_ground, t_wall), t_box)


def camera_depth(camera, T_world_cam: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """z-depth of camera rays through pixel positions ``(u, v)`` (any shape), cast analytically."""
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1).reshape(-1, 3)
    t = analytic_cast(np.broadcast_to(T_world_cam[:3, 3], rays.shape).copy(), rays @ T_world_cam[:3, :3].T)
    return t.reshape(u.shape)  # rays have camera z = 1, so the ray parameter is the z-depth


def gt_agreement(gt: np.ndarray, centres: np.ndarray, corners: np.ndarray, tol: float = 0.01):
    """Where the sparse ``gt`` ``(H, W)`` agrees with a true depth map within ``tol``.

    Rounding a point to its pixel moves it by up to half a pixel, and across a pixel the true depth
    changes (by ~2 % on the ground near the horizon at 416x128), so each hit is checked two ways: against
    the depth at the pixel centre (``centres`` ``(H, W)``), and against the range of the depth over the
    pixel, from its centre and four corners (``corners`` ``(H + 1, W + 1)``).

    Returns:
        ``(centre_ok, pixel_ok, hits)``: bool arrays over the hit pixels and their number.
    """
    rows, cols = np.nonzero(gt)
    value = gt[rows, cols].astype(np.float64)
    samples = np.stack([centres[rows, cols], corners[rows, cols], corners[rows + 1, cols],
                        corners[rows, cols + 1], corners[rows + 1, cols + 1]])
    centre_ok = np.abs(value - samples[0]) <= tol * samples[0]
    pixel_ok = (value >= samples.min(0) * (1 - tol)) & (value <= samples.max(0) * (1 + tol))
    with np.errstate(invalid="ignore"):  # inf / inf where a point hits the silhouette of an object before the sky
        rel = np.nan_to_num(np.abs(value - samples[0]) / samples[0], nan=np.inf)
    print(f"{len(rows)} hit pixels: median |gt - depth| / depth at the centre {np.median(rel):.2e}; within 1 % of "
          f"the centre {np.mean(centre_ok):.4f}, within 1 % of the pixel's depth range {np.mean(pixel_ok):.4f}")
    return centre_ok, pixel_ok, len(rows)


@pytest.fixture(scope="module")
def synthetic_rig(tmp_path_factory):
    """The synthetic raw calibration written to files and read back, a camera pose and one analytic scan."""
    folder = tmp_path_factory.mktemp("date")
    camera = synth_camera(416, 128)
    cameras, T_cam0_velo = raw_calibration(camera, CAMERA_CENTRES_X)
    write_cam_to_cam(folder / "calib_cam_to_cam.txt", cameras)
    write_velo_to_cam(folder / "calib_velo_to_cam.txt", T_cam0_velo)
    calib = read_raw_calib(folder)
    T_world_cam0 = np.eye(4)
    T_world_cam0[:3, :3], T_world_cam0[:3, 3] = R_WORLD_CAM, [0.0, 0.0, CAMERA_HEIGHT]
    points = scan(analytic_cast, T_world_cam0 @ T_RECT0_VELO, hdl64_pattern(2000))
    T_world_cam2 = T_world_cam0.copy()
    T_world_cam2[:3, 3] += CAMERA_CENTRES_X[2] * T_world_cam0[:3, 0]
    return camera, calib, points, T_world_cam2


def test_calibration_is_not_trivial(synthetic_rig):
    _, calib, _, _ = synthetic_rig
    assert not np.allclose(calib.T_cam0_velo, np.eye(4), atol=0.05)
    assert not np.allclose(calib.R_rect_00, np.eye(4), atol=1e-3)  # the R_rect_00 step of the chain matters
    np.testing.assert_allclose(calib.T_rect0_velo(), T_RECT0_VELO, atol=1e-11)


def test_hdl64_pattern():
    pattern = hdl64_pattern(2000)
    assert pattern.elevations_deg.shape == (64,)
    assert pattern.elevations_deg[0] == 2.0 and pattern.elevations_deg[-1] == -24.8
    assert np.all(np.diff(pattern.elevations_deg) < 0)
    d = pattern.directions
    assert d.shape == (128_000, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    azimuth = np.degrees(np.arctan2(d[:2000, 1], d[:2000, 0])) % 360
    assert azimuth.min() == 0 and azimuth.max() == pytest.approx(359.82)  # a full turn


def test_scan_is_float32_xyzr_in_the_velodyne_frame(synthetic_rig):
    _, _, points, _ = synthetic_rig
    assert points.dtype == np.float32 and points.shape[1] == 4
    assert 0 < points[:, 3].min() and points[:, 3].max() <= 1
    # Ground returns: z = -(sensor height) in a velodyne frame that is nearly level (tilted < 1 deg).
    sensor_height = CAMERA_HEIGHT + 0.08
    ground = points[np.abs(points[:, 2] + sensor_height) < 0.3]
    assert len(ground) > 0.5 * len(points)
    ahead = np.abs(points[:, 1]) < 10
    assert np.all(points[ahead, 0] <= WALL_X + 0.27 + 0.2)  # nothing beyond the wall (0.27 m: the sensor's offset)


def test_exact_gt_matches_the_camera_depth_at_the_hit_pixels(synthetic_rig):
    """Acceptance on an analytic scene: the projected scan agrees with camera rays cast through the same
    pixels, within 1 %: exactly at each point's own sub-pixel position, and at the rounded pixel centre
    everywhere except at depth edges."""
    camera, calib, points, T_world_cam2 = synthetic_rig
    gt = velodyne_depth(calib, points, cam=2, convention="exact")
    assert gt.shape == (128, 416)
    v, u = np.mgrid[0:129, 0:417] - 0.5
    corners = camera_depth(camera, T_world_cam2, u.astype(float), v.astype(float))  # (H + 1, W + 1)
    v, u = np.mgrid[0:128, 0:416]
    centres = camera_depth(camera, T_world_cam2, u.astype(float), v.astype(float))
    centre_ok, pixel_ok, hits = gt_agreement(gt, centres, corners)
    assert hits > 10_000
    assert np.mean(centre_ok) > 0.7  # at pixel centres; the rest is the depth change across a pixel ...
    assert np.mean(pixel_ok) > 0.98  # ... which the point's value lies within (1 %)

    # Each point at its own unrounded projection: the chain velo -> cam0 -> R_rect -> P_rect is exact.
    image = points[:, :3].astype(np.float64) @ calib.velo_to_image(2)[:, :3].T + calib.velo_to_image(2)[:, 3]
    front = image[:, 2] > 0
    u, v, z = image[front, 0] / image[front, 2], image[front, 1] / image[front, 2], image[front, 2]
    inside = (u > -0.5) & (u < 415.5) & (v > -0.5) & (v < 127.5)
    exact = camera_depth(camera, T_world_cam2, u[inside], v[inside])
    visible = np.isfinite(exact) & (np.abs(exact - z[inside]) / exact < 0.01)
    assert visible.mean() > 0.98  # the rest is hidden from the camera (parallax at the notch's edges)
    np.testing.assert_allclose(z[inside][visible], exact[visible], rtol=1e-5)  # float32 storage of the scan


def test_eigen_convention_is_monodepth2s(synthetic_rig):
    """``eigen``: velodyne x kept as depth, x < 0 dropped, pixel round - 1, nearest per pixel, as a
    plain loop over points written from monodepth2's rules; on KITTI's own 2011-10-03 calibration."""
    calib = read_raw_calib(require(KITTI / "calib" / "raw_2011_10_03"))
    rng = np.random.default_rng(1)
    n = 6000
    points = np.c_[rng.uniform(-5, 60, n), rng.uniform(-20, 20, n), rng.uniform(-2, 2, n), rng.random(n)]
    points = np.concatenate([points, points[:500] * [1.0, 1.0, 1.0, 1.0] + [0.01, 0, 0, 0]])  # pixel collisions
    P = calib.velo_to_image(2)
    width, height = calib.camera(2).rect_size
    reference = np.zeros((height, width))
    for x, y, z, _ in points:
        if x < 0:
            continue
        p = P @ np.array([x, y, z, 1.0])
        c, r = int(np.round(p[0] / p[2])) - 1, int(np.round(p[1] / p[2])) - 1
        if 0 <= c < width and 0 <= r < height and (reference[r, c] == 0 or x < reference[r, c]):
            reference[r, c] = x
    depth = velodyne_depth(calib, points.astype(np.float32), 2, "eigen")
    assert depth.shape == (376, 1241) and np.count_nonzero(depth) > 500
    np.testing.assert_allclose(depth, reference, rtol=1e-6)

    # On the synthetic scan: eigen holds the same points one pixel up-left, their velodyne x as depth.
    _, synth_calib, scan_points, _ = synthetic_rig
    eigen = velodyne_depth(synth_calib, scan_points, 2, "eigen")
    exact = velodyne_depth(synth_calib, scan_points, 2, "exact")
    np.testing.assert_array_equal(eigen[:-1, :-1] > 0, exact[1:, 1:] > 0)
    bias = np.median(eigen[:-1, :-1][eigen[:-1, :-1] > 0] - exact[1:, 1:][exact[1:, 1:] > 0])
    assert bias == pytest.approx(0.27, abs=0.05)  # the velodyne sits 0.27 m behind the cameras


def test_scatter_nearest_and_empty_scans():
    depth = scatter_nearest(np.array([0, 0, 1]), np.array([1, 1, 2]), np.array([5.0, 3.0, 7.0]), 2, 3)
    np.testing.assert_array_equal(depth, [[0, 3, 0], [0, 0, 7]])
    assert not project_velodyne(np.zeros((0, 4)), np.eye(3, 4), 10, 5).any()
    with pytest.raises(ValueError, match="convention"):
        project_velodyne(np.zeros((1, 4)), np.eye(3, 4), 10, 5, convention="matlab")


def test_annotated_depth_paths(tmp_path):
    folder = "2011_09_26/2011_09_26_drive_0002_sync"
    target = tmp_path / "val" / "2011_09_26_drive_0002_sync" / "proj_depth" / "groundtruth" / "image_02"
    target.mkdir(parents=True)
    (target / "0000000069.png").touch()
    assert annotated_depth_path(tmp_path, folder, 69) == target / "0000000069.png"
    with pytest.raises(DataError, match="no annotated depth map for .* frame 70; looked for"):
        annotated_depth_path(tmp_path, folder, 70)


@pytest.fixture(scope="module")
def drive_with_analytic_scans(tmp_path_factory, synthetic_rig):
    """A 4-frame synthetic raw drive at 64x32 whose scans are the analytic scene's (mechanics, not values)."""
    from undeepvo.data.kitti_raw import write_velodyne_bin
    from undeepvo.synth.raw_writer import write_raw_drive

    info = write_raw_drive(tmp_path_factory.mktemp("raw"), frames=4, size=(64, 32), lidar=False)
    _, _, points, _ = synthetic_rig
    velo_dir = RawDrive(info["root"], info["drive"]).velodyne_dir
    velo_dir.mkdir(parents=True, exist_ok=True)
    for k in range(4):
        write_velodyne_bin(velo_dir / f"{k:010d}.bin", points[k::4])
    return info


def test_export_gt_and_eval_depth_split_end_to_end(drive_with_analytic_scans, tiny_checkpoint, tmp_path, capsys):
    info = drive_with_analytic_scans
    root, split = info["root"], info["split_dir"]
    gt_file = tmp_path / "gt_depths.npz"
    assert main(["eval", "export-gt", "--split", split, "--data", root, "--out", str(gt_file)]) == 0
    frames = load_depth_frames(gt_file)
    assert frames.names == ["000000", "000001", "000002", "000003"]
    drive = RawDrive(root, info["drive"])
    np.testing.assert_array_equal(frames[2], velodyne_depth(drive.raw_calib, drive.read_velodyne(2), 2, "eigen"))
    assert frames[2].shape == (32, 64) and np.count_nonzero(frames[2]) > 100

    results = []
    for extra in ([], ["--gt", str(gt_file)]):
        out = tmp_path / f"depth{len(extra)}.json"
        assert main(["eval", "depth", "--split", split, "--data", root, "--checkpoint", str(tiny_checkpoint),
                     "--json", str(out), *extra]) == 0
        results.append(json.loads(out.read_text()))
    printed = capsys.readouterr().out
    assert "crop garg" in printed and "no scaling" in printed
    assert results[0]["metrics"] == results[1]["metrics"]  # exported GT == GT computed on the fly
    assert results[0]["crop"] == "garg" and results[0]["num_images"] == 4 and results[0]["max_depth"] == 80.0
    assert not results[0]["scaling"]["median_scaling"]

    # Saved predictions named like the GT frames: the GT itself scores perfectly.
    perfect = {name: np.where(frames[i] > 0, frames[i], 10.0) for i, name in enumerate(frames.names)}
    np.savez(tmp_path / "pred.npz", **perfect)
    for extra in (["--gt", str(gt_file)], []):
        assert main(["eval", "depth", "--split", split, "--data", root, "--pred", str(tmp_path / "pred.npz"),
                     "--json", str(tmp_path / "p.json"), *extra]) == 0
        assert json.loads((tmp_path / "p.json").read_text())["metrics"]["abs_rel"] == 0.0


def test_annotated_source_and_split_errors(drive_with_analytic_scans, tmp_path, capsys):
    info = drive_with_analytic_scans
    out = tmp_path / "annotated.npz"
    assert main(["eval", "export-gt", "--split", info["split_dir"], "--data", info["root"], "--out", str(out),
                 "--source", "annotated"]) == 0
    drive = RawDrive(info["root"], info["drive"])
    np.testing.assert_array_equal(load_depth_frames(out)[1], drive.read_depth(1))  # the written exact depth
    assert main(["eval", "depth", "--split", "eigen", "--data", info["root"], "--pred", str(out)]) == 2
    assert "2011_09_26_drive_0002_sync: raw drive folder not found" in capsys.readouterr().err
    assert main(["eval", "depth", "--split", "eigen", "--pred", str(out)]) == 2
    assert "--split needs --data" in capsys.readouterr().err
    entries = read_split(Path(info["split_dir"]) / "test_files.txt")
    assert len(entries) == 4 and entries[0].side == "l"


def _world_caster_available() -> bool:
    from undeepvo.synth import render

    return hasattr(render, "cast_rays")


@pytest.fixture(scope="module")
def world_drive(tmp_path_factory):
    """2 frames of a synthetic raw drive with scans cast into the synthetic world (416x128, 64 x 1000 rays)."""
    if not _world_caster_available():
        pytest.skip("undeepvo.synth.render.cast_rays is not there yet")
    from undeepvo.synth.raw_writer import write_raw_drive

    return write_raw_drive(tmp_path_factory.mktemp("world"), frames=2, size=(416, 128), azimuth_steps=1000)


def test_world_scan_gt_matches_the_rendered_depth(world_drive):
    """Acceptance: GT projected from the synthetic lidar matches the renderer's depth at the hit pixels
    within 1 % (of the depth range over each pixel; see :func:`gt_agreement`)."""
    from undeepvo.geometry.camera import Camera
    from undeepvo.synth.raw_writer import frame_views
    from undeepvo.synth.render import render_views
    from undeepvo.synth.world import FRAME_RATE_HZ, build_world

    drive = RawDrive(world_drive["root"], world_drive["drive"])
    world, route = build_world(0, "00", 2)
    camera = synth_camera(416, 128)
    # Pixel corners are the pixel centres of a camera one pixel larger, shifted by half a pixel.
    corner_camera = Camera(camera.fx, camera.fy, camera.cx + 0.5, camera.cy + 0.5, 417, 129)
    for k in range(2):
        points = drive.read_velodyne(k)
        assert points.dtype == np.float32 and len(points) > 20_000
        gt = velodyne_depth(drive.raw_calib, points, 2, "exact")
        T_cam2 = frame_views(route.T_world_cam0[k])[2]
        time = k / FRAME_RATE_HZ
        centres = render_views(world, T_cam2, camera, time=time)[1][0].numpy()
        corners = render_views(world, T_cam2, corner_camera, time=time)[1][0].numpy()
        np.testing.assert_allclose(drive.read_depth(k), np.where(centres <= 80, centres, 0), atol=1 / 256)
        centre_ok, pixel_ok, hits = gt_agreement(gt, centres, corners)
        assert hits > 5000 and np.mean(pixel_ok) > 0.98 and np.mean(centre_ok) > 0.7


def test_eval_depth_split_on_the_world_drive(world_drive, tiny_checkpoint, tmp_path):
    """``eval depth --split`` end to end on the drive whose scans come from the synthetic world."""
    out = tmp_path / "eigen.json"
    assert main(["eval", "depth", "--split", world_drive["split_dir"], "--data", world_drive["root"],
                 "--checkpoint", str(tiny_checkpoint), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["num_images"] == 2 and result["crop"] == "garg" and result["valid_pixels"] > 1000
    assert all(np.isfinite(v) for v in result["metrics"].values())


# ---------------------------------------------------------------------------------------------
# Real scans (../shared/data/real, when present)
# ---------------------------------------------------------------------------------------------

REAL_VELODYNE = KITTI.parent / "real" / "kitti_raw_2011_09_26_velodyne_6_frames_SFND"
REAL_VELODYNE_DRIVE = "2011_09_26/2011_09_26_drive_unknown_sync"


def test_a_real_scan_projects_into_its_image_at_road_scene_depths():
    root = require(REAL_VELODYNE)
    calib = read_raw_calib(root / "2011_09_26")
    drive = root / REAL_VELODYNE_DRIVE
    scan_points = np.fromfile(drive / "velodyne_points" / "data" / "0000000030.bin", dtype=np.float32).reshape(-1, 4)
    assert 100_000 < len(scan_points) < 130_000  # an HDL-64E turn
    for convention in ("eigen", "exact"):
        depth = velodyne_depth(calib, scan_points, 2, convention)
        assert depth.shape == (375, 1242)  # S_rect_02
        valid = depth[depth > 0]
        assert 15_000 < len(valid) < 20_000  # about 15 % of the scan is in front, inside the image
        assert 2.5 < valid.min() < 4.0 and 70 < valid.max() < 81  # the nearest truck side, the far street
    # The lidar sees the truck on the right of frame 30 at a few metres: the right third of the image
    # is nearer than the left (the van at ~8 m), a fact of this frame, not of the projection.
    exact = velodyne_depth(calib, scan_points, 2, "exact")
    right, left = exact[:, 900:], exact[:, :300]
    assert np.median(right[right > 0]) < np.median(left[left > 0])


def test_eval_depth_on_the_real_velodyne_frames_end_to_end(tiny_checkpoint, tmp_path, capsys):
    root = require(REAL_VELODYNE)
    listed = tmp_path / "velodyne.txt"
    listed.write_text("".join(f"{REAL_VELODYNE_DRIVE} {k:010d} l\n" for k in (0, 15, 30, 45, 60, 75)))
    out = tmp_path / "velodyne.json"
    assert main(["eval", "depth", "--split", str(listed), "--data", str(root), "--checkpoint", str(tiny_checkpoint),
                 "--crop", "garg", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["num_images"] == 6 and result["crop"] == "garg" and not result["scaling"]["median_scaling"]
    assert result["valid_pixels"] > 6 * 10_000 and np.isfinite(result["metrics"]["abs_rel"])
