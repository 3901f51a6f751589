"""Pinhole camera value object and intrinsics scaling.

Resizing convention: images are resized with ``align_corners=False`` semantics (pixel areas, not
pixel centres, are stretched). A pixel centre ``u`` maps to ``(u + 0.5) * s - 0.5``, so the
principal point scales as ``c' = (c + 0.5) * s - 0.5`` while focal lengths scale as ``f' = f * s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    def to_dict(self) -> dict:
        """``{"fx", "fy", "cx", "cy", "width", "height"}``: plain floats and ints (JSON, checkpoints)."""
        return {"fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy),
                "width": int(self.width), "height": int(self.height)}

    @classmethod
    def from_dict(cls, values: dict) -> "Camera":
        """Inverse of :meth:`to_dict`."""
        return cls(float(values["fx"]), float(values["fy"]), float(values["cx"]), float(values["cy"]),
                   int(values["width"]), int(values["height"]))

    @classmethod
    def from_K(cls, K, width: int, height: int) -> "Camera":
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera after resizing its images to ``width x height`` pixels."""
        sx = width / self.width
        sy = height / self.height
        return Camera(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            int(width),
            int(height),
        )

    def scaled(self, s: float) -> "Camera":
        """The camera for an image pyramid level: both sides multiplied by ``s`` (e.g. 0.5)."""
        return self.resized(max(1, round(self.width * s)), max(1, round(self.height * s)))

    @property
    def K(self) -> np.ndarray:
        """``(3, 3)`` float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def K_tensor(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """``(3, 3)`` intrinsic matrix as a tensor."""
        return torch.as_tensor(self.K, dtype=dtype, device=device)


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Scale a batch of intrinsic matrices for images resized by ``(sx, sy)``.

    Args:
        K: ``(B, 3, 3)`` or ``(3, 3)`` intrinsics.
        sx, sy: width and height scale factors (new / old).

    Returns:
        Tensor of the same shape, following the module's resizing convention.
    """
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be (..., 3, 3), got {tuple(K.shape)}")
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out
