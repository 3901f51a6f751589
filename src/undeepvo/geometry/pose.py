"""Rigid transforms and the Euler-angle parametrisation used by the pose network.

Euler convention: ``angles = (rx, ry, rz)`` in radians, ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``
(rotations about the camera's fixed x, y and z axes, applied in that order). For a forward-facing
car camera ``ry`` is yaw (heading), ``rx`` is pitch and ``rz`` is roll. A pose vector is
``(tx, ty, tz, rx, ry, rz)``: metres then radians.
"""

from __future__ import annotations

import numpy as np
import torch


def _check_last(x: torch.Tensor, n: int, name: str) -> None:
    if x.shape[-1] != n:
        raise ValueError(f"{name} must have last dimension {n}, got shape {tuple(x.shape)}")


def euler_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from Euler angles.

    Args:
        angles: ``(..., 3)`` as ``(rx, ry, rz)`` in radians.

    Returns:
        ``(..., 3, 3)`` rotation ``Rz @ Ry @ Rx``.
    """
    _check_last(angles, 3, "angles")
    rx, ry, rz = angles.unbind(-1)
    cx, sx = torch.cos(rx), torch.sin(rx)
    cy, sy = torch.cos(ry), torch.sin(ry)
    cz, sz = torch.cos(rz), torch.sin(rz)
    # Expanded product Rz(rz) @ Ry(ry) @ Rx(rx).
    r00 = cz * cy
    r01 = cz * sy * sx - sz * cx
    r02 = cz * sy * cx + sz * sx
    r10 = sz * cy
    r11 = sz * sy * sx + cz * cx
    r12 = sz * sy * cx - cz * sx
    r20 = -sy
    r21 = cy * sx
    r22 = cy * cx
    rows = [
        torch.stack([r00, r01, r02], -1),
        torch.stack([r10, r11, r12], -1),
        torch.stack([r20, r21, r22], -1),
    ]
    return torch.stack(rows, -2)


def matrix_to_euler(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`euler_to_matrix` for ``|ry| < pi/2``.

    Args:
        R: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 3)`` angles ``(rx, ry, rz)``.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be (..., 3, 3), got {tuple(R.shape)}")
    ry = torch.asin(torch.clamp(-R[..., 2, 0], -1.0, 1.0))
    rx = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    rz = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.stack([rx, ry, rz], -1)


def pose_vec_to_matrix(pose_vec: torch.Tensor) -> torch.Tensor:
    """Homogeneous transforms from pose vectors.

    Args:
        pose_vec: ``(B, 6)`` as ``(tx, ty, tz, rx, ry, rz)``.

    Returns:
        ``(B, 4, 4)`` transform ``[R | t; 0 0 0 1]``.
    """
    _check_last(pose_vec, 6, "pose_vec")
    R = euler_to_matrix(pose_vec[..., 3:])
    t = pose_vec[..., :3, None]
    top = torch.cat([R, t], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def matrix_to_pose_vec(T: torch.Tensor) -> torch.Tensor:
    """Pose vectors ``(B, 6)`` from transforms ``(B, 4, 4)`` (inverse of :func:`pose_vec_to_matrix`)."""
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must be (..., 4, 4), got {tuple(T.shape)}")
    return torch.cat([T[..., :3, 3], matrix_to_euler(T[..., :3, :3])], -1)


def invert_se3(T: torch.Tensor) -> torch.Tensor:
    """Invert rigid transforms in closed form: ``T_b_a = invert_se3(T_a_b)``.

    Args:
        T: ``(..., 4, 4)`` rigid transforms.

    Returns:
        ``(..., 4, 4)`` inverses, ``[R^T | -R^T t]``.
    """
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must be (..., 4, 4), got {tuple(T.shape)}")
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ t], -1)
    return torch.cat([top, T[..., 3:, :]], -2)


def rotation_to_quaternion(R) -> np.ndarray:
    """Unit quaternions ``(N, 4)`` as ``(qx, qy, qz, qw)`` (TUM order) with ``qw >= 0``, float64.

    Args:
        R: ``(N, 3, 3)`` rotation matrices (numpy or torch).

    kornia's conversion (Shepperd-style: the largest diagonal combination under the square root,
    so accurate at every angle, half turns included); the sign is fixed because ``q`` and ``-q``
    are the same rotation and TUM files conventionally carry ``qw >= 0``.
    """
    from kornia.geometry.conversions import rotation_matrix_to_quaternion

    R = torch.as_tensor(np.asarray(R, dtype=np.float64))
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"R must be (N, 3, 3), got {tuple(R.shape)}")
    q = rotation_matrix_to_quaternion(R, eps=1e-300).numpy()[:, [1, 2, 3, 0]]  # kornia: (w, x, y, z)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def quaternion_to_rotation(q) -> np.ndarray:
    """Rotations ``(N, 3, 3)`` float64 from quaternions ``(N, 4)`` ``(qx, qy, qz, qw)`` (normalised first)."""
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"q must be (N, 4), got {q.shape}")
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return quaternion_to_rotation_matrix(torch.from_numpy(q[:, [3, 0, 1, 2]])).numpy()
