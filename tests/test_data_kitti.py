"""KITTI readers: real KITTI files (when ../shared is present) and every bad-input case."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from undeepvo.data.kitti import (
    KittiSequence,
    image_size,
    list_images,
    read_calib,
    read_depth_png,
    read_image,
    read_poses,
    read_times,
    write_calib,
    write_depth_png,
    write_image,
    write_poses,
    write_times,
)
from undeepvo.errors import DataError

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
KITTI = SHARED / "kitti"
MONO01 = SHARED / "real" / "kitti_odometry_01_left_frames000000-000030_niconielsen32"
CALIB_00_02 = KITTI / "calib" / "odometry_seq00-02" / "calib.txt"

needs_kitti = pytest.mark.skipif(not KITTI.is_dir(), reason=f"real KITTI files not found at {KITTI}")
needs_mono01 = pytest.mark.skipif(not MONO01.is_dir(), reason=f"real KITTI seq 01 frames not found at {MONO01}")

KITTI_FRAME_COUNTS = {
    "00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761,
    "06": 1101, "07": 1101, "08": 4071, "09": 1591, "10": 1201,
}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Real KITTI files
# ---------------------------------------------------------------------------------------------


@needs_kitti
@pytest.mark.parametrize("name,frames", sorted(KITTI_FRAME_COUNTS.items()))
def test_real_gt_poses_parse_with_documented_frame_counts(name, frames):
    poses = read_poses(KITTI / "poses" / f"{name}.txt")
    assert poses.shape == (frames, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
    np.testing.assert_array_equal(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (frames, 1)))
    # Rotations (7 significant digits in the file) must be orthonormal: catches a row/column mix-up.
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.tile(np.eye(3), (frames, 1, 1)), atol=1e-5)


@needs_kitti
def test_real_calib_seq00_02_baselines_and_focal_length():
    assert not CALIB_00_02.read_bytes().endswith(b"\n")  # the real file has no trailing newline
    calib = read_calib(CALIB_00_02)
    assert sorted(calib.P) == ["P0", "P1", "P2", "P3"]
    assert calib.Tr is not None and calib.Tr.shape == (3, 4)
    assert calib.baseline(0, 1) == pytest.approx(0.5372, abs=1e-4)
    # Exact optical centres -inv(P[:, :3]) P[:, 3]: P2/P3 also carry small y and z offsets.
    assert calib.baseline(2, 3) == pytest.approx(0.5333, abs=1e-4)
    P2, P3 = calib.projection(2), calib.projection(3)
    naive = (P2[0, 3] - P3[0, 3]) / P2[0, 0]
    assert naive == pytest.approx(0.5323, abs=1e-4)
    cam = calib.camera(2, 1241, 376)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((718.856, 718.856, 607.1928, 185.2157))
    np.testing.assert_allclose(calib.center(0), 0.0, atol=1e-12)


@needs_kitti
def test_real_times_seq00():
    times = read_times(KITTI / "times" / "00.txt")
    assert times.shape == (4541,)
    assert times[0] == 0.0 and times[-1] == pytest.approx(470.5816)
    assert np.all(np.diff(times) > 0)


@needs_mono01
def test_real_mono_frames_read_as_grey_1241x376():
    files = list_images(MONO01 / "image_l")
    assert [f.name for f in files] == [f"{i:06d}.png" for i in range(31)]
    image = read_image(files[0], grayscale=True)
    assert image.shape == (376, 1241) and image.dtype == np.uint8
    assert image_size(files[-1]) == (1241, 376)
    assert 10 < image.mean() < 245  # a real picture, not a blank frame


@needs_mono01
def test_real_mono_poses_parse_and_match_the_official_gt():
    poses = read_poses(MONO01 / "poses.txt")
    assert poses.shape == (51, 4, 4)
    if KITTI.is_dir():
        np.testing.assert_array_equal(poses, read_poses(KITTI / "poses" / "01.txt")[:51])


@needs_mono01
def test_real_unlabelled_calib_reads_as_p0_p1():
    calib = read_calib(MONO01 / "calib.txt")  # the repo author dropped the "P0:" labels
    assert sorted(calib.P) == ["P0", "P1"]
    assert calib.P["P0"][0, 0] == pytest.approx(718.856)
    assert calib.baseline(0, 1) == pytest.approx(0.5372, abs=1e-4)  # KITTI 00-02's grey pair


def test_unlabelled_calib_rows_must_not_be_mixed_or_repeated(tmp_path):
    path = tmp_path / "calib.txt"
    row = " ".join(["7.0e+02", "0", "6.0e+02", "0", "0", "7.0e+02", "1.8e+02", "0", "0", "0", "1", "0"])
    path.write_text(f"P0: {row}\n{row}\n")
    with pytest.raises(DataError, match=_re(path) + ":2: mixes labelled"):
        read_calib(path)
    path.write_text(f"P0: {row}\nP0: {row}\n")
    with pytest.raises(DataError, match=_re(path) + ":2: P0 appears twice"):
        read_calib(path)


# ---------------------------------------------------------------------------------------------
# Hand-built fixture sequences
# ---------------------------------------------------------------------------------------------


def kitti_like_projections(fx=200.0, cx=31.5, cy=15.5, baseline=0.54) -> dict:
    """P0..P3 of a rectified rig: cam 2 sits 6 cm left of cam 0 (as in KITTI), cam 1 and 3 sit
    ``baseline`` metres right of cam 0 and 2."""
    K = np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])

    def projection(x_offset_m):
        return np.hstack([K, (K @ np.array([-x_offset_m, 0.0, 0.0]))[:, None]])

    return {
        "P0": projection(0.0), "P1": projection(baseline), "P2": projection(-0.06), "P3": projection(-0.06 + baseline)
    }  # fmt: skip


def make_sequence(root: Path, name="00", frames=3, size=(64, 32), seed=0) -> Path:
    """A small valid colour sequence (image_2/3, calib, times, poses) of random-texture frames."""
    rng = np.random.default_rng(seed)
    width, height = size
    seq = root / "sequences" / name
    for cam in (2, 3):
        (seq / f"image_{cam}").mkdir(parents=True)
        for i in range(frames):
            write_image(seq / f"image_{cam}" / f"{i:06d}.png", rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
    write_calib(seq / "calib.txt", kitti_like_projections(cx=(width - 1) / 2, cy=(height - 1) / 2))
    write_times(seq / "times.txt", np.arange(frames) * 0.1)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 2, 3] = np.arange(frames) * 0.8
    (root / "poses").mkdir(exist_ok=True)
    write_poses(root / "poses" / f"{name}.txt", poses)
    return seq


def _re(path) -> str:
    """``path`` escaped for ``pytest.raises(match=...)``."""
    import re

    return re.escape(str(path))


def _replace_line(path: Path, lineno: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[lineno - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_fixture_sequence_is_valid(tmp_path):
    seq_dir = make_sequence(tmp_path, frames=3)
    seq = KittiSequence(tmp_path, "00")
    assert len(seq) == 3 and (seq.width, seq.height) == (64, 32)
    assert seq.baseline == pytest.approx(0.54)
    assert seq.times.shape == (3,) and seq.poses.shape == (3, 4, 4)
    assert seq.read_left(2).shape == (32, 64, 3) and seq.read_right(0).dtype == np.uint8
    # poses_left moves the cam0 GT into the left (cam2) frame: a pure forward motion stays pure forward.
    np.testing.assert_allclose(seq.poses_left()[2], seq.poses[2], atol=1e-12)
    assert seq_dir == seq.path


def test_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = rng.normal(size=(4, 3))
    write_poses(tmp_path / "p.txt", poses)
    np.testing.assert_allclose(read_poses(tmp_path / "p.txt"), poses, rtol=1e-9, atol=1e-12)
    P = kitti_like_projections()
    write_calib(tmp_path / "calib.txt", P)
    assert read_calib(tmp_path / "calib.txt").baseline(2, 3) == pytest.approx(0.54, rel=1e-12)
    write_times(tmp_path / "t.txt", [0.0, 0.1, 0.2])
    np.testing.assert_allclose(read_times(tmp_path / "t.txt"), [0.0, 0.1, 0.2])
    depth = np.array([[0.0, 1.5, 80.0], [np.nan, -1.0, 81.0]], dtype=np.float32)
    write_depth_png(tmp_path / "d.png", depth)
    np.testing.assert_allclose(read_depth_png(tmp_path / "d.png"), [[0.0, 1.5, 80.0], [0.0, 0.0, 0.0]], atol=1 / 512)


# ---------------------------------------------------------------------------------------------
# Bad input: one DataError naming the file (and the line)
# ---------------------------------------------------------------------------------------------


def test_missing_sequence_folder(tmp_path):
    make_sequence(tmp_path)
    with pytest.raises(DataError, match=_re(tmp_path / "sequences" / "07") + ": sequence folder not found"):
        KittiSequence(tmp_path, "07")


def test_missing_calib(tmp_path):
    seq = make_sequence(tmp_path)
    (seq / "calib.txt").unlink()
    with pytest.raises(DataError, match=_re(seq / "calib.txt") + ": file not found"):
        KittiSequence(tmp_path, "00")


def test_missing_right_image_folder(tmp_path):
    seq = make_sequence(tmp_path)
    shutil.rmtree(seq / "image_3")
    with pytest.raises(DataError, match=_re(seq / "image_3") + ": folder not found"):
        KittiSequence(tmp_path, "00")
    assert len(KittiSequence(tmp_path, "00", require_right=False)) == 3  # inference needs only the left


def test_left_right_frame_count_mismatch(tmp_path):
    seq = make_sequence(tmp_path, frames=3)
    (seq / "image_3" / "000002.png").unlink()
    with pytest.raises(DataError, match=_re(seq) + ": image_2 has 3 frames but image_3 has 2"):
        KittiSequence(tmp_path, "00")


def test_left_right_file_names_differ(tmp_path):
    seq = make_sequence(tmp_path, frames=3)
    (seq / "image_3" / "000002.png").rename(seq / "image_3" / "000009.png")
    with pytest.raises(DataError, match=_re(seq / "image_3") + r": file names differ .*000002\.png"):
        KittiSequence(tmp_path, "00")


def test_left_right_size_mismatch(tmp_path):
    seq = make_sequence(tmp_path, size=(64, 32))
    write_image(seq / "image_3" / "000000.png", np.zeros((32, 60, 3), dtype=np.uint8))
    with pytest.raises(DataError, match=_re(seq / "image_3" / "000000.png") + ": size 60x32 differs"):
        KittiSequence(tmp_path, "00")


def test_frame_of_other_size_inside_a_sequence(tmp_path):
    seq_dir = make_sequence(tmp_path, size=(64, 32))
    write_image(seq_dir / "image_2" / "000001.png", np.zeros((30, 64, 3), dtype=np.uint8))
    seq = KittiSequence(tmp_path, "00")  # only frame 0's header is read up front
    with pytest.raises(DataError, match=_re(seq_dir / "image_2" / "000001.png") + ": size 64x30 differs"):
        seq.read_left(1)


def test_corrupt_png(tmp_path):
    seq_dir = make_sequence(tmp_path)
    bad = seq_dir / "image_2" / "000001.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n this is not really a png")
    seq = KittiSequence(tmp_path, "00")
    with pytest.raises(DataError, match=_re(bad) + ": unreadable or corrupt image"):
        seq.read_left(1)
    first = seq_dir / "image_2" / "000000.png"
    first.write_bytes(b"garbage")
    with pytest.raises(DataError, match=_re(first) + ": unreadable or corrupt image"):
        KittiSequence(tmp_path, "00")


def test_calib_line_with_11_numbers(tmp_path):
    seq = make_sequence(tmp_path)
    path = seq / "calib.txt"
    _replace_line(path, 3, "P2: " + " ".join(["1.0"] * 11))
    with pytest.raises(DataError, match=_re(path) + ":3: expected 12 numbers, found 11"):
        read_calib(path)


def test_calib_line_not_numeric(tmp_path):
    seq = make_sequence(tmp_path)
    path = seq / "calib.txt"
    _replace_line(path, 2, "P1: " + " ".join(["1.0"] * 11 + ["abc"]))
    with pytest.raises(DataError, match=_re(path) + ":2: not a list of numbers"):
        read_calib(path)


def test_calib_line_without_colon(tmp_path):
    seq = make_sequence(tmp_path)
    path = seq / "calib.txt"
    _replace_line(path, 4, "P3 " + " ".join(["1.0"] * 12))
    with pytest.raises(DataError, match=_re(path) + ":4: mixes labelled"):
        KittiSequence(tmp_path, "00")


def test_calib_without_projections_and_with_bad_focal_length(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("Tr: " + " ".join(["0.0"] * 12) + "\n")
    with pytest.raises(DataError, match=_re(path) + ": no projection matrix"):
        read_calib(path)
    path.write_text("P0: " + " ".join(["0.0"] * 12) + "\n")
    with pytest.raises(DataError, match=_re(path) + ":1: P0 has a non-positive focal length"):
        read_calib(path)
    path.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DataError, match=_re(path) + ": no P2 line"):
        read_calib(path).camera(2, 10, 10)


def test_pose_line_with_wrong_column_count(tmp_path):
    make_sequence(tmp_path, frames=3)
    path = tmp_path / "poses" / "00.txt"
    _replace_line(path, 2, " ".join(["0.0"] * 13))
    with pytest.raises(DataError, match=_re(path) + ":2: expected 12 numbers, found 13"):
        KittiSequence(tmp_path, "00")


def test_nan_in_poses(tmp_path):
    make_sequence(tmp_path, frames=3)
    path = tmp_path / "poses" / "00.txt"
    _replace_line(path, 3, " ".join(["1.0"] * 11 + ["nan"]))
    with pytest.raises(DataError, match=_re(path) + ":3: non-finite value"):
        read_poses(path)


def test_pose_count_mismatch_and_empty_pose_file(tmp_path):
    make_sequence(tmp_path, frames=3)
    path = tmp_path / "poses" / "00.txt"
    write_poses(path, np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(DataError, match=_re(path) + ": 2 poses for 3 frames"):
        KittiSequence(tmp_path, "00")
    path.write_text("\n\n")
    with pytest.raises(DataError, match=_re(path) + ": no poses"):
        read_poses(path)


def test_times_length_mismatch(tmp_path):
    seq = make_sequence(tmp_path, frames=3)
    write_times(seq / "times.txt", [0.0, 0.1, 0.2, 0.3])
    with pytest.raises(DataError, match=_re(seq / "times.txt") + ": 4 timestamps for 3 frames"):
        KittiSequence(tmp_path, "00")


def test_bad_depth_pngs(tmp_path):
    missing = tmp_path / "none.png"
    with pytest.raises(DataError, match=_re(missing) + ": depth map not found"):
        read_depth_png(missing)
    eight_bit = tmp_path / "d8.png"
    write_image(eight_bit, np.zeros((4, 4), dtype=np.uint8))
    with pytest.raises(DataError, match=_re(eight_bit) + ": expected a single-channel 16-bit PNG"):
        read_depth_png(eight_bit)


def test_image_folder_without_images(tmp_path):
    seq = make_sequence(tmp_path)
    for f in (seq / "image_2").iterdir():
        f.unlink()
    with pytest.raises(DataError, match=_re(seq / "image_2") + ": no images"):
        KittiSequence(tmp_path, "00")
