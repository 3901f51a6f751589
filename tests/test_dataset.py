"""StereoPairDataset and the augmentation functions, on small hand-built panning sequences."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from undeepvo.data.augment import (
    horizontal_shift,
    photometric_augment,
    sample_photometric_params,
    turn_shift,
    turning_repeats,
)
from undeepvo.data.dataset import StereoPairDataset, resize_depth, resize_image
from undeepvo.data.kitti import read_image, read_poses, write_calib, write_depth_png, write_image, write_poses
from undeepvo.errors import DataError
from undeepvo.geometry.camera import Camera

MONO01 = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
MONO01 = MONO01 / "kitti_odometry_01_left_frames000000-000030_niconielsen32"

NATIVE = (128, 64)  # fixture images on disk, (width, height)
NET = (64, 32)  # network size used by the tests
FX = 200.0  # at NATIVE; 100 px at NET, so an 8 px native pan (4 px at NET) is a 2.3 deg yaw
# Camera pan per pair, native pixels: pairs 2, 6 and 9 turn (8 px), pair 4 drifts 1 px (0.3 deg: straight).
INCREMENTS = [0, 0, 8, 0, 1, 0, -8, 0, 0, 8, 0]
TURNING_PAIRS = [2, 6, 9]


def rotation_y(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def make_panning_sequence(root: Path, name="00", increments=INCREMENTS, fx=FX, cameras=(2, 3), depth=False,
                          poses=True, seed=0) -> Path:  # fmt: skip
    """Frames are windows of one wide colour texture; window ``k+1`` is window ``k`` moved by ``increments[k]``.

    The right camera sees the same texture 6 px further right (a constant disparity). With ``depth`` the
    left depth map of frame ``k`` is ``5 + k`` metres on the upper half and 0 (no value) below.
    """
    width, height = NATIVE
    offsets = 16 + np.concatenate([[0], np.cumsum(increments)]).astype(int)
    assert offsets.min() >= 0
    rng = np.random.default_rng(seed)
    texture_width = width + offsets.max() + 8
    blocks = rng.integers(0, 256, (height // 2, texture_width // 2 + 1, 3), dtype=np.uint8)
    texture = np.repeat(np.repeat(blocks, 2, axis=0), 2, axis=1)[:height, :texture_width]
    seq = root / "sequences" / name
    grey = cameras[0] in (0, 1)
    for cam, disparity in zip(cameras, (0, 6)):
        (seq / f"image_{cam}").mkdir(parents=True)
        for k, o in enumerate(offsets):
            window = texture[:, o + disparity : o + disparity + width]
            write_image(seq / f"image_{cam}" / f"{k:06d}.png", window[:, :, 0] if grey else window)
    K = np.array([[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0.0, 0.0, 1.0]])
    P = {f"P{c}": np.hstack([K, (K @ np.array([-x, 0.0, 0.0]))[:, None]])
         for c, x in ((0, 0.0), (1, 0.54), (2, -0.06), (3, 0.48))}  # fmt: skip
    write_calib(seq / "calib.txt", P)
    if poses:
        T = np.tile(np.eye(4), (len(offsets), 1, 1))
        for k in range(len(offsets)):
            T[k, :3, :3] = rotation_y(0.05 * k)
            T[k, :3, 3] = [0.1 * k, 0.0, 0.8 * k]
        (root / "poses").mkdir(exist_ok=True)
        write_poses(root / "poses" / f"{name}.txt", T)
    if depth:
        (seq / f"depth_{cameras[0]}").mkdir()
        for k in range(len(offsets)):
            d = np.zeros((height, width), dtype=np.float32)
            d[: height // 2] = 5.0 + k
            write_depth_png(seq / f"depth_{cameras[0]}" / f"{k:06d}.png", d)
    return seq


@pytest.fixture
def root(tmp_path):
    make_panning_sequence(tmp_path, depth=True)
    return tmp_path


def dataset(root, **kwargs) -> StereoPairDataset:
    # These tests were written for reversal on and mirroring off; the mirror has its own tests below.
    kwargs.setdefault("flip_prob", 0.0)
    kwargs.setdefault("reverse_prob", 0.5)
    # The panning sequence's straight pairs do not move at all; the stationary pairs have their own tests.
    kwargs.setdefault("static_threshold", 0.0)
    return StereoPairDataset(root, ["00"], size=NET, **kwargs)


def assert_samples_equal(a: dict, b: dict):
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


IMAGE_KEYS = ("left_k", "left_k1", "right_k", "right_k1")


# ---------------------------------------------------------------------------------------------
# Samples
# ---------------------------------------------------------------------------------------------


def test_sample_keys_shapes_and_dtypes(root):
    ds = dataset(root, include_gt=True)
    assert len(ds) == len(INCREMENTS)
    sample = ds[3]
    w, h = NET
    for key in IMAGE_KEYS:
        assert sample[key].shape == (3, h, w) and sample[key].dtype == torch.float32
        assert 0.0 <= sample[key].min() and sample[key].max() <= 1.0
    expected = {
        "K": ((3, 3), torch.float32), "baseline": ((), torch.float32), "index": ((), torch.int64),
        "reversed": ((), torch.bool), "flipped": ((), torch.bool), "sequence": ((), torch.int64), "frame_k": ((), torch.int64),
        "frame_k1": ((), torch.int64), "gt_T_k_k1": ((4, 4), torch.float32), "has_gt_pose": ((), torch.bool),
        "gt_depth_k": ((1, h, w), torch.float32), "has_gt_depth": ((), torch.bool),
    }  # fmt: skip
    assert set(sample) == set(IMAGE_KEYS) | set(expected)
    for key, (shape, dtype) in expected.items():
        assert tuple(sample[key].shape) == shape and sample[key].dtype == dtype, key
    assert (sample["index"], sample["frame_k"], sample["frame_k1"]) == (3, 3, 4)
    assert not sample["reversed"]
    assert sample["baseline"].item() == pytest.approx(0.54)
    assert "gt_T_k_k1" not in dataset(root)[0]  # training samples carry no GT


def test_images_are_the_frames_resized_with_antialiased_bilinear(root):
    sample = dataset(root)[4]
    seq_dir = root / "sequences" / "00"
    for key, cam, frame in (("left_k", 2, 4), ("left_k1", 2, 5), ("right_k", 3, 4), ("right_k1", 3, 5)):
        raw = read_image(seq_dir / f"image_{cam}" / f"{frame:06d}.png")
        expected = torch.nn.functional.interpolate(
            torch.tensor(raw).permute(2, 0, 1)[None].float(), size=NET[::-1], mode="bilinear", antialias=True,
            align_corners=False,
        )[0].round() / 255  # fmt: skip
        assert torch.equal(sample[key], expected), key


def test_grey_cameras_are_expanded_to_three_equal_channels(tmp_path):
    make_panning_sequence(tmp_path, cameras=(0, 1))
    sample = StereoPairDataset(tmp_path, ["00"], size=NET, cameras=(0, 1))[0]
    image = sample["left_k"]
    assert image.shape == (3, NET[1], NET[0])
    assert torch.equal(image[0], image[1]) and torch.equal(image[0], image[2])
    assert sample["baseline"].item() == pytest.approx(0.54)


def test_K_is_the_left_camera_scaled_to_the_network_size(root):
    ds = dataset(root)
    expected = Camera(FX, FX, (NATIVE[0] - 1) / 2, (NATIVE[1] - 1) / 2, *NATIVE).resized(*NET)
    assert ds.camera == expected
    # Halving with the pixel-centre convention: c' = (c + 0.5) / 2 - 0.5.
    np.testing.assert_allclose(ds[0]["K"].numpy(), [[100.0, 0.0, 31.5], [0.0, 100.0, 15.5], [0.0, 0.0, 1.0]])


def test_per_sequence_cameras_and_ambiguous_dataset_camera(tmp_path):
    make_panning_sequence(tmp_path, "00")
    make_panning_sequence(tmp_path, "01", fx=300.0)
    ds = StereoPairDataset(tmp_path, ["00", "01"], size=NET)
    assert len(ds) == 2 * len(INCREMENTS)
    assert ds[0]["K"][0, 0].item() == pytest.approx(100.0)
    last = ds[len(ds) - 1]
    assert last["K"][0, 0].item() == pytest.approx(150.0) and last["sequence"] == 1
    assert [c.fx for c in ds.cameras] == pytest.approx([100.0, 150.0])
    with pytest.raises(DataError, match=re.escape(str(tmp_path / "sequences" / "01" / "calib.txt")) + ".*fx 150.000"):
        ds.camera


def test_ground_truth_pose_and_depth(root):
    ds = dataset(root, include_gt=True)
    poses = read_poses(root / "poses" / "00.txt")  # fixture cam2 is a pure x shift of cam0, rotation about y
    sample = ds[5]
    assert sample["has_gt_pose"] and sample["has_gt_depth"]
    T_k_k1 = np.linalg.inv(ds.sequences[0].poses_left()[5]) @ ds.sequences[0].poses_left()[6]
    np.testing.assert_allclose(sample["gt_T_k_k1"].numpy(), T_k_k1, atol=1e-6)
    np.testing.assert_allclose(sample["gt_T_k_k1"][:3, :3].numpy(), rotation_y(0.05), atol=1e-6)
    assert not np.allclose(poses[5], poses[6])
    depth = sample["gt_depth_k"][0]
    assert torch.all(depth[: NET[1] // 2] == 10.0) and torch.all(depth[NET[1] // 2 :] == 0.0)


def test_depth_is_resized_by_pixel_centre_nearest_neighbour():
    depth = np.tile(np.arange(9, dtype=np.float32), (3, 1))  # (3, 9): column u holds u
    # Shrinking by 3: output pixel i covers input pixels 3i..3i+2, whose centre is 3i + 1.
    np.testing.assert_array_equal(resize_depth(depth, 3, 1), [[1.0, 4.0, 7.0]])
    sparse = np.zeros((4, 4), dtype=np.float32)
    sparse[1, 1] = 12.0
    assert set(np.unique(resize_depth(sparse, 8, 8))) == {0.0, 12.0}  # never blends with "no value"


def test_missing_ground_truth_gives_identity_and_zeros(tmp_path):
    make_panning_sequence(tmp_path, poses=False, depth=False)
    sample = StereoPairDataset(tmp_path, ["00"], size=NET, include_gt=True)[0]
    assert not sample["has_gt_pose"] and not sample["has_gt_depth"]
    assert torch.equal(sample["gt_T_k_k1"], torch.eye(4))
    assert torch.equal(sample["gt_depth_k"], torch.zeros(1, NET[1], NET[0]))


def test_cache_and_disk_give_identical_samples(root):
    kwargs = dict(augment=True, photometric_prob=0.5, include_gt=True, seed=3)
    cached, uncached = dataset(root, cache=True, **kwargs), dataset(root, cache=False, **kwargs)
    assert len(cached) == len(uncached)
    np.testing.assert_array_equal(cached.turn_shifts, uncached.turn_shifts)
    for epoch in (0, 1):
        cached.set_epoch(epoch)
        uncached.set_epoch(epoch)
        for i in range(len(cached)):
            assert_samples_equal(cached[i], uncached[i])


def test_dataloader_default_collate_and_workers(root):
    ds = dataset(root, augment=True, include_gt=True, seed=1)
    ds.set_epoch(2)
    batches = list(DataLoader(ds, batch_size=2, shuffle=False))
    assert len(batches) == math.ceil(len(ds) / 2)
    first = batches[0]
    assert first["left_k"].shape == (2, 3, NET[1], NET[0])
    assert first["K"].shape == (2, 3, 3) and first["baseline"].shape == (2,)
    assert first["gt_T_k_k1"].shape == (2, 4, 4) and first["reversed"].dtype == torch.bool
    # Worker processes draw exactly what the main process draws.
    in_workers = list(DataLoader(ds, batch_size=2, shuffle=False, num_workers=2))
    for a, b in zip(batches, in_workers):
        assert_samples_equal(a, b)


# ---------------------------------------------------------------------------------------------
# Determinism
# ---------------------------------------------------------------------------------------------


def test_same_seed_epoch_index_gives_identical_samples(root):
    a = dataset(root, augment=True, photometric_prob=0.5, seed=7)
    b = dataset(root, augment=True, photometric_prob=0.5, seed=7)
    a.set_epoch(4)
    b.set_epoch(4)
    order = np.random.default_rng(0).permutation(len(a))  # access order must not matter
    for i in order:
        assert_samples_equal(a[int(i)], b[int(i)])
    assert_samples_equal(a[2], a[2])


def test_samples_vary_across_epochs_and_seeds(root):
    ds = dataset(root, augment=True, photometric_prob=0.5, seed=7)

    def flags(d, epoch):
        d.set_epoch(epoch)
        return [(bool(d[i]["reversed"]), float(d[i]["left_k"].sum())) for i in range(len(d))]

    epoch0, epoch1 = flags(ds, 0), flags(ds, 1)
    assert epoch0 != epoch1
    assert flags(dataset(root, augment=True, photometric_prob=0.5, seed=8), 0) != epoch0
    assert flags(ds, 0) == epoch0  # going back to an epoch reproduces it (exact resume)


def test_without_augment_samples_ignore_epoch(root):
    ds = dataset(root)
    first = ds[1]
    ds.set_epoch(9)
    assert_samples_equal(first, ds[1])


# ---------------------------------------------------------------------------------------------
# Photometric augmentation
# ---------------------------------------------------------------------------------------------


def test_photometric_augment_pure_function():
    images = torch.linspace(0.0, 1.0, 4 * 3 * 2 * 5).reshape(4, 3, 2, 5)
    assert torch.equal(photometric_augment(images, 1.0, 1.0, [1.0, 1.0, 1.0]), images)
    out = photometric_augment(images, 1.1, 0.9, [1.0, 0.9, 1.1])
    expected = (images**0.9 * 1.1 * torch.tensor([1.0, 0.9, 1.1]).view(1, 3, 1, 1)).clamp(0, 1)
    torch.testing.assert_close(out, expected)
    assert out.max() == 1.0 and out.min() == 0.0
    with pytest.raises(ValueError, match=r"\(N, 3, H, W\)"):
        photometric_augment(images[0], 1.0, 1.0, [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="3 gains"):
        photometric_augment(images, 1.0, 1.0, [1.0, 1.0])


def test_sample_photometric_params_ranges():
    rng = np.random.default_rng(0)
    draws = [sample_photometric_params(rng) for _ in range(200)]
    values = np.array([[p.brightness, p.gamma, *p.colour] for p in draws])
    assert values.min() >= 0.9 and values.max() <= 1.1
    assert values.std(axis=0).min() > 0.04  # uniform on [0.9, 1.1] has std 0.058


def _fit_gamma_and_gains(image: torch.Tensor, reference: torch.Tensor) -> np.ndarray:
    """Per channel, fit ``log out = log gain + gamma * log in`` over unclamped pixels -> ``(3, 2)``."""
    fits = []
    for c in range(3):
        x, y = reference[c].flatten().double(), image[c].flatten().double()
        keep = (x > 0.1) & (y < 0.98)
        slope, intercept = np.polyfit(np.log(x[keep].numpy()), np.log(y[keep].numpy()), 1)
        fits.append((slope, math.exp(intercept)))
    return np.array(fits)


def test_photometric_jitter_is_identical_on_the_four_images(root):
    plain = dataset(root)
    jittered = dataset(root, augment=True, photometric_prob=1.0, reverse_prob=0.0, rotation_aug=False, seed=5)
    for i in (0, 4, 9):
        a, b = jittered[i], plain[i]
        fits = np.stack([_fit_gamma_and_gains(a[key], b[key]) for key in IMAGE_KEYS])  # (4, 3, 2)
        # Same gamma and same gains on all four images (the uint8 cache quantises the inputs only).
        np.testing.assert_allclose(fits, np.broadcast_to(fits[0], fits.shape), atol=3e-3)
        gammas, gains = fits[0, :, 0], fits[0, :, 1]
        assert np.all((gammas > 0.89) & (gammas < 1.11)) and np.ptp(gammas) < 3e-3  # one gamma for all channels
        assert np.all((gains > 0.8) & (gains < 1.22))
        assert not torch.equal(a["left_k"], b["left_k"])


def test_photometric_jitter_hits_about_20_percent_of_samples(root):
    plain = dataset(root)
    jittered = dataset(root, augment=True, reverse_prob=0.0, rotation_aug=False, seed=11)
    changed = []
    for epoch in range(30):
        jittered.set_epoch(epoch)
        changed += [not torch.equal(jittered[i]["left_k"], plain[i]["left_k"]) for i in range(len(plain))]
    rate = np.mean(changed)
    assert len(changed) == 330 and 0.14 < rate < 0.26  # binomial(330, 0.2): sd 0.022


# ---------------------------------------------------------------------------------------------
# Time reversal
# ---------------------------------------------------------------------------------------------


def test_time_reversal_swaps_frames_and_inverts_gt_pose(root):
    plain = dataset(root, include_gt=True)
    reverse = dataset(root, include_gt=True, augment=True, reverse_prob=1.0, photometric_prob=0.0, rotation_aug=False)
    for i in (0, 5, 10):
        r, p = reverse[i], plain[i]
        assert r["reversed"] and not p["reversed"]
        for swapped, original in (("left_k", "left_k1"), ("left_k1", "left_k"), ("right_k", "right_k1"),
                                  ("right_k1", "right_k")):  # fmt: skip
            assert torch.equal(r[swapped], p[original])
        assert (r["frame_k"], r["frame_k1"]) == (p["frame_k1"], p["frame_k"])
        torch.testing.assert_close(r["gt_T_k_k1"], torch.linalg.inv(p["gt_T_k_k1"]), atol=1e-5, rtol=0)
        assert torch.all(r["gt_depth_k"][0, 0] == 5.0 + i + 1)  # depth of the frame now shown as k


def test_time_reversal_probability(root):
    ds = dataset(root, augment=True, rotation_aug=False)
    flips = []
    for epoch in range(10):
        ds.set_epoch(epoch)
        flips += [bool(ds[i]["reversed"]) for i in range(len(ds))]
    assert 0.38 < np.mean(flips) < 0.62  # binomial(110, 0.5): sd 0.048


# ---------------------------------------------------------------------------------------------
# Rotational augmentation
# ---------------------------------------------------------------------------------------------


def smooth_texture(height, width, seed=0) -> np.ndarray:
    """Band-limited random texture (sum of random sinusoids), so sub-pixel shifts are well defined."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    out = np.zeros((height, width))
    for _ in range(12):
        fu, fv = rng.uniform(0.02, 0.15, 2)
        out += np.sin(2 * np.pi * (fu * u + fv * v) + rng.uniform(0, 2 * np.pi))
    return out


@pytest.mark.parametrize("true_shift", [-7.0, -2.5, 0.0, 1.3, 6.0])
def test_horizontal_shift_recovers_synthetic_shifts(true_shift):
    wide = smooth_texture(24, 120)
    u = np.arange(20, 100, dtype=np.float64)
    # b[:, u] = a[:, u - s]: content moved s pixels to the right.
    a = np.stack([np.interp(u, np.arange(120), row) for row in wide])
    b = np.stack([np.interp(u - true_shift, np.arange(120), row) for row in wide])
    assert horizontal_shift(a, b, max_shift=10) == pytest.approx(true_shift, abs=0.15)
    assert horizontal_shift(b, a, max_shift=10) == pytest.approx(-true_shift, abs=0.15)
    assert horizontal_shift(a, 0.5 * b + 40.0, max_shift=10) == pytest.approx(true_shift, abs=0.15)  # gain-proof


def test_horizontal_shift_edge_cases():
    flat = np.full((8, 40), 7.0)
    assert horizontal_shift(flat, flat, max_shift=5) == 0.0
    with pytest.raises(ValueError, match="max_shift"):
        horizontal_shift(flat, flat, max_shift=20)
    with pytest.raises(ValueError, match="same size"):
        horizontal_shift(flat, flat[:, :30], max_shift=5)


def test_turn_shift_reads_only_the_upper_half():
    texture = smooth_texture(40, 160, seed=1)
    a = texture[:, 20:140].copy()
    b = texture[:, 26:146].copy()  # the far scene pans 6 px left...
    a[20:] = smooth_texture(20, 120, seed=2)  # ...while the lower half (road) is unrelated
    b[20:] = smooth_texture(20, 120, seed=3)
    assert turn_shift(a, b, max_shift=12) == pytest.approx(-6.0, abs=0.2)


def test_turning_repeats_counts():
    turning = np.array([False] * 8 + [True] * 3)
    # 3 of 11 turn; for 40 % we need round(0.4 * 8 / 0.6) = 5 turning samples: copies 2, 2, 1.
    np.testing.assert_array_equal(turning_repeats(turning, 0.4, 10), [1] * 8 + [2, 2, 1])
    np.testing.assert_array_equal(turning_repeats(turning, 0.2, 10), [1] * 11)  # already 27 %
    np.testing.assert_array_equal(turning_repeats(turning, 0.9, 4), [1] * 8 + [4, 4, 4])  # capped
    np.testing.assert_array_equal(turning_repeats(np.zeros(5, bool), 0.4, 10), [1] * 5)
    with pytest.raises(ValueError, match="turn_fraction"):
        turning_repeats(turning, 1.0, 10)


def test_criterion_finds_exactly_the_panned_pairs(root):
    ds = dataset(root)
    assert np.flatnonzero(ds.is_turning).tolist() == TURNING_PAIRS
    # 8 native px = 4 px at the network size; content moves left when the window moves right.
    np.testing.assert_allclose(ds.turn_shifts[TURNING_PAIRS], [-4.0, 4.0, -4.0], atol=0.25)
    np.testing.assert_allclose(ds.turn_scores[TURNING_PAIRS], math.degrees(math.atan(4 / 100)), atol=0.15)
    straight = np.setdiff1d(np.arange(len(INCREMENTS)), TURNING_PAIRS)
    assert np.all(ds.turn_scores[straight] < 0.5)


def test_rotation_augmentation_raises_the_share_of_turning_samples(root):
    plain = dataset(root)
    augmented = dataset(root, augment=True, turn_fraction=0.4)
    share_before = np.isin(plain.sample_pairs, TURNING_PAIRS).mean()
    share_after = np.isin(augmented.sample_pairs, TURNING_PAIRS).mean()
    assert len(plain) == 11 and len(augmented) == 13  # 8 straight + 5 turning samples
    assert share_before == pytest.approx(3 / 11) and share_after == pytest.approx(5 / 13)
    assert abs(share_after - 0.4) < 1 / len(augmented)
    # Every sample index is served, and the repeats are real samples of the turning pairs.
    pair_frames = sorted(min(int(augmented[i]["frame_k"]), int(augmented[i]["frame_k1"])) for i in range(13))
    assert pair_frames == sorted(list(range(11)) + [2, 6])  # pairs 2 and 6 get the two extra copies
    assert len(dataset(root, augment=True, rotation_aug=False)) == 11


@pytest.mark.skipif(not MONO01.is_dir(), reason=f"real KITTI seq 01 frames not found at {MONO01}")
def test_criterion_on_real_kitti_turn_agrees_with_gt_yaw():
    """KITTI 01 frames 0-30 are a right turn of 1.9-2.7 deg/frame (GT); the images alone must say so."""
    files = sorted((MONO01 / "image_l").glob("*.png"))
    frames = [resize_image(read_image(f, grayscale=True), 416, 128) for f in files]
    fx = 718.856 * 416 / 1241
    shifts = np.array([turn_shift(a, b, max_shift=34) for a, b in zip(frames[:-1], frames[1:])])
    poses = read_poses(MONO01 / "poses.txt")[: len(files)]
    relative = np.linalg.inv(poses[:-1]) @ poses[1:]
    gt_yaw = np.degrees(np.arctan2(relative[:, 0, 2], relative[:, 2, 2]))
    estimated_yaw = np.degrees(np.arctan(-shifts / fx))  # shift ~= -fx * tan(yaw)
    assert np.all(gt_yaw > 1.9)
    assert np.all(estimated_yaw > 1.0)  # every pair is "turning" at the 1 deg default
    ratio = estimated_yaw / gt_yaw  # far-scene parallax of the turning car inflates it a little
    assert np.all((ratio > 0.8) & (ratio < 1.6)), ratio.round(2)


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------


def test_empty_sequence_list_names_the_argument(root):
    with pytest.raises(DataError, match=r"'sequences' is empty; name at least one of 00"):
        StereoPairDataset(root, [], size=NET)
    with pytest.raises(ValueError, match="list of sequence names"):
        StereoPairDataset(root, "00", size=NET)


def test_sequence_with_one_frame_names_the_folder(tmp_path):
    seq = make_panning_sequence(tmp_path, increments=[])
    with pytest.raises(DataError, match=re.escape(str(seq / "image_2")) + r": 1 frame\(s\)"):
        StereoPairDataset(tmp_path, ["00"], size=NET)


def test_left_right_size_mismatch_reaches_the_dataset(root):
    bad = root / "sequences" / "00" / "image_3" / "000000.png"
    write_image(bad, np.zeros((64, 100, 3), dtype=np.uint8))
    with pytest.raises(DataError, match=re.escape(str(bad)) + ": size 100x64 differs"):
        dataset(root)


def test_corrupt_frame_fails_at_construction_with_cache(root):
    bad = root / "sequences" / "00" / "image_3" / "000005.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(DataError, match=re.escape(str(bad))):
        dataset(root)


def test_bad_arguments(root):
    with pytest.raises(ValueError, match="size"):
        StereoPairDataset(root, ["00"], size=(64, 0))
    with pytest.raises(ValueError, match="photometric_prob"):
        dataset(root, photometric_prob=1.5)
    with pytest.raises(ValueError, match="turn_fraction"):
        dataset(root, turn_fraction=1.0)
    with pytest.raises(ValueError, match="seed"):
        dataset(root, seed=-1)
    ds = dataset(root)
    with pytest.raises(ValueError, match="epoch"):
        ds.set_epoch(-1)
    with pytest.raises(IndexError):
        ds[len(ds)]
    assert_samples_equal(ds[-1], ds[len(ds) - 1])


def test_mirrored_sample_is_a_consistent_rig_with_mirrored_motion(tmp_path):
    """Mirroring must keep the geometry valid: on the synthetic world's exact GT, the stereo and
    temporal warps of a mirrored sample are as good as of the original, and its GT yaw flips."""
    import math

    from undeepvo.geometry.pose import matrix_to_euler
    from undeepvo.losses.terms import spatial_photometric_loss, stereo_disparities, temporal_losses
    from undeepvo.synth import synthesize
    from undeepvo.synth.render import render_views, stereo_poses
    from undeepvo.synth.world import build_world

    root = tmp_path / "world"
    synthesize(root, sequences=["00"], frames=20, size=(208, 64), seed=3, progress=False)
    plain = StereoPairDataset(root, ["00"], size=(208, 64), augment=True, photometric_prob=0.0, rotation_aug=False, include_gt=True, flip_prob=0.0)
    mirrored = StereoPairDataset(root, ["00"], size=(208, 64), augment=True, photometric_prob=0.0, rotation_aug=False, include_gt=True, flip_prob=1.0)
    k = 12
    a, m = plain[k], mirrored[k]
    assert bool(m["flipped"]) and not bool(a["flipped"])
    torch.testing.assert_close(m["left_k"], a["right_k"].flip(-1))
    assert float(m["K"][0, 2]) == pytest.approx(207 - float(a["K"][0, 2]))
    yaw = lambda T: float(matrix_to_euler(T[None, :3, :3])[0, 1])  # noqa: E731
    assert yaw(m["gt_T_k_k1"]) == pytest.approx(-yaw(a["gt_T_k_k1"]), abs=1e-6)

    # Exact depth of the right camera (the mirrored sample's left) from the renderer.
    world, route = build_world(3, "00", 20)
    from undeepvo.synth.writer import synth_camera

    cam = synth_camera(208, 64)
    T = np.concatenate([stereo_poses(route.T_world_cam0[i], 0.06, 0.54) for i in (k, k + 1)])
    _, depth = render_views(world, T, cam)  # left_k, right_k, left_k1, right_k1
    depth = torch.where(torch.isfinite(depth), depth, torch.full_like(depth, 1000.0))[:, None]

    def errors(sample, d_left_k, d_right_k, d_left_k1):
        dl, dr = stereo_disparities(d_left_k, d_right_k, sample["K"][None], sample["baseline"][None])
        spatial = float(spatial_photometric_loss(sample["left_k"][None], sample["right_k"][None], dl, dr)[0])
        temporal = float(temporal_losses(sample["left_k"][None], sample["left_k1"][None], d_left_k, d_left_k1,
                                         sample["gt_T_k_k1"][None], sample["K"][None])[0])
        return spatial, temporal

    plain_err = errors(a, depth[0:1], depth[1:2], depth[2:3])
    mirror_err = errors(m, depth[1:2].flip(-1), depth[0:1].flip(-1), depth[3:4].flip(-1))
    for p, q in zip(plain_err, mirror_err):
        assert q < 1.5 * p + 0.01, (plain_err, mirror_err)
    # And a wrong (unmirrored) pose on the mirrored sample is clearly worse when the car turns.
    if abs(yaw(a["gt_T_k_k1"])) > math.radians(0.5):
        wrong = dict(m, gt_T_k_k1=a["gt_T_k_k1"])
        assert errors(wrong, depth[1:2].flip(-1), depth[0:1].flip(-1), depth[3:4].flip(-1))[1] > mirror_err[1]
