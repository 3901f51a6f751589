"""Ground truth of KITTI raw drives from oxts: against pykitti (an independent implementation of the
devkit's chain), against the physical facts of real drive 0001, on synthetic drives with known
answers, on bad input, and through the CLI."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REAL, require
from undeepvo.cli import main
from undeepvo.data.kitti import read_poses
from undeepvo.data.kitti_raw import drive_name, read_raw_calib, read_velo_to_cam
from undeepvo.data.oxts import (
    EARTH_RADIUS_M,
    OXTS_FIELDS,
    camera_trajectory,
    drive_ground_truth,
    imu_poses,
    imu_to_camera,
    mercator_positions,
    read_oxts,
    read_oxts_file,
)
from undeepvo.errors import DataError
from undeepvo.evaluation.odometry import trajectory_distances
from undeepvo.evaluation.turns import headings_deg
from undeepvo.geometry.pose import matrix_to_euler

RAW_ROOT = REAL / "kitti_raw_2011_09_26_drive_0001_sync"
DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_0001_sync"
DRIVE_DIR = RAW_ROOT / DATE / DRIVE

# Camera (x right, y down, z forward) from the oxts IMU (x forward, y left, z up), for synthetic drives.
T_CAM_IMU_AXES = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])


@pytest.fixture(scope="module")
def real_poses() -> np.ndarray:
    return drive_ground_truth(require(RAW_ROOT), DRIVE)


# ---------------------------------------------------------------------------------------------
# pykitti as the oracle
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cam", [2, 3])
def test_trajectory_matches_pykitti_on_drive_0001(cam):
    pykitti = pytest.importorskip("pykitti", reason="pykitti (the test extra) is the oracle of this test")
    dataset = pykitti.raw(str(require(RAW_ROOT)), DATE, "0001")
    T_w_imu = np.stack([packet.T_w_imu for packet in dataset.oxts])
    T_cam_imu = getattr(dataset.calib, f"T_cam{cam}_imu")
    T_w_cam = T_w_imu @ np.linalg.inv(T_cam_imu)
    expected = np.linalg.inv(T_w_cam[0]) @ T_w_cam

    ours = drive_ground_truth(RAW_ROOT, DRIVE, cam=cam)
    assert ours.shape == (108, 4, 4)
    np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-9)
    # And the two halves of the chain on their own.
    np.testing.assert_allclose(imu_poses(read_oxts(DRIVE_DIR)), T_w_imu, rtol=0, atol=1e-9)
    calib = read_raw_calib(RAW_ROOT / DATE)
    T_velo_imu = read_velo_to_cam(RAW_ROOT / DATE / "calib_imu_to_velo.txt")
    np.testing.assert_allclose(imu_to_camera(calib, T_velo_imu, cam), T_cam_imu, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Physical facts of drive 0001 (PROVENANCE.md: 107.0 m, a right bend of 8.3 deg, flat)
# ---------------------------------------------------------------------------------------------


def test_drive_0001_length_heading_and_axes(real_poses):
    assert real_poses.shape == (108, 4, 4)
    np.testing.assert_array_equal(real_poses[0], np.eye(4))
    camera_path = trajectory_distances(real_poses)[-1]
    oxts_path = trajectory_distances(imu_poses(read_oxts(DRIVE_DIR)))[-1]
    assert camera_path == pytest.approx(107.0, abs=0.2)
    assert oxts_path == pytest.approx(107.0, abs=0.2)
    # The camera sits ~1 m from the IMU and turns 8 deg: the two paths differ by centimetres.
    assert camera_path == pytest.approx(oxts_path, abs=0.1)
    steps = np.linalg.norm(np.diff(real_poses[:, :3, 3], axis=0), axis=1)
    assert np.percentile(steps, 50) == pytest.approx(1.05, abs=0.02)

    # A right bend: positive yaw about the camera's down axis, both as heading and as Euler ry.
    heading = headings_deg(real_poses)[-1]
    yaw = np.degrees(matrix_to_euler(torch.from_numpy(real_poses[-1, :3, :3]))[1].item())
    assert heading == pytest.approx(8.3, abs=0.3)
    assert yaw == pytest.approx(8.3, abs=0.3)
    oxts = read_oxts(DRIVE_DIR)
    assert np.degrees(oxts[-1, OXTS_FIELDS.index("yaw")] - oxts[0, OXTS_FIELDS.index("yaw")]) == pytest.approx(
        -8.3, abs=0.3)  # the oxts yaw is counter-clockwise from east: it falls in a right bend

    # Forward is +z; the bend takes the end point to the right (+x); the road is flat (y is down).
    end = real_poses[-1, :3, 3]
    assert end[2] > 0.98 * np.linalg.norm(end)
    assert 5.0 < end[0] < 0.2 * np.linalg.norm(end)
    assert abs(end[1]) < 1.0
    altitude = mercator_positions(oxts)[:, 2]
    assert abs(altitude[-1] - altitude[0]) < 0.1


# ---------------------------------------------------------------------------------------------
# Synthetic drives with known answers
# ---------------------------------------------------------------------------------------------


def _oxts_rows(lat, lon, yaw, alt=110.0) -> np.ndarray:
    """``(N, 30)`` oxts rows with the given lat, lon (deg), yaw (rad); level, other fields zero."""
    lat = np.asarray(lat, dtype=np.float64)
    rows = np.zeros((len(lat), len(OXTS_FIELDS)))
    rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 5] = lat, lon, alt, yaw
    return rows


def _inverse_mercator(east, north, lat0):
    """lat, lon (deg) of Mercator positions with scale cos(lat0): the devkit's mercatorToLatLon."""
    scale = np.cos(np.radians(lat0))
    lon = np.degrees(east / (scale * EARTH_RADIUS_M))
    lat = 360.0 / np.pi * np.arctan(np.exp(north / (scale * EARTH_RADIUS_M))) - 90.0
    return lat, lon


def test_mercator_matches_closed_forms():
    lat0 = 49.0
    lat = np.array([lat0, lat0 + 1e-4, lat0 + 1e-4, -33.9])
    lon = np.array([8.4, 8.4, 8.4 + 1e-4, 151.2])
    positions = mercator_positions(_oxts_rows(lat, lon, 0.0, alt=[110.0, 110.0, 111.5, 3.0]))
    scale = np.cos(np.radians(lat0))
    # ln tan(pi/4 + lat/2) = atanh(sin lat): an independent form of the Mercator northing.
    np.testing.assert_allclose(positions[:, 1], scale * EARTH_RADIUS_M * np.arctanh(np.sin(np.radians(lat))),
                               rtol=1e-12)
    np.testing.assert_allclose(positions[:, 0], scale * EARTH_RADIUS_M * np.radians(lon), rtol=1e-12)
    np.testing.assert_array_equal(positions[:, 2], [110.0, 110.0, 111.5, 3.0])
    # Near lat0 the scale makes metres true: 1e-4 deg of latitude is 11.13 m north, of longitude
    # 11.13 m * cos(49 deg) = 7.30 m east.
    arc = EARTH_RADIUS_M * np.radians(1e-4)
    assert positions[1, 1] - positions[0, 1] == pytest.approx(arc, rel=1e-5)
    assert positions[2, 0] - positions[1, 0] == pytest.approx(arc * scale, rel=1e-9)  # a difference of ~6e5 m
    assert positions[2, 0] - positions[1, 0] == pytest.approx(7.303, abs=1e-3)


def test_straight_drive_north_east_moves_the_camera_along_z_only():
    lat0, lon0, frames = 49.0, 8.4, 20
    scale = np.cos(np.radians(lat0))
    distance = 1.3 * np.arange(frames)
    # Mercator positions along a straight line to the north-east, back to lat and lon.
    east = scale * EARTH_RADIUS_M * np.radians(lon0) + distance * np.cos(np.pi / 4)
    north = scale * EARTH_RADIUS_M * np.arctanh(np.sin(np.radians(lat0))) + distance * np.sin(np.pi / 4)
    lat, lon = _inverse_mercator(east, north, lat0)

    oxts = _oxts_rows(lat, lon, yaw=np.pi / 4)  # heading north-east: 45 deg counter-clockwise from east
    T_w_imu = imu_poses(oxts)
    np.testing.assert_allclose(T_w_imu[:, :3, 3], np.stack(
        [distance * np.cos(np.pi / 4), distance * np.sin(np.pi / 4), np.zeros(frames)], axis=1), atol=1e-6)
    poses = camera_trajectory(T_w_imu, T_CAM_IMU_AXES)
    np.testing.assert_allclose(poses[:, :3, :3], np.broadcast_to(np.eye(3), (frames, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(poses[:, :3, 3], np.stack([0 * distance, 0 * distance, distance], axis=1),
                               atol=1e-6)


def test_right_turn_is_a_positive_camera_yaw():
    frames, rate = 30, np.radians(0.5)
    yaw = np.pi / 2 - rate * np.arange(frames)  # heading north, turning clockwise (right)
    arc = np.cumsum(np.r_[0.0, np.ones(frames - 1)])
    lat, lon = 49.0 + 1e-5 * arc, np.full(frames, 8.4)
    poses = camera_trajectory(imu_poses(_oxts_rows(lat, lon, yaw)), T_CAM_IMU_AXES)
    assert headings_deg(poses)[-1] == pytest.approx(0.5 * (frames - 1), abs=1e-9)
    assert matrix_to_euler(torch.from_numpy(poses[-1, :3, :3]))[1].item() == pytest.approx(
        rate * (frames - 1), abs=1e-12)
    # A level drive: the camera's y axis (down) stays vertical.
    np.testing.assert_allclose(poses[:, :3, 1], np.broadcast_to([0.0, 1.0, 0.0], (frames, 3)), atol=1e-12)


def test_drive_name_accepts_both_forms():
    assert drive_name(DRIVE) == f"{DATE}/{DRIVE}"
    assert drive_name(f"{DATE}/{DRIVE}/") == f"{DATE}/{DRIVE}"


# ---------------------------------------------------------------------------------------------
# Bad input: one DataError naming the file
# ---------------------------------------------------------------------------------------------

FRAMES = 5


@pytest.fixture
def small_drive(tmp_path) -> Path:
    """The first FRAMES oxts files and the calibration of drive 0001 under tmp_path, with empty
    placeholder images (the chain reads only their names). Returns the raw root."""
    require(DRIVE_DIR)
    date_dir = tmp_path / DATE
    drive_dir = date_dir / DRIVE
    (drive_dir / "oxts" / "data").mkdir(parents=True)
    (drive_dir / "image_02" / "data").mkdir(parents=True)
    for path in (RAW_ROOT / DATE).glob("calib_*.txt"):
        shutil.copy(path, date_dir / path.name)
    for path in sorted((DRIVE_DIR / "oxts" / "data").glob("*.txt"))[:FRAMES]:
        shutil.copy(path, drive_dir / "oxts" / "data" / path.name)
        (drive_dir / "image_02" / "data" / f"{path.stem}.png").touch()
    return tmp_path


def _oxts_file(root: Path, frame: int) -> Path:
    return root / DATE / DRIVE / "oxts" / "data" / f"{frame:010d}.txt"


def test_small_drive_reads_as_the_start_of_the_full_drive(small_drive, real_poses):
    np.testing.assert_allclose(drive_ground_truth(small_drive, DRIVE), real_poses[:FRAMES], atol=1e-12)


def test_missing_oxts_folder(small_drive):
    shutil.rmtree(small_drive / DATE / DRIVE / "oxts")
    with pytest.raises(DataError, match="oxts folder not found") as error:
        drive_ground_truth(small_drive, DRIVE)
    assert str(small_drive / DATE / DRIVE / "oxts" / "data") in str(error.value)


def test_empty_oxts_folder(small_drive):
    for path in (small_drive / DATE / DRIVE / "oxts" / "data").iterdir():
        path.unlink()
    with pytest.raises(DataError, match="no oxts files"):
        read_oxts(small_drive / DATE / DRIVE)


def test_line_with_29_fields(small_drive):
    path = _oxts_file(small_drive, 2)
    path.write_text(" ".join(path.read_text().split()[:29]) + "\n")
    with pytest.raises(DataError, match="expected 30 numbers, found 29") as error:
        drive_ground_truth(small_drive, DRIVE)
    assert f"{path}:1" in str(error.value)


@pytest.mark.parametrize("bad", ["nan", "inf", "abc"])
def test_non_finite_or_non_number(small_drive, bad):
    path = _oxts_file(small_drive, 3)
    fields = path.read_text().split()
    fields[5] = bad
    path.write_text(" ".join(fields))
    with pytest.raises(DataError) as error:
        read_oxts_file(path)
    assert f"{path}:1" in str(error.value)


def test_latitude_out_of_range(small_drive):
    path = _oxts_file(small_drive, 1)
    path.write_text("91.0 " + " ".join(path.read_text().split()[1:]))
    with pytest.raises(DataError, match="out of range") as error:
        drive_ground_truth(small_drive, DRIVE)
    assert path.name in str(error.value)


def test_frame_count_differs_from_images(small_drive):
    images = small_drive / DATE / DRIVE / "image_02" / "data"
    (images / f"{FRAMES - 1:010d}.png").unlink()
    with pytest.raises(DataError) as error:
        drive_ground_truth(small_drive, DRIVE)
    message = str(error.value)
    assert str(images) in message and str(small_drive / DATE / DRIVE / "oxts" / "data") in message
    assert f"{FRAMES} oxts files, {FRAMES - 1} images" in message


def test_missing_camera_folder(small_drive):
    with pytest.raises(DataError, match="image_03"):
        drive_ground_truth(small_drive, DRIVE, cam=3)


@pytest.mark.parametrize("name", ["calib_imu_to_velo.txt", "calib_velo_to_cam.txt", "calib_cam_to_cam.txt"])
def test_missing_calib_file(small_drive, name):
    (small_drive / DATE / name).unlink()
    with pytest.raises(DataError, match="calibration file not found") as error:
        drive_ground_truth(small_drive, DRIVE)
    assert str(small_drive / DATE / name) in str(error.value)


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def test_cli_export_poses_writes_the_drive(tmp_path, capsys, real_poses):
    out = tmp_path / "gt" / "0001.txt"
    assert main(["eval", "export-poses", "--data", str(RAW_ROOT), "--drive", DRIVE, "--out", str(out)]) == 0
    assert "108 poses" in capsys.readouterr().out
    lines = out.read_text().splitlines()
    assert len(lines) == 108
    written = read_poses(out)
    np.testing.assert_array_equal(written[0], np.eye(4))
    np.testing.assert_allclose(written, real_poses, rtol=1e-8, atol=1e-12)
    # A rerun replaces its own earlier export; KITTI's own pose files (written with %e) are never overwritten.
    assert main(["eval", "export-poses", "--data", str(RAW_ROOT), "--drive", f"{DATE}/{DRIVE}",
                 "--out", str(out)]) == 0
    kitti_style = tmp_path / "kitti.txt"
    kitti_style.write_text(" ".join(["1.000000e+00", "0.000000e+00", "0.000000e+00", "0.000000e+00"] * 3) + "\n")
    assert main(["eval", "export-poses", "--data", str(RAW_ROOT), "--drive", DRIVE, "--out", str(kitti_style)]) == 2
    assert "--out exists" in capsys.readouterr().err


def test_cli_export_poses_names_a_missing_drive(tmp_path, capsys):
    missing = "2011_09_26_drive_0002_sync"
    assert main(["eval", "export-poses", "--data", str(require(RAW_ROOT)), "--drive", missing,
                 "--out", str(tmp_path / "x.txt")]) == 2
    assert f"{DATE}/{missing}: raw drive folder not found" in capsys.readouterr().err
    assert not (tmp_path / "x.txt").exists()
