"""Data layer: KITTI odometry readers, the training dataset and its augmentation."""

from undeepvo.data.augment import photometric_augment, sample_photometric_params, turn_shift
from undeepvo.data.dataset import StereoPairDataset
from undeepvo.data.kitti import (
    KittiCalib,
    KittiSequence,
    read_calib,
    read_depth_png,
    read_image,
    read_poses,
    read_times,
    write_calib,
    write_depth_png,
    write_poses,
    write_times,
)

__all__ = [
    "StereoPairDataset",
    "photometric_augment",
    "sample_photometric_params",
    "turn_shift",
    "KittiCalib",
    "KittiSequence",
    "read_calib",
    "read_depth_png",
    "read_image",
    "read_poses",
    "read_times",
    "write_calib",
    "write_depth_png",
    "write_poses",
    "write_times",
]
