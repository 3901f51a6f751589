"""``undeepvo prepare``: rectifying a stereo rig of one's own (real KITTI raw pairs, OpenCV YAML, refusals)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import REAL, require
from undeepvo.cli import main
from undeepvo.data.kitti import KittiSequence, read_calib, write_image
from undeepvo.data.kitti_raw import read_cam_to_cam
from undeepvo.errors import DataError

cv2 = pytest.importorskip("cv2", reason="undeepvo[rectify] (opencv-python-headless) is not installed")

from undeepvo.data.rectify import (  # noqa: E402
    StereoCalibration,
    compute_rectification,
    prepare_sequence,
    read_stereo_calibration,
    remap_pair,
    stereo_from_kitti,
    vertical_offsets,
)

PAIRS = REAL / "kitti_raw_2011_09_26_unrectified_stereo_MySLAM"
KITTI_RECT_SIZE = (1242, 375)  # KITTI's rectified product of this date (S_rect_00)


def test_kitti_pose_composition_for_a_colour_pair():
    calib_path = require(PAIRS) / "calib_cam_to_cam.txt"
    cams = read_cam_to_cam(calib_path)
    rig = stereo_from_kitti(calib_path, 2, 3)
    # x_3 = R x_2 + T for any point x_0 seen through both cameras' own poses.
    x0 = np.array([1.0, -0.5, 12.0])
    x2, x3 = cams[2].R @ x0 + cams[2].T, cams[3].R @ x0 + cams[3].T
    np.testing.assert_allclose(rig.R @ x2 + rig.T, x3, atol=1e-5)  # the file's rotations have 7 digits
    assert rig.size == (1392, 512)
    assert rig.baseline == pytest.approx(0.533, abs=0.005)  # KITTI's colour pair: ~0.53 m


def test_real_pairs_rectified_rows_and_baseline(tmp_path):
    """The 22 real unrectified pairs: ORB matches off by ~5 px vertically before, < 0.5 px after."""
    left, right = require(PAIRS) / "image_00" / "data", PAIRS / "image_01" / "data"
    summary = prepare_sequence(left, right, PAIRS / "calib_cam_to_cam.txt", tmp_path, "07", size=KITTI_RECT_SIZE,
                               check_frames=22)
    offsets = summary["vertical_offset_px"]
    print(f"median |v_l - v_r|: before {offsets['before']:.3f} px, after {offsets['after']:.3f} px, "
          f"matches {summary['matches']}")
    assert offsets["before"] > 2.0  # distortion and the 1.8 deg relative rotation are really there
    assert offsets["after"] < 0.5
    assert summary["matches"]["after"] > 5000

    calib_T = np.linalg.norm(read_cam_to_cam(PAIRS / "calib_cam_to_cam.txt")[1].T)
    written = read_calib(tmp_path / "sequences" / "07" / "calib.txt")
    assert written.baseline(0, 1) == pytest.approx(calib_T, rel=0.01)
    assert written.baseline(2, 3) == pytest.approx(calib_T, rel=0.01)
    np.testing.assert_allclose(written.center(0), 0.0, atol=1e-9)  # the rectified left camera is cam0

    seq = KittiSequence(tmp_path, "07", cameras=(0, 1))
    assert len(seq) == 22 and (seq.width, seq.height) == KITTI_RECT_SIZE
    assert seq.times is not None and seq.times[1] == pytest.approx(0.102, abs=0.002)  # from timestamps.txt
    assert 600 < seq.camera.fx < 800  # like KITTI's P_rect_00 (721.5 px) at this size


def test_opencv_yaml_gives_the_same_rectification(tmp_path):
    calib_path = require(PAIRS) / "calib_cam_to_cam.txt"
    rig = stereo_from_kitti(calib_path)
    yaml = tmp_path / "stereo.yaml"
    storage = cv2.FileStorage(str(yaml), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", rig.K1), ("D1", rig.D1[None]), ("M2", rig.K2), ("D2", rig.D2[None]), ("R", rig.R),
                       ("T", rig.T[:, None])):
        storage.write(key, value)
    storage.write("image_width", rig.size[0])
    storage.write("image_height", rig.size[1])
    storage.release()
    from_yaml = read_stereo_calibration(yaml)
    a, b = compute_rectification(rig), compute_rectification(from_yaml)
    np.testing.assert_allclose(b.P2, a.P2, rtol=1e-9)
    np.testing.assert_allclose(b.R1, a.R1, atol=1e-12)
    assert b.baseline == pytest.approx(rig.baseline, rel=1e-9)


def test_rectified_pair_of_a_synthetic_rig_keeps_rows():
    """A rig with a rotated right camera and no distortion: after rectification, matches share rows."""
    rng = np.random.default_rng(3)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([[0.01], [-0.02], [0.015]]))[0]
    rig = StereoCalibration(K, np.zeros(5), K, np.zeros(5), R, np.array([-0.3, 0.01, 0.005]), (320, 240))
    rect = compute_rectification(rig)
    # A textured plane 6 m ahead, seen by both cameras (the right one through R, T).
    points = np.c_[rng.uniform(-3, 3, 400), rng.uniform(-2, 2, 400), np.full(400, 6.0)]
    left_px = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, None)[0].reshape(-1, 2)
    right_px = cv2.projectPoints(points, cv2.Rodrigues(R)[0], rig.T, K, None)[0].reshape(-1, 2)
    left_rect = cv2.undistortPoints(left_px[:, None], K, None, R=rect.R1, P=rect.P1).reshape(-1, 2)
    right_rect = cv2.undistortPoints(right_px[:, None], K, None, R=rect.R2, P=rect.P2).reshape(-1, 2)
    np.testing.assert_allclose(left_rect[:, 1], right_rect[:, 1], atol=1e-6)
    disparity = left_rect[:, 0] - right_rect[:, 0]
    z_rect = (points @ rect.R1.T)[:, 2]  # depth in the rectified left camera
    np.testing.assert_allclose(disparity, rect.P1[0, 0] * rect.baseline / z_rect, rtol=1e-6)  # d = f B / z


def test_vertical_offsets_measure_a_known_shift():
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 1.2)
    shifted = cv2.warpAffine(texture, np.float32([[1, 0, -4.0], [0, 1, 0.3]]), (320, 240), flags=cv2.INTER_LINEAR)
    offsets = vertical_offsets(texture, shifted)
    assert len(offsets) > 50
    assert np.median(offsets) == pytest.approx(-0.3, abs=0.08)  # right content 0.3 px lower


def test_refusals(tmp_path):
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    with pytest.raises(DataError, match="millimetres"):
        StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-120.0, 0, 0]), (320, 240))
    swapped = StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([0.5, 0, 0]), (320, 240))
    with pytest.raises(DataError, match="not to the right"):
        compute_rectification(swapped)
    rig = StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-0.5, 0, 0]), (320, 240))
    image = np.zeros((100, 100), np.uint8)
    with pytest.raises(DataError, match="100x100"):
        remap_pair(compute_rectification(rig), image, image)
    (tmp_path / "l").mkdir()
    (tmp_path / "r").mkdir()
    write_image(tmp_path / "l" / "a.png", image)
    write_image(tmp_path / "r" / "b.png", image)
    with pytest.raises(DataError, match="file names differ"):
        prepare_sequence(tmp_path / "l", tmp_path / "r", rig, tmp_path / "out")


def test_cli_prepare(tmp_path, capsys):
    left, right = require(PAIRS) / "image_00" / "data", PAIRS / "image_01" / "data"
    code = main(["prepare", "--left", str(left), "--right", str(right), "--calib", str(PAIRS / "calib_cam_to_cam.txt"),
                 "--out", str(tmp_path), "--size", "621x188", "--check-frames", "1"])
    out = capsys.readouterr().out
    assert code == 0 and "baseline 0.5372 m" in out and "px after" in out
    assert len(list((tmp_path / "sequences" / "00" / "image_1").glob("*.png"))) == 22
    assert main(["prepare", "--left", str(left), "--right", str(right), "--calib", str(tmp_path / "missing.txt"),
                 "--out", str(tmp_path)]) == 2
