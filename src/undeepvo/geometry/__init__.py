"""Differentiable camera geometry: pure functions on tensors plus small value objects."""

from undeepvo.geometry.camera import Camera, scale_intrinsics
from undeepvo.geometry.pose import (
    euler_to_matrix,
    invert_se3,
    matrix_to_euler,
    pose_vec_to_matrix,
    matrix_to_pose_vec,
)
from undeepvo.geometry.warp import (
    backproject,
    project,
    transform_points,
    sample_image,
    warp_with_pose,
    warp_stereo,
    depth_to_disparity,
)

__all__ = [
    "Camera",
    "scale_intrinsics",
    "euler_to_matrix",
    "invert_se3",
    "matrix_to_euler",
    "pose_vec_to_matrix",
    "matrix_to_pose_vec",
    "backproject",
    "project",
    "transform_points",
    "sample_image",
    "warp_with_pose",
    "warp_stereo",
    "depth_to_disparity",
]
