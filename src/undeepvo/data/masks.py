"""Pixel masks of a camera: where its images show the scene, for the image losses.

Two parts of a real image are not scene that a depth or a pose could explain:

* the black borders that rectification leaves where no source pixel maps (a rig rectified with
  ``undeepvo prepare``; KITTI's rectified "sync" images are cropped and have none);
* the car's own bonnet at the bottom of the image, which moves with the camera (KITTI's cameras,
  on the roof, do not see it; many dashcams do).

Both are fixed in the image, so one mask per camera serves a whole sequence. Masks are ``(H, W)``
float32, 1 where the camera sees the scene and 0 elsewhere; the losses drop a pixel whose target
or source position is masked (:mod:`undeepvo.losses.terms`).
"""

from __future__ import annotations

import numpy as np

BLACK_LEVEL = 2  # 0-255: a pixel at or below this in every channel is black
BLACK_SHARE = 0.9  # a pixel black in at least this share of the frames is a border pixel
MASK_FRAMES = 32  # frames (evenly spread) that decide a sequence's border mask


def border_mask(frames: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool, False where the frames are black nearly always (rectification borders).

    A pixel of a dark scene is black in some frames, not in 90 % of them; a border pixel is
    black in all.

    Args:
        frames: ``(N, H, W)`` or ``(N, H, W, C)`` uint8, a sample of one camera's frames.
    """
    frames = np.asarray(frames)
    if frames.ndim == 3:
        frames = frames[..., None]
    if frames.ndim != 4 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be (N, H, W) or (N, H, W, C) uint8 with N >= 1, got {frames.shape} {frames.dtype}")
    black = (frames <= BLACK_LEVEL).all(axis=-1)  # (N, H, W)
    return black.mean(axis=0) < BLACK_SHARE


def bonnet_mask(height: int, width: int, share: float) -> np.ndarray:
    """``(height, width)`` bool, False on the bottom ``share`` of the rows (where a bonnet is in view)."""
    if not 0.0 <= share < 1.0:
        raise ValueError(f"bonnet share must be in [0, 1), got {share}")
    mask = np.ones((height, width), dtype=bool)
    rows = int(round(share * height))
    if rows:
        mask[height - rows :] = False
    return mask


def camera_mask(frames: np.ndarray, bonnet_share: float = 0.0) -> np.ndarray:
    """The pixel mask of one camera: ``(H, W)`` float32, 1 where it sees the scene.

    Args:
        frames: ``(N, H, W[, C])`` uint8 sample of its frames (see :func:`border_mask`).
        bonnet_share: share of the rows at the bottom to leave out (see :func:`bonnet_mask`).
    """
    border = border_mask(frames)
    return (border & bonnet_mask(*border.shape, bonnet_share)).astype(np.float32)


def sample_indices(count: int, limit: int = MASK_FRAMES) -> np.ndarray:
    """At most ``limit`` frame indices spread evenly over ``count`` frames (first and last included)."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    return np.unique(np.linspace(0, count - 1, min(count, limit)).round().astype(np.int64))
