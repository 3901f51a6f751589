"""``undeepvo infer`` on a real KITTI raw drive, grayscale frames, and bad real input.

The drive is 2011_09_26_drive_0001 (rectified colour, 1242x375) beside the checkout; the network is
the tiny random fixture, so these tests check that the calibration, the timestamps and the frames
are found and read, never accuracy. Bad-input cases are built in ``tmp_path`` from real files.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import REAL, require
from undeepvo.cli import main
from undeepvo.data.kitti import read_image, read_poses
from undeepvo.data.kitti_raw import read_raw_timestamps_ns, read_velodyne_bin
from undeepvo.errors import DataError
from undeepvo.inference.io import open_source, read_tum

RAW_ROOT = REAL / "kitti_raw_2011_09_26_drive_0001_sync"
DATE = "2011_09_26"
DRIVE = RAW_ROOT / DATE / "2011_09_26_drive_0001_sync"
GREY01 = REAL / "kitti_odometry_01_left_frames000000-000030_niconielsen32" / "image_l"
SCAN = REAL / "kitti_raw_2011_09_26_velodyne_6_frames_SFND" / DATE / "2011_09_26_drive_unknown_sync" / \
    "velodyne_points" / "data" / "0000000000.bin"
FX, CX, CY = 721.5377, 609.5593, 172.854  # P_rect_02 of the 2011_09_26 calibration
WIDTH, HEIGHT = 1242, 375
TRAIN_FX = 37.0  # the tiny checkpoint's focal length at its 64x32 network size


def infer(source, checkpoint, out, *extra) -> int:
    return main(["infer", str(source), "--checkpoint", str(checkpoint), "--out", str(out), "--no-progress", *extra])


def raw_copy(root: Path, frames=(0, 1, 2), camera: int = 2, mode: str | None = None, calib_drop: str | None = None) -> Path:
    """``root/DATE/DRIVE`` holding real frames of drive 0001 as camera ``camera`` (converted to PIL ``mode``
    when given), the real timestamps and calibration (without the line starting ``calib_drop``)."""
    require(DRIVE)
    date_dir = root / DATE
    data = date_dir / DRIVE.name / f"image_0{camera}" / "data"
    data.mkdir(parents=True)
    for k in frames:
        source = DRIVE / "image_02" / "data" / f"{k:010d}.png"
        if mode is None:
            (data / source.name).write_bytes(source.read_bytes())
        else:
            Image.open(source).convert(mode).save(data / source.name)
    (data.parent / "timestamps.txt").write_bytes((DRIVE / "image_02" / "timestamps.txt").read_bytes())
    lines = (DRIVE.parent / "calib_cam_to_cam.txt").read_text().splitlines(keepends=True)
    (date_dir / "calib_cam_to_cam.txt").write_text("".join(l for l in lines if not (calib_drop and l.startswith(calib_drop))))
    return date_dir / DRIVE.name


def outputs(out: Path) -> tuple[dict, np.ndarray, list[np.ndarray]]:
    info = json.loads((out / "infer.json").read_text())
    return info, read_poses(out / "poses.txt"), [np.load(p) for p in sorted((out / "depth").glob("*.npy"))]


# ---------------------------------------------------------------------------------------------
# The raw drive
# ---------------------------------------------------------------------------------------------


def test_infer_on_five_real_frames_finds_the_raw_calibration_and_timestamps(tmp_path, tiny_checkpoint, capsys):
    require(DRIVE)
    assert infer(DRIVE, tiny_checkpoint, tmp_path / "out", "--max-frames", "5") == 0
    assert "note:" not in capsys.readouterr().out  # colour frames: nothing to say
    info, poses, depths = outputs(tmp_path / "out")
    assert info["source_kind"] == "kitti_raw" and info["frames"] == 5 and info["grayscale"] is False
    assert info["calib"] == str(DRIVE.parent / "calib_cam_to_cam.txt")
    assert info["intrinsics_from"] == f"{DRIVE.parent / 'calib_cam_to_cam.txt'} P_rect_02"
    cam = info["intrinsics"]
    assert (cam["width"], cam["height"]) == (WIDTH, HEIGHT)
    assert (cam["fx"], cam["fy"], cam["cx"], cam["cy"]) == pytest.approx((FX, FX, CX, CY))
    # The network sees the frames at 64x32: P_rect_02's focal length rescaled to that width.
    assert info["focal_scale"] == pytest.approx(FX * 64 / WIDTH / TRAIN_FX, rel=1e-6)
    # cam2 sits 6 cm left of cam0 (P_rect_02[0, 3] = 44.857 px at fx 721.5). A raw drive's poses.txt stays in
    # cam2's own frame, the frame of its GT from the oxts (`eval export-poses`), which the plot draws.
    assert info["pose_frame"] == "camera" and info["T_cam0_camera"][0][3] == pytest.approx(-0.0598, abs=1e-4)
    assert info["ground_truth"] == f"{DRIVE / 'oxts'} (camera 2)"

    assert poses.shape == (5, 4, 4) and np.all(np.isfinite(poses))
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    assert len(depths) == 5
    for depth in depths:
        assert depth.shape == (HEIGHT, WIDTH) and np.all(np.isfinite(depth)) and np.all(depth > 0)

    stamps = read_raw_timestamps_ns(DRIVE / "image_02" / "timestamps.txt")[:5]
    times, tum_poses = read_tum(tmp_path / "out" / "poses_tum.txt")
    assert info["timestamps_from"] == str(DRIVE / "image_02" / "timestamps.txt")
    np.testing.assert_allclose(times, (stamps - stamps[0]) / 1e9, atol=1e-6)  # written with 6 decimals
    assert times[1] == pytest.approx(0.103123, abs=1e-6)  # 13:02:26.064785152 - 13:02:25.961661696
    np.testing.assert_allclose(tum_poses[:, :3, 3], poses[:, :3, 3], atol=1e-8)


def test_the_drive_folder_its_camera_folder_and_its_data_folder_give_the_same_result(tmp_path, tiny_checkpoint):
    require(DRIVE)
    results = {}
    for name, source in (("drive", DRIVE), ("camera", DRIVE / "image_02"), ("data", DRIVE / "image_02" / "data")):
        assert infer(source, tiny_checkpoint, tmp_path / name, "--max-frames", "3") == 0
        results[name] = outputs(tmp_path / name)
    reference_info, reference_poses, reference_depths = results["drive"]
    for name in ("camera", "data"):
        info, poses, depths = results[name]
        for key in ("source_kind", "calib", "intrinsics", "T_cam0_camera", "timestamps_from", "frames"):
            assert info[key] == reference_info[key], (name, key)
        np.testing.assert_array_equal(poses, reference_poses)
        assert len(depths) == 3
        for depth, reference in zip(depths, reference_depths):
            np.testing.assert_array_equal(depth, reference)


def test_intrinsics_override_the_raw_calibration_but_keep_its_rig(tmp_path, tiny_checkpoint):
    require(DRIVE)
    assert infer(DRIVE, tiny_checkpoint, tmp_path / "out", "--max-frames", "2", "--no-depth",
                 "--intrinsics", "700,701,600,180") == 0
    info = json.loads((tmp_path / "out" / "infer.json").read_text())
    cam = info["intrinsics"]
    assert (cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["width"]) == (700, 701, 600, 180, WIDTH)
    assert info["intrinsics_from"] == "--intrinsics"
    # The camera's place in the rig still comes from the drive's calibration.
    assert info["calib"] == str(DRIVE.parent / "calib_cam_to_cam.txt") and info["pose_frame"] == "camera"
    assert info["T_cam0_camera"][0][3] == pytest.approx(-0.0598, abs=1e-4)


def test_calib_takes_a_raw_calibration_file_for_a_plain_folder(tmp_path, tiny_checkpoint):
    folder = raw_copy(tmp_path / "raw", frames=(0, 1)) / "image_02" / "data"
    plain = tmp_path / "frames"
    folder.rename(plain)  # no raw layout around it: only --calib says where the calibration is
    calib = tmp_path / "raw" / DATE / "calib_cam_to_cam.txt"
    assert infer(plain, tiny_checkpoint, tmp_path / "out", "--no-depth", "--calib", str(calib)) == 0
    info = json.loads((tmp_path / "out" / "infer.json").read_text())
    assert info["source_kind"] == "folder" and info["intrinsics_from"] == f"{calib} P_rect_02"
    assert info["intrinsics"]["fx"] == pytest.approx(FX) and info["pose_frame"] == "cam0"


def test_a_camera_folder_must_match_camera(tmp_path, tiny_checkpoint, capsys):
    require(DRIVE)
    assert infer(DRIVE / "image_03", tiny_checkpoint, tmp_path / "out") == 2
    assert "raw camera 3's folder (image_03) but --camera is 2; pass --camera 3" in capsys.readouterr().err
    assert infer(DRIVE, tiny_checkpoint, tmp_path / "out", "--camera", "0") == 2
    assert "image_00: not found; this KITTI raw drive has image_02, image_03" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_raw_timestamps_follow_the_frame_numbers_of_a_partial_copy(tmp_path):
    drive = raw_copy(tmp_path, frames=(10, 11, 12))
    stamps = read_raw_timestamps_ns(DRIVE / "image_02" / "timestamps.txt")
    source = open_source(drive)
    np.testing.assert_allclose(source.times, (stamps[10:13] - stamps[10]) / 1e9, rtol=0, atol=1e-12)
    lines = (drive / "image_02" / "timestamps.txt").read_text().splitlines()
    (drive / "image_02" / "timestamps.txt").write_text("\n".join(lines[:11]) + "\n")
    with pytest.raises(DataError, match=r"image_02/timestamps.txt: 11 timestamps, but frame 0000000012 needs line 13"):
        open_source(drive)


# ---------------------------------------------------------------------------------------------
# Grayscale frames
# ---------------------------------------------------------------------------------------------


def test_grayscale_odometry_frames_run_with_one_note(tmp_path, tiny_checkpoint, capsys):
    require(GREY01)
    assert Image.open(GREY01 / "000000.png").mode == "L"
    assert infer(GREY01, tiny_checkpoint, tmp_path / "out", "--max-frames", "5", "--calib",
                 str(GREY01.parent / "calib.txt"), "--camera", "0") == 0
    printed = capsys.readouterr().out
    assert printed.count("note: grayscale images: the channel is repeated to RGB") == 1
    info, poses, depths = outputs(tmp_path / "out")
    assert info["grayscale"] is True and len(info["notes"]) == 1 and "trained on colour" in info["notes"][0]
    assert poses.shape == (5, 4, 4) and np.all(np.isfinite(poses))
    assert len(depths) == 5 and depths[0].shape == (376, 1241) and np.all(depths[0] > 0)


def test_grey_raw_camera_reads_its_own_calibration_row(tmp_path, tiny_checkpoint, capsys):
    drive = raw_copy(tmp_path, camera=0, mode="L")
    assert infer(drive, tiny_checkpoint, tmp_path / "out", "--camera", "0", "--no-depth") == 0
    assert "note: grayscale images" in capsys.readouterr().out
    info = json.loads((tmp_path / "out" / "infer.json").read_text())
    assert info["grayscale"] is True and info["intrinsics_from"].endswith("calib_cam_to_cam.txt P_rect_00")
    assert info["T_cam0_camera"] == np.eye(4).tolist()  # cam0 is the rig's origin


# ---------------------------------------------------------------------------------------------
# Bad real input
# ---------------------------------------------------------------------------------------------


def test_a_folder_that_mixes_sizes_names_the_odd_file(tmp_path, tiny_checkpoint, capsys):
    drive = raw_copy(tmp_path)
    odd = drive / "image_02" / "data" / "0000000001.png"
    Image.open(odd).resize((621, 188)).save(odd)
    assert infer(drive, tiny_checkpoint, tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert f"{odd}: image size 621x188 differs from 0000000000.png (1242x375)" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_a_truncated_png_names_the_file(tmp_path, tiny_checkpoint, capsys):
    drive = raw_copy(tmp_path)
    cut = drive / "image_02" / "data" / "0000000002.png"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    with pytest.raises(DataError, match=f"^{cut}: unreadable or corrupt image \\(image file is truncated"):
        read_image(cut)
    # Its header is intact, so the size check passes; reading the frame fails, and no output is left.
    assert infer(drive, tiny_checkpoint, tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert f"{cut}: unreadable or corrupt image" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_a_velodyne_scan_must_be_whole_points(tmp_path):
    scan = require(SCAN).read_bytes()
    whole = tmp_path / "whole.bin"
    whole.write_bytes(scan[: 16 * 1000])
    np.testing.assert_array_equal(read_velodyne_bin(whole), read_velodyne_bin(SCAN)[:1000])
    # 16017 bytes are 4004 whole float32 and one byte: np.fromfile would give 1001 points and drop the byte.
    for size in (17, 16 * 1000 + 17, 16 * 1000 + 4):
        cut = tmp_path / f"cut{size}.bin"
        cut.write_bytes(scan[:size])
        with pytest.raises(DataError, match=f"^{cut}: {size} bytes is not a multiple of 16 \\(one point is 4 float32"):
            read_velodyne_bin(cut)


def test_a_calibration_without_p_rect_02_names_the_file_and_the_line(tmp_path, tiny_checkpoint, capsys):
    drive = raw_copy(tmp_path, calib_drop="P_rect_02:")
    calib = drive.parent / "calib_cam_to_cam.txt"
    assert "P_rect_03:" in calib.read_text() and "P_rect_02:" not in calib.read_text()
    for extra in ((), ("--intrinsics", "700,700,600,180")):  # the rig's extrinsics need the row too
        assert infer(drive, tiny_checkpoint, tmp_path / "out", *extra) == 2
        err = capsys.readouterr().err
        assert f"{calib}: no P_rect_02 line" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
