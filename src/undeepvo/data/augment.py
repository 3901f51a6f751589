"""UnDeepVO's training-time augmentation, as pure functions.

* Photometric: random brightness, gamma and per-channel colour gains, drawn once per sample and applied
  identically to all four images of a stereo-temporal sample, so left-right and temporal photometric
  consistency (which the losses rely on) is preserved.
* Rotational: KITTI is mostly driven straight, so the paper raises the share of turning pairs. Whether a
  pair turns is decided from the images alone (never from GT poses): for a forward-looking car camera the
  far scene in the upper half of the image (sky, buildings) moves horizontally by about ``fx * tan(yaw)``
  between frames, while forward translation moves it radially, which averages out to ~0 horizontal shift.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

PHOTOMETRIC_RANGE = (0.9, 1.1)  # brightness, gamma and colour gains are all drawn from this range


class PhotometricParams(NamedTuple):
    """One draw of photometric augmentation; ``photometric_augment(images, *params)`` applies it."""

    brightness: float
    gamma: float
    colour: np.ndarray  # (3,) per-channel gains


def sample_photometric_params(rng: np.random.Generator) -> PhotometricParams:
    """Draw brightness, gamma and ``(3,)`` colour gains uniformly in ``[0.9, 1.1]``."""
    lo, hi = PHOTOMETRIC_RANGE
    return PhotometricParams(
        brightness=float(rng.uniform(lo, hi)),
        gamma=float(rng.uniform(lo, hi)),
        colour=rng.uniform(lo, hi, size=3),
    )


def photometric_augment(images: torch.Tensor, brightness: float, gamma: float, colour) -> torch.Tensor:
    """Apply the same gamma, brightness and colour gains to every image, then clamp to ``[0, 1]``.

    Args:
        images: ``(N, 3, H, W)`` float in ``[0, 1]`` (e.g. the four images of one sample).
        brightness: global gain.
        gamma: exponent (``x ** gamma``; applied first, on the un-scaled intensities).
        colour: ``(3,)`` per-channel gains (sequence, array or tensor).

    Returns:
        ``(N, 3, H, W)`` tensor of the same dtype, in ``[0, 1]``.
    """
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (N, 3, H, W), got {tuple(images.shape)}")
    gains = torch.as_tensor(np.asarray(colour, dtype=np.float64), dtype=images.dtype, device=images.device)
    if gains.shape != (3,):
        raise ValueError(f"colour must have 3 gains, got shape {tuple(gains.shape)}")
    out = images.clamp(0.0, 1.0) ** gamma  # clamp first: a negative base with a fractional exponent is nan
    out = out * (brightness * gains.view(1, 3, 1, 1))
    return out.clamp(0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Turning criterion
# ---------------------------------------------------------------------------------------------


def horizontal_shift(grey_a: np.ndarray, grey_b: np.ndarray, max_shift: int) -> float:
    """Global horizontal shift (pixels) that best aligns ``grey_b`` with ``grey_a``.

    The result ``s`` means ``grey_b[:, u] ~= grey_a[:, u - s]``: content moved ``s`` pixels to the right
    from a to b. Every integer shift in ``[-max_shift, max_shift]`` is scored by the normalised
    cross-correlation of the overlapping columns (robust to brightness changes between frames); the best
    one is refined to sub-pixel precision with a parabola through its neighbours.

    Args:
        grey_a, grey_b: ``(H, W)`` greyscale images of the same size (any real dtype).
        max_shift: largest shift tried, ``0 <= max_shift < W // 2`` so at least half the columns overlap.

    Returns:
        The shift in pixels (float). 0.0 for textureless images, where no shift is measurable.
    """
    a = np.asarray(grey_a, dtype=np.float64)
    b = np.asarray(grey_b, dtype=np.float64)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"grey_a and grey_b must be (H, W) of the same size, got {a.shape} and {b.shape}")
    width = a.shape[1]
    max_shift = int(max_shift)
    if not 0 <= max_shift < max(1, width // 2):
        raise ValueError(f"max_shift must be in [0, {width // 2}) for width {width}, got {max_shift}")
    shifts = np.arange(-max_shift, max_shift + 1)
    scores = np.array([_ncc(b[:, max(0, s) : width + min(0, s)], a[:, max(0, -s) : width - max(0, s)]) for s in shifts])
    if not np.any(np.isfinite(scores)):
        return 0.0
    best = int(np.nanargmax(scores))
    offset = 0.0
    if 0 < best < len(shifts) - 1 and np.all(np.isfinite(scores[best - 1 : best + 2])):
        left, centre, right = scores[best - 1 : best + 2]
        curvature = left - 2.0 * centre + right
        if curvature < 0:  # a proper maximum; otherwise keep the integer shift
            offset = float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5))
    return float(shifts[best]) + offset


def _ncc(x: np.ndarray, y: np.ndarray) -> float:
    """Normalised cross-correlation of two equally shaped arrays; nan when either is constant."""
    x = x - x.mean()
    y = y - y.mean()
    denom = math.sqrt(float((x * x).sum()) * float((y * y).sum()))
    return float((x * y).sum()) / denom if denom > 1e-12 else float("nan")


def turn_shift(image_a: np.ndarray, image_b: np.ndarray, max_shift: int, analysis_width: int = 208) -> float:
    """Horizontal image motion between two frames, measured on the upper half (the far scene).

    The images are converted to grey and block-averaged down to about ``analysis_width`` columns (speed,
    and robustness to fine texture) before :func:`horizontal_shift`; the result is in input pixels.

    Args:
        image_a, image_b: ``(H, W)`` or ``(H, W, C)`` images of the same size (uint8 or float).
        max_shift: largest shift tried, in input pixels.
        analysis_width: target width of the downsampled images.

    Returns:
        The shift ``s`` in input pixels (``b[:, u] ~= a[:, u - s]``); ``|s| ~= fx * tan(|yaw|)``.
    """
    if np.shape(image_a) != np.shape(image_b):
        raise ValueError(f"images differ in shape: {np.shape(image_a)} and {np.shape(image_b)}")
    factor = max(1, int(np.shape(image_a)[1]) // int(analysis_width))
    small_a, small_b = (_upper_half_grey(im, factor) for im in (image_a, image_b))
    max_small = min(int(math.ceil(max_shift / factor)), small_a.shape[1] // 2 - 1)
    return horizontal_shift(small_a, small_b, max(0, max_small)) * factor


def _upper_half_grey(image: np.ndarray, factor: int) -> np.ndarray:
    """``(H, W[, C])`` -> ``(H/2/factor, W/factor)`` float64 grey, block-averaged by ``factor``."""
    im = np.asarray(image, dtype=np.float64)
    if im.ndim == 3:
        im = im.mean(axis=2)
    im = im[: im.shape[0] // 2]
    h, w = (im.shape[0] // factor) * factor, (im.shape[1] // factor) * factor
    return im[:h, :w].reshape(h // factor, factor, w // factor, factor).mean(axis=(1, 3))


def turning_repeats(is_turning: np.ndarray, turn_fraction: float, max_repeat: int) -> np.ndarray:
    """How many times each pair appears per epoch so that turning pairs make up ``turn_fraction``.

    Straight pairs appear once. If turning pairs are already at least ``turn_fraction`` of the pairs,
    nothing is repeated. Otherwise the ``T`` turning pairs share ``round(f * S / (1 - f))`` slots as evenly
    as possible (the earlier ones get the remainder), each at most ``max_repeat`` times, so a handful of
    turns in a long straight drive is not repeated hundreds of times.

    Args:
        is_turning: ``(P,)`` bool, one per pair.
        turn_fraction: wanted share of turning samples, in ``[0, 1)``.
        max_repeat: cap on the copies of one pair (>= 1).

    Returns:
        ``(P,)`` int64 counts, >= 1.
    """
    is_turning = np.asarray(is_turning, dtype=bool)
    if not 0.0 <= turn_fraction < 1.0:
        raise ValueError(f"turn_fraction must be in [0, 1), got {turn_fraction}")
    if max_repeat < 1:
        raise ValueError(f"max_repeat must be >= 1, got {max_repeat}")
    counts = np.ones(is_turning.shape, dtype=np.int64)
    n_turn = int(is_turning.sum())
    n_straight = is_turning.size - n_turn
    if n_turn == 0:
        return counts
    wanted = int(round(turn_fraction * n_straight / (1.0 - turn_fraction)))
    if wanted <= n_turn:
        return counts
    base, extra = divmod(wanted, n_turn)
    per_turn = np.full(n_turn, base, dtype=np.int64)
    per_turn[:extra] += 1
    counts[is_turning] = np.minimum(per_turn, max_repeat)
    return counts
