"""KITTI raw layout: calib files (against the odometry calib of the same date), timestamps, scans,
drives as training sequences, packaged split lists, and training on a split."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import KITTI, REAL, require
from undeepvo.config import resolve_config
from undeepvo.data.dataset import StereoPairDataset
from undeepvo.data.kitti import read_calib
from undeepvo.data.kitti_raw import (
    RawDrive,
    packaged_split_names,
    read_cam_to_cam,
    read_raw_calib,
    read_raw_timestamps,
    read_raw_timestamps_ns,
    read_split,
    read_velo_to_cam,
    read_velodyne_bin,
    split_file,
    split_sequences,
    write_cam_to_cam,
    write_raw_timestamps,
    write_velo_to_cam,
    write_velodyne_bin,
)
from undeepvo.errors import ConfigError, DataError
from undeepvo.synth.raw_writer import write_raw_drive
from undeepvo.training.trainer import train

RAW_10_03 = KITTI / "calib" / "raw_2011_10_03"
ODOMETRY_00 = KITTI / "calib" / "odometry_seq00-02" / "calib.txt"


@pytest.fixture(scope="module")
def raw_drive(tmp_path_factory) -> dict:
    """A 6-frame synthetic raw drive at 64x32, without scans (test_velodyne covers those)."""
    return write_raw_drive(tmp_path_factory.mktemp("raw"), frames=6, size=(64, 32), lidar=False)


def test_raw_calib_of_2011_10_03_reproduces_the_odometry_calib_of_its_sequences():
    """KITTI's odometry calib.txt of seqs 00-02 (recorded on 2011-10-03) is the raw calib rectified:
    P0..P3 = P_rect_0i and Tr = R_rect_00 T_cam0_velo. An independent oracle for the whole chain."""
    raw = read_raw_calib(require(RAW_10_03))
    odometry = read_calib(require(ODOMETRY_00))
    rectified = raw.rectified()
    for i in range(4):
        np.testing.assert_array_equal(rectified.P[f"P{i}"], odometry.P[f"P{i}"])
    np.testing.assert_allclose(rectified.Tr, odometry.Tr, atol=1e-12)
    assert rectified.baseline(2, 3) == pytest.approx(0.5327, abs=1e-3)
    cam2 = raw.camera(2)
    assert cam2.rect_size == (1241, 376) and cam2.S.tolist() == [1392.0, 512.0]
    np.testing.assert_allclose(cam2.D, [-3.685917e-01, 1.928022e-01, 4.069233e-04, 7.247536e-04, -6.276909e-02])
    np.testing.assert_allclose(cam2.T, [5.954406e-02, -7.675338e-04, 3.582565e-03])
    # velodyne -> image 2 maps the velodyne origin about 0.27 m behind the camera
    assert raw.velo_to_image(2)[2] @ np.array([0, 0, 0, 1.0]) == pytest.approx(-0.2884, abs=1e-3)


def test_calib_and_timestamp_files_round_trip(tmp_path):
    cams = read_cam_to_cam(require(REAL / "kitti_raw_2011_09_26_unrectified_stereo_MySLAM" / "calib_cam_to_cam.txt"))
    write_cam_to_cam(tmp_path / "calib_cam_to_cam.txt", cams)
    again = read_cam_to_cam(tmp_path / "calib_cam_to_cam.txt")
    for i in range(4):
        for name in ("S", "K", "D", "R", "T", "S_rect", "R_rect", "P_rect"):
            np.testing.assert_array_equal(getattr(again[i], name), getattr(cams[i], name))
    T = read_velo_to_cam(require(RAW_10_03) / "calib_velo_to_cam.txt")
    write_velo_to_cam(tmp_path / "calib_velo_to_cam.txt", T)
    np.testing.assert_array_equal(read_velo_to_cam(tmp_path / "calib_velo_to_cam.txt"), T)

    stamps = REAL / "kitti_raw_2011_09_26_unrectified_stereo_MySLAM" / "image_00" / "timestamps.txt"
    ns = read_raw_timestamps_ns(stamps)
    assert len(ns) == 401 and ns[0] == 1317045935500923136  # 2011-09-26 14:05:35.500923136 UTC
    write_raw_timestamps(tmp_path / "t.txt", ns / 1e9)
    assert np.abs(read_raw_timestamps_ns(tmp_path / "t.txt") - ns).max() < 300  # float64 seconds: ~0.2 us
    assert read_raw_timestamps(stamps)[1] - read_raw_timestamps(stamps)[0] == pytest.approx(0.102019, abs=1e-6)


def test_bad_files_name_file_and_line(tmp_path):
    bad = tmp_path / "calib_cam_to_cam.txt"
    bad.write_text("calib_time: 09-Jan-2012 13:57:47\nK_00: 1 2 3\n")
    with pytest.raises(DataError, match=r"calib_cam_to_cam.txt:2: expected 9 numbers"):
        read_cam_to_cam(bad)
    (tmp_path / "velo.txt").write_text("R: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(DataError, match="needs both"):
        read_velo_to_cam(tmp_path / "velo.txt")
    (tmp_path / "t.txt").write_text("2011-09-26 14:05:35.5\nyesterday\n")
    with pytest.raises(DataError, match=r"t.txt:2: not a timestamp"):
        read_raw_timestamps(tmp_path / "t.txt")
    points = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_velodyne_bin(tmp_path / "a.bin", points)
    np.testing.assert_array_equal(read_velodyne_bin(tmp_path / "a.bin"), points)
    (tmp_path / "b.bin").write_bytes(b"\0" * 20)
    with pytest.raises(DataError, match="20 bytes"):
        read_velodyne_bin(tmp_path / "b.bin")
    (tmp_path / "split.txt").write_text("2011_09_26/2011_09_26_drive_0002_sync 69 l\n2011_09_26/x 12 q\n")
    with pytest.raises(DataError, match=r"split.txt:2: expected 'FOLDER FRAME \[l\|r\]'"):
        read_split(tmp_path / "split.txt")


def test_packaged_splits_work_offline():
    assert packaged_split_names() == ["eigen", "eigen_benchmark", "eigen_zhou", "odom"]
    counts = {("eigen", "test"): 697, ("eigen_benchmark", "test"): 652, ("eigen_zhou", "train"): 39810,
              ("eigen_zhou", "val"): 4424, ("odom", "train"): 36671}
    for (name, part), count in counts.items():
        assert len(read_split(split_file(name, part))) == count
    eigen = read_split(split_file("eigen", "test"))
    assert eigen[0].folder == "2011_09_26/2011_09_26_drive_0002_sync" and eigen[0].frame == 69 and eigen[0].side == "l"
    assert len({e.folder for e in eigen}) == 28
    odom = read_split(split_file("odom", "train"))
    assert odom[0].folder == "08" and not odom[0].is_raw
    with pytest.raises(DataError, match="several test lists"):
        split_file("odom", "test")
    with pytest.raises(DataError, match="packaged split"):
        split_file("no_such_split")


def test_package_data_is_in_the_wheel(tmp_path):
    """setuptools package-data: the split lists travel with a built wheel (the package installed anywhere)."""
    project = Path(__file__).resolve().parents[1]
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(tmp_path), str(project)], capture_output=True, text=True)
    if build.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {build.stderr.strip()[-200:]}")
    names = zipfile.ZipFile(next(tmp_path.glob("undeepvo-*.whl"))).namelist()
    for path in ("eigen/test_files.txt", "eigen_zhou/train_files.txt", "odom/val_files.txt", "PROVENANCE.md"):
        assert f"undeepvo/data/splits/{path}" in names


def test_raw_drive_reads_like_an_odometry_sequence(raw_drive):
    drive = RawDrive(raw_drive["root"], raw_drive["drive"])
    assert len(drive) == 6 and (drive.width, drive.height) == (64, 32)
    assert drive.baseline == pytest.approx(0.54) and drive.camera.fx == pytest.approx(0.58 * 64)
    np.testing.assert_allclose(drive.times, np.arange(6) / 10, atol=1e-9)
    assert drive.read_left(0).shape == (32, 64, 3) and drive.poses is None and drive.has_depth()
    assert 0 < drive.read_depth(2).max() <= 80
    grey = RawDrive(raw_drive["root"], raw_drive["drive"], cameras=(0, 1))
    assert grey.read_right(5).shape == (32, 64) and grey.baseline == pytest.approx(0.54)
    np.testing.assert_allclose(drive.T_cam0_left[:3, 3], [0.06, 0, 0], atol=1e-12)
    assert drive.position(3) == 3
    with pytest.raises(DataError, match="frame not found"):
        drive.position(99)


def test_split_sequences_give_only_the_listed_pairs(raw_drive, tmp_path):
    folder = raw_drive["drive"]
    listed = tmp_path / "train_files.txt"
    listed.write_text(f"{folder} 1 l\n{folder} 1 r\n{folder} 3 r\n{folder} 5 l\n")
    (seq,) = split_sequences(raw_drive["root"], listed)
    assert seq.pair_starts.tolist() == [1, 3, 4]  # l and r of frame 1 are one pair; the last frame pairs backwards
    data = StereoPairDataset(raw_drive["root"], [seq], size=(64, 32), augment=False)
    assert len(data) == 3
    assert [(int(s["frame_k"]), int(s["frame_k1"])) for s in data] == [(1, 2), (3, 4), (4, 5)]
    # The synthetic drive starts from a standstill: keep its stationary pairs (tests/test_real_training.py).
    augmented = StereoPairDataset(raw_drive["root"], [seq], size=(64, 32), augment=True, cache=False, static_threshold=0.0)
    assert augmented.turn_shifts.shape == (3,) and len(augmented) >= 3
    listed.write_text(f"{folder} 1 l\n2000_01_01/2000_01_01_drive_0009_sync 4 l\n")
    with pytest.raises(DataError, match=r"train_files.txt:2: .*drive_0009_sync: raw drive folder not found"):
        split_sequences(raw_drive["root"], listed)
    listed.write_text(f"{folder} 17 l\n")
    with pytest.raises(DataError, match=r"train_files.txt:1: .*0000000017.png: frame not found"):
        split_sequences(raw_drive["root"], listed)


def test_training_on_a_split(raw_drive, tmp_path):
    config = resolve_config("cpu", overrides=[
        "data.size=[64, 32]", "model.width=0.125", "train.batch_size=2", "train.threads=1", "data.static_threshold=0",
        f'data.root="{raw_drive["root"]}"', f'data.split="{raw_drive["split_dir"]}"'])
    summary = train(config, tmp_path / "run", steps=2, progress=False)
    assert summary["step"] == 2
    assert json.loads((tmp_path / "run" / "config.json").read_text())["data"]["split"] == raw_drive["split_dir"]
    with pytest.raises(ConfigError, match="data.split"):
        resolve_config("cpu", overrides=["data.split=3"])


def test_odometry_split_lines_select_pairs_of_odometry_sequences(tiny_kitti, tmp_path):
    listed = tmp_path / "train_files.txt"
    listed.write_text("0 3 l\n1 5 r\n0 7 r\n0 3 r\n")
    first, second = split_sequences(tiny_kitti, listed)
    assert (first.name, first.pair_starts.tolist()) == ("00", [3, 7])
    assert (second.name, second.pair_starts.tolist()) == ("01", [5])
    listed.write_text("0 10 l\n")
    with pytest.raises(DataError, match=r"train_files.txt:1: frame 10 is beyond"):
        split_sequences(tiny_kitti, listed)
