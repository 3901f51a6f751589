"""Training on real raw stereo: exposure compensation, camera pixel masks (borders, bonnet),
stationary pairs, raw roots as training data, GT poses of raw drives from their oxts, and
fine-tuning at another input size."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REAL, make_tiny_kitti, require, tiny_config
from test_dataset import NET, make_panning_sequence
from undeepvo.config import resolve_config
from undeepvo.data.dataset import StereoPairDataset, motion_score, thin_stationary
from undeepvo.data.kitti import read_image, write_image
from undeepvo.data.kitti_raw import RawDrive, find_drives, is_raw_root
from undeepvo.data.masks import BLACK_LEVEL, border_mask, bonnet_mask, camera_mask, sample_indices
from undeepvo.errors import ConfigError, DataError
from undeepvo.geometry.warp import warp_stereo
from undeepvo.losses.photometric import exposure_gain, masked_photometric_loss
from undeepvo.losses.terms import spatial_photometric_loss, temporal_losses
from undeepvo.synth.raw_writer import write_raw_drive
from undeepvo.training.trainer import Trainer, train

DRIVE_0001 = REAL / "kitti_raw_2011_09_26_drive_0001_sync"
DRIVE_0001_NAME = "2011_09_26/2011_09_26_drive_0001_sync"


def _textured(B=1, H=24, W=48, seed=0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    coarse = torch.rand(B, 3, H // 4, W // 4, generator=generator)
    return torch.nn.functional.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=False).clamp(0.05, 0.95)


# ---------------------------------------------------------------------------------------------
# Exposure
# ---------------------------------------------------------------------------------------------


def test_exposure_gain_is_the_ratio_of_means_per_channel_and_detached():
    target = _textured()
    darker = target * torch.tensor([0.8, 0.9, 1.1]).view(1, 3, 1, 1)
    darker.requires_grad_(True)
    valid = torch.ones(1, 1, 24, 48, dtype=torch.bool)
    gain = exposure_gain(darker, target, valid)
    np.testing.assert_allclose(gain.flatten().numpy(), [1 / 0.8, 1 / 0.9, 1 / 1.1], rtol=1e-5)
    assert not gain.requires_grad
    assert torch.equal(exposure_gain(darker, target, torch.zeros_like(valid)), torch.ones(1, 3, 1, 1))  # no valid pixel
    assert float(exposure_gain(target * 0.1, target, valid).min()) == 2.0  # clamped to the range


def test_exposure_compensation_removes_a_global_brightness_difference_only():
    target = _textured()
    valid = torch.ones(1, 1, 24, 48, dtype=torch.bool)
    darker = target * 0.85
    plain = float(masked_photometric_loss(darker, target, valid))
    # SSIM is nearly blind to a gain; the L1 part (weight 0.15) is not.
    assert plain > 0.01 and float(masked_photometric_loss(darker, target, valid, exposure=True)) < 1e-4
    # A misaligned view stays wrong: the gain cannot explain structure.
    shifted = torch.roll(target, 3, dims=-1)
    assert float(masked_photometric_loss(shifted, target, valid, exposure=True)) > 0.5 * float(
        masked_photometric_loss(shifted, target, valid))


def test_stereo_loss_with_exposure_keeps_its_minimum_at_the_true_disparity_under_a_gain():
    H, W, d = 24, 48, 4.0
    left = _textured(H=H, W=W + 8)[..., :W].contiguous()
    right, _ = warp_stereo(_textured(H=H, W=W + 8), torch.full((1, 1, H, W), -d), target_is_left=True)
    right = right * 0.85  # the right camera is darker
    losses = {}
    for candidate in (2.0, 3.0, 4.0, 5.0, 6.0):
        disp = torch.full((1, 1, H, W), candidate)
        losses[candidate] = float(spatial_photometric_loss(left, right, disp, disp, exposure=True)[0])
    assert min(losses, key=losses.get) == d


# ---------------------------------------------------------------------------------------------
# Pixel masks
# ---------------------------------------------------------------------------------------------


def test_border_and_bonnet_masks():
    frames = np.full((10, 8, 12, 3), 120, dtype=np.uint8)
    frames[:, :, :2] = 0  # a rectification border: black in every frame
    frames[:3, 5:, 6:] = BLACK_LEVEL  # a dark scene in 3 of 10 frames is not a border
    mask = border_mask(frames)
    assert not mask[:, :2].any() and mask[:, 2:].all()
    assert bonnet_mask(10, 4, 0.2).sum(axis=1).tolist() == [4] * 8 + [0, 0]
    both = camera_mask(frames, bonnet_share=0.25)
    assert both.dtype == np.float32 and both[6:].sum() == 0 and both[:6, 2:].min() == 1
    assert sample_indices(100, 5).tolist() == [0, 25, 50, 74, 99] and sample_indices(3).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="uint8"):
        border_mask(frames.astype(np.float32))


def test_masked_pixels_do_not_count_in_the_stereo_and_temporal_terms():
    """A bonnet-like band of noise at the bottom of every image: without masks it costs, with them not."""
    H, W, d = 24, 48, 4.0
    scene = _textured(H=H, W=W + 8)
    left = scene[..., :W].contiguous()
    right, _ = warp_stereo(scene, torch.full((1, 1, H, W), -d), target_is_left=True)
    noise = torch.rand(2, 3, 6, W, generator=torch.Generator().manual_seed(1))
    left, right = left.clone(), right.clone()
    left[..., -6:, :], right[..., -6:, :] = noise[:1], noise[1:]
    mask = torch.ones(1, 1, H, W)
    mask[..., -6:, :] = 0
    disp = torch.full((1, 1, H, W), d)
    plain = float(spatial_photometric_loss(left, right, disp, disp)[0])
    masked = float(spatial_photometric_loss(left, right, disp, disp, mask_left=mask, mask_right=mask)[0])
    assert plain > 0.03 and masked < 0.3 * plain
    with pytest.raises(ValueError, match="both camera masks"):
        spatial_photometric_loss(left, right, disp, disp, mask_left=mask)
    # Temporal: a static frame pair whose bonnet band flickers.
    depth = torch.full((1, 1, H, W), 10.0)
    T = torch.eye(4)[None]
    K = torch.tensor([[[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]]])
    other = left.clone()
    other[..., -6:, :] = noise[1:]
    photo, _, _, _ = temporal_losses(left, other, depth, depth, T, K)
    photo_masked, _, _, _ = temporal_losses(left, other, depth, depth, T, K, mask=mask)
    assert float(photo) > 0.03 and float(photo_masked) < 1e-3


def test_dataset_masks_black_borders_and_the_bonnet_and_mirrors_them(tmp_path):
    make_panning_sequence(tmp_path)
    plain = StereoPairDataset(tmp_path, ["00"], size=NET)
    assert not plain.has_masks and "mask_left" not in plain[0]
    for cam in (2, 3):  # black left border on both cameras, as rectification leaves
        for path in sorted((tmp_path / "sequences" / "00" / f"image_{cam}").glob("*.png")):
            image = np.array(read_image(path))
            image[:, :12] = 0
            write_image(path, image)
    data = StereoPairDataset(tmp_path, ["00"], size=NET, mask_bottom=0.25)
    assert data.has_masks
    sample = data[0]
    mask = sample["mask_left"][0]
    assert mask.shape == (NET[1], NET[0]) and sample["mask_right"].shape == (1, NET[1], NET[0])
    assert mask[:, :5].sum() == 0 and mask[: 3 * NET[1] // 4, 7:].min() == 1 and mask[-NET[1] // 4 :].sum() == 0
    flipped = StereoPairDataset(tmp_path, ["00"], size=NET, mask_bottom=0.25, augment=True, flip_prob=1.0,
                                photometric_prob=0.0, rotation_aug=False, static_threshold=0.0)[0]
    assert torch.equal(flipped["mask_left"], sample["mask_right"].flip(-1))
    assert torch.equal(flipped["mask_right"], sample["mask_left"].flip(-1))


# ---------------------------------------------------------------------------------------------
# Stationary pairs
# ---------------------------------------------------------------------------------------------


def test_long_stops_are_thinned_in_training_only(tmp_path):
    # A stop of 5 pairs (0-4), a move, one stationary pair (6), a move.
    make_panning_sequence(tmp_path, increments=[0, 0, 0, 0, 0, 4, 0, 4])
    moving = [5, 7]
    train_set = StereoPairDataset(tmp_path, ["00"], size=NET, augment=True, rotation_aug=False, static_keep=0.5)
    scores = train_set.motion_scores
    assert scores[[0, 1, 2, 3, 4, 6]].max() == 0.0 and scores[moving].min() > 20
    assert train_set.static_pairs.tolist() == [i not in moving for i in range(8)]
    # Every other pair of the long stop, and the lone stationary pair.
    assert sorted(set(train_set.sample_pairs.tolist())) == [0, 2, 4, 5, 6, 7]
    assert len(StereoPairDataset(tmp_path, ["00"], size=NET)) == 8  # validation keeps every pair
    assert len(StereoPairDataset(tmp_path, ["00"], size=NET, augment=True, rotation_aug=False, static_threshold=0)) == 8
    with pytest.raises(ValueError, match="static_keep"):
        StereoPairDataset(tmp_path, ["00"], size=NET, static_keep=0.0)


def test_thinning_restarts_at_each_stop_and_each_sequence():
    static = np.array([1, 1, 1, 1, 0, 1, 1, 1, 1], dtype=bool)
    sequence = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1])
    frame = np.array([0, 1, 2, 3, 4, 5, 6, 0, 1])
    dropped = thin_stationary(static, sequence, frame, keep=1 / 3)
    assert dropped.tolist() == [False, True, True, False, False, False, True, False, True]
    assert not thin_stationary(static, sequence, frame, keep=1.0).any()
    # A gap in the frames (a split list's pairs) also ends a stop.
    assert thin_stationary(np.ones(3, bool), np.zeros(3, int), np.array([0, 5, 6]), keep=0.5).tolist() == [False, False, True]


def test_motion_score_ignores_a_small_moving_object():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
    other = frame.copy()
    other[5:20, 10:30] = rng.integers(0, 256, (15, 20, 3), dtype=np.uint8)  # a car passes, 12 % of the pixels
    assert motion_score(frame, other) == 0.0
    assert motion_score(frame, np.roll(frame, 2, axis=1)) > 30


# ---------------------------------------------------------------------------------------------
# Raw roots as training data
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def raw_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw")
    for drive in (1, 2):
        write_raw_drive(root, frames=5, size=(64, 32), lidar=False, drive=drive, seed=drive)
    return root


def _raw_config(root, *extra):
    # The synthetic drives start from a standstill: their first five frames hold no moving pair.
    return resolve_config("cpu", overrides=["data.size=[64, 32]", "model.width=0.125", "train.batch_size=2",
                                            "train.threads=1", "data.static_threshold=0", f'data.root="{root}"', *extra])


def test_a_raw_root_trains_on_all_its_drives_or_the_ones_named(raw_root, tmp_path):
    assert is_raw_root(raw_root) and not is_raw_root(tmp_path)
    drives = find_drives(raw_root)
    assert [d.split("/")[1] for d in drives] == ["2000_01_01_drive_0001_sync", "2000_01_01_drive_0002_sync"]
    trainer = Trainer(_raw_config(raw_root), tmp_path / "all", progress=False)
    assert [s.name for s in trainer.train_sequences] == drives and len(trainer.dataset.pair_frame) == 8
    named = Trainer(_raw_config(raw_root, 'data.drives=["2000_01_01_drive_0002_sync"]'), tmp_path / "one", progress=False)
    assert [s.name for s in named.train_sequences] == [drives[1]]
    val = Trainer(_raw_config(raw_root, f'data.val_sequences=["{drives[0]}"]'), tmp_path / "val", progress=False)
    assert [s.name for s in val.train_sequences] == [drives[1]] and val.val_sequences == [drives[0]]
    summary = train(_raw_config(raw_root), tmp_path / "run", steps=2, progress=False)
    assert summary["step"] == 2


def test_raw_root_errors_name_what_is_wrong(raw_root, tmp_path):
    with pytest.raises(DataError, match="drive_0009_sync: raw drive folder not found"):
        Trainer(_raw_config(raw_root, 'data.drives=["2000_01_01_drive_0009_sync"]'), tmp_path / "a", progress=False)
    with pytest.raises(DataError, match="validation drive folder not found"):
        Trainer(_raw_config(raw_root, 'data.val_sequences=["2000_01_01/2000_01_01_drive_0007_sync"]'), tmp_path / "b",
                progress=False)
    odometry = make_tiny_kitti(tmp_path / "odometry")
    with pytest.raises(ConfigError, match="data.drives names KITTI raw drives"):
        Trainer(_raw_config(odometry, 'data.drives=["2000_01_01_drive_0001_sync"]'), tmp_path / "c", progress=False)
    with pytest.raises(ConfigError, match="data.static_threshold"):
        resolve_config("cpu", overrides=["data.static_threshold=-1"])


def test_a_raw_drive_has_the_gt_poses_of_its_oxts():
    from undeepvo.data.oxts import drive_ground_truth

    root = require(DRIVE_0001)
    drive = RawDrive(root, DRIVE_0001_NAME)
    left = drive.poses_left()
    assert left.shape == (108, 4, 4)
    np.testing.assert_allclose(left, drive_ground_truth(root, DRIVE_0001_NAME, cam=2), atol=1e-9)
    assert drive.poses is drive.poses  # read once


def test_real_stereo_pairs_of_a_raw_drive_load_for_training():
    root = require(DRIVE_0001)
    drive = RawDrive(root, DRIVE_0001_NAME)
    assert len(drive) == 108 and (drive.width, drive.height) == (1242, 375)
    # The colour pair: P_rect_03 against P_rect_02 (the grey pair, P_rect_01, has 0.5372 m).
    assert drive.baseline == pytest.approx(0.5327, abs=1e-4) and drive.camera.fx == pytest.approx(721.5377)
    left, right = drive.read_left(50), drive.read_right(50)
    assert left.shape == right.shape == (375, 1242, 3) and not np.array_equal(left, right)
    data = StereoPairDataset(root, [drive], size=(256, 80), augment=True, rotation_aug=False, seed=0)
    # A moving car (0.56-1.32 m a frame): no pair is stationary, and the sync images have no border or bonnet.
    assert not data.static_pairs.any() and data.motion_scores.min() > 3.0 and not data.has_masks
    sample = data[3]
    assert sample["left_k"].shape == (3, 80, 256) and float(sample["baseline"]) == pytest.approx(0.5327, abs=1e-4)
    assert float(sample["K"][0, 0]) == pytest.approx(721.5377 * 256 / 1242, rel=1e-6)


def test_validation_on_a_real_raw_drive_scores_its_oxts_trajectory(tmp_path):
    from undeepvo.training.validate import validate_sequences
    from undeepvo.models import build_models

    root = require(DRIVE_0001)
    torch.manual_seed(0)
    depth_net, pose_net = build_models(tiny_config())
    camera = RawDrive(root, DRIVE_0001_NAME).camera.resized(64, 32)
    metrics = validate_sequences(depth_net, pose_net, root, [DRIVE_0001_NAME], camera, (2, 3), "cpu", pose_frames=20)
    assert np.isfinite(metrics["trans_err_m"]) and np.isfinite(metrics["rot_err_deg"])
    assert metrics["trans_err_m"] > 0.3  # a random network against the real motion of ~1 m a frame


# ---------------------------------------------------------------------------------------------
# Fine-tuning at another size
# ---------------------------------------------------------------------------------------------


def test_init_from_at_another_size_loads_what_fits_and_says_so(tmp_path):
    data = make_tiny_kitti(tmp_path / "data", frames=6)
    base = ["model.width=0.125", "train.batch_size=2", "train.threads=1", f'data.root="{data}"']
    first = train(resolve_config("cpu", overrides=["data.size=[64, 32]", *base]), tmp_path / "a", steps=1, progress=False)
    ckpt = first["checkpoint"]
    source = torch.load(ckpt, weights_only=True)["models"]
    config = resolve_config("cpu", overrides=["data.size=[192, 32]", *base, f'train.init_from="{ckpt}"'])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer = Trainer(config, tmp_path / "b", progress=False)
    messages = [str(w.message) for w in caught if "init_from" in str(w.message)]
    assert len(messages) == 1 and "64x32" in messages[0] and "192x32" in messages[0] and "data.size=[64, 32]" in messages[0]
    for name, value in trainer.model.depth_net.state_dict().items():
        assert torch.equal(value, source["depth"][name]), name
    pose = trainer.model.pose_net.state_dict()
    fresh = sorted(name for name in pose if pose[name].shape != source["pose"][name].shape)
    assert fresh == ["rotation_head.0.bias", "rotation_head.0.weight", "translation_head.0.bias",
                     "translation_head.0.weight"] or fresh == ["rotation_head.0.weight", "translation_head.0.weight"]
    assert torch.equal(pose["encoder.0.0.weight"], source["pose"]["encoder.0.0.weight"])
    summary = json.loads(json.dumps(train(config, tmp_path / "c", steps=1, progress=False)))
    assert summary["step"] == 1


def test_finetuning_on_another_dataset_drops_the_old_datasets_sequence_names(raw_root, tmp_path):
    from undeepvo.training.trainer import finetune_config

    data = make_tiny_kitti(tmp_path / "data", frames=6)
    config = resolve_config("cpu", overrides=["data.size=[64, 32]", "model.width=0.125", "train.batch_size=2",
                                              "train.threads=1", f'data.root="{data}"', 'data.train_sequences=["00"]',
                                              'data.val_sequences=["01"]'])
    ckpt = train(config, tmp_path / "a", steps=1, progress=False)["checkpoint"]
    same = finetune_config(ckpt, data_root=data)
    assert same["data"]["train_sequences"] == ["00"] and same["data"]["val_sequences"] == ["01"]
    other = finetune_config(ckpt, data_root=raw_root, overrides=["data.static_threshold=0"])
    assert other["data"]["train_sequences"] is None and other["data"]["val_sequences"] is None
    assert other["data"]["root"] == str(raw_root.resolve()) and other["train"]["init_from"] == str(Path(ckpt).resolve())
    assert train(other, tmp_path / "b", steps=1, progress=False)["step"] == 1  # on the raw root's drives
