"""The training dataset: consecutive stereo pairs ``(k, k+1)`` from KITTI-layout sequences.

A sample is the paper's sequence of length 2: left and right images at frames ``k`` and ``k+1`` of one
sequence, resized to the network size, with the left camera's intrinsics at that size and the stereo
baseline. With ``augment=True`` the paper's augmentation is applied (see :mod:`undeepvo.data.augment`):
photometric jitter on a share of samples, repeats of turning pairs, and random time reversal.

Determinism (exact resume): all randomness of sample ``i`` comes from
``np.random.default_rng([seed, epoch, i])``; the epoch is set with :meth:`StereoPairDataset.set_epoch`.
No global RNG is used, so the same ``(seed, epoch, i)`` gives the same sample in any worker process.
DataLoader workers get a copy of the dataset when an epoch's iterator is created, so call ``set_epoch``
before iterating and do not use ``persistent_workers=True`` (persistent workers keep the old epoch).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from undeepvo.config import DEFAULT_CONFIG, DEFAULT_SIZE
from undeepvo.data.augment import photometric_augment, sample_photometric_params, turn_shift, turning_repeats
from undeepvo.data.kitti import KittiSequence
from undeepvo.data.masks import camera_mask, sample_indices
from undeepvo.errors import DataError
from undeepvo.geometry.camera import Camera

_DATA = DEFAULT_CONFIG["data"]  # the defaults below are the config's, not copies

MAX_YAW_SEARCH_DEG = 8.0  # KITTI GT peaks at 4.8 deg/frame (seqs 00-10); the image estimate reads ~30 % high
TURN_ANALYSIS_WIDTH = 208  # the turning criterion runs on images block-averaged to about this width


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize an 8-bit image with antialiased bilinear filtering (area-like when shrinking).

    Args:
        image: ``(H, W)`` or ``(H, W, C)`` uint8.
        width, height: output size in pixels.

    Returns:
        ``(height, width, C)`` uint8 (``C = 1`` for a 2-D input). Quantising back to uint8 keeps the
        in-memory cache small and makes cached and uncached samples bit-identical.
    """
    array = np.asarray(image)
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3 or array.dtype != np.uint8:
        raise ValueError(f"image must be (H, W) or (H, W, C) uint8, got {array.shape} {array.dtype}")
    if array.shape[:2] == (height, width):
        return np.array(array)  # a writable copy: PIL-backed arrays are read-only
    tensor = torch.tensor(array).permute(2, 0, 1)[None].float()
    resized = F.interpolate(tensor, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    return resized[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def resize_depth(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize of a ``(H, W)`` float32 depth map (0 = no value) to ``(height, width)``.

    Nearest (pixel-centre aligned, ``nearest-exact``) never blends valid depths with the zeros of
    missing ones, which interpolation would turn into false depths.
    """
    tensor = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))[None, None]
    return F.interpolate(tensor, size=(height, width), mode="nearest-exact")[0, 0].numpy()


def motion_score(image_k: np.ndarray, image_k1: np.ndarray) -> float:
    """How much a frame pair changes: the median absolute grey difference, 0-255.

    The median, not the mean: traffic passing a standing car changes a part of the image, the
    car's own motion changes nearly all of it (see ``data.static_threshold`` in the config).

    Args:
        image_k, image_k1: ``(H, W, C)`` uint8 of one size.
    """
    grey_k = np.asarray(image_k, dtype=np.float32).mean(-1)
    grey_k1 = np.asarray(image_k1, dtype=np.float32).mean(-1)
    return float(np.median(np.abs(grey_k1 - grey_k)))


def thin_stationary(static: np.ndarray, sequence: np.ndarray, frame: np.ndarray, keep: float) -> np.ndarray:
    """Which stationary pairs to leave out: ``(P,)`` bool.

    Of each run of consecutive stationary pairs (one stop), the first and then every
    ``round(1 / keep)``-th are kept: a short stop keeps its pairs, a long one only ``keep`` of
    them, so a minute at a red light cannot fill an epoch with copies of one frame, and the pose
    network still sees that a standing car does not move.

    Args:
        static: ``(P,)`` bool, the stationary pairs. sequence, frame: ``(P,)`` each pair's sequence
            and first frame (pairs of one sequence in frame order). keep: in ``(0, 1]``.
    """
    every = max(1, int(round(1.0 / keep)))
    dropped = np.zeros(len(static), dtype=bool)
    position = 0  # index of the pair inside its run of stationary pairs
    for i in range(len(static)):
        consecutive = i > 0 and sequence[i] == sequence[i - 1] and frame[i] == frame[i - 1] + 1 and static[i - 1]
        position = position + 1 if static[i] and consecutive else 0
        dropped[i] = bool(static[i]) and position % every != 0
    return dropped


def _to_float_rgb(image: np.ndarray) -> torch.Tensor:
    """``(H, W, C)`` uint8 (C = 1 or 3) -> ``(3, H, W)`` float32 in ``[0, 1]``."""
    tensor = torch.from_numpy(image).permute(2, 0, 1).float().div_(255.0)
    return tensor.expand(3, -1, -1) if tensor.shape[0] == 1 else tensor


def _pair_starts(seq: KittiSequence) -> np.ndarray:
    """``(P,)`` int64 first frames ``k`` of the pairs ``(k, k+1)`` of ``seq``: its ``pair_starts``, or all."""
    starts = getattr(seq, "pair_starts", None)
    if starts is None:
        return np.arange(len(seq) - 1)
    starts = np.asarray(starts, dtype=np.int64)
    if starts.ndim != 1 or starts.size == 0 or starts.min() < 0 or starts.max() > len(seq) - 2:
        raise DataError(f"{seq.path}: pair_starts must be a non-empty (P,) array in [0, {len(seq) - 2}]")
    return starts


def _check_probability(name: str, value: float) -> float:
    if not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value}")
    return float(value)


class StereoPairDataset(Dataset):
    """Consecutive stereo pairs ``(k, k+1)`` of KITTI-layout sequences, for training and validation.

    Args:
        root: dataset root (holds ``sequences/`` and optionally ``poses/``).
        sequences: sequence names under ``root/sequences``, e.g. ``["00", "01"]``, or sequence objects
            with :class:`KittiSequence`'s interface (any layout, e.g. a KITTI raw
            :class:`~undeepvo.data.kitti_raw.RawDrive`). A sequence whose ``pair_starts`` attribute is a
            ``(P,)`` int array of frames ``k`` gives only the pairs ``(k, k+1)`` (a split list's frames);
            otherwise every consecutive pair.
        size: network input size ``(width, height)``.
        augment: apply the paper's augmentation (training only; off here, on in the trainer from
            ``data.augment``). The other defaults are those of the config (``data.*`` in
            :data:`undeepvo.config.DEFAULT_CONFIG`), so a dataset built directly samples like training.
        photometric_prob: share of samples that get photometric jitter (with ``augment``).
        rotation_aug: repeat turning pairs so they make up about ``turn_fraction`` (with ``augment``).
        turn_fraction: wanted share of turning samples per epoch, in ``[0, 1)``.
        reverse_prob: probability of swapping ``k`` and ``k+1`` (with ``augment``).
        flip_prob: probability of mirroring a sample (with ``augment``): all four images flipped
            left-right and the two cameras swapped, so the rig stays a valid rectified pair and a
            right turn becomes a left turn (``cx -> W - 1 - cx``). Balances turn directions, which
            a synthetic or real training set need not do by itself.
        include_gt: add GT pose and depth (validation and reporting only; training never reads them).
        cache: keep the resized uint8 images in memory (loaded at construction, so DataLoader workers
            share them copy-on-write). Costs ``2 * frames * W * H * C`` bytes; use False for full KITTI.
        seed: base seed (>= 0) of all sample randomness.
        cameras: ``(left, right)`` camera indices, ``(2, 3)`` colour or ``(0, 1)`` grey.
        turn_threshold_deg: a pair is turning when its image-estimated yaw ``atan(|shift| / fx)`` is at
            least this (1 deg: about 18 % of KITTI 00-10 GT pairs).
        max_turn_repeat: at most this many copies of one turning pair per epoch.
        static_threshold: pairs whose :func:`motion_score` is below this are stationary (0: none
            are); with ``augment`` (training), only ``static_keep`` of them are sampled
            (:func:`thin_stationary`). See ``data.static_threshold`` in the config.
        static_keep: share of the stationary pairs kept, in ``(0, 1]``.
        mask_bottom: share of the rows at the bottom that each camera's pixel mask leaves out (a
            bonnet); black rectification borders are masked by themselves (:mod:`undeepvo.data.masks`).

    A sample (``__getitem__``) is a dict of tensors (default collate works):
        ``left_k``, ``left_k1``, ``right_k``, ``right_k1``: ``(3, H, W)`` float32 in ``[0, 1]``;
        ``K``: ``(3, 3)`` float32 left intrinsics at the network size; ``baseline``: ``()`` float32 metres;
        ``index``: ``()`` int64 sample index; ``reversed``: ``()`` bool;
        ``sequence``: ``()`` int64 index into :attr:`sequences`; ``frame_k``, ``frame_k1``: ``()`` int64
        frame numbers of the ``_k`` and ``_k1`` images (swapped when reversed);
        when :attr:`has_masks`: ``mask_left``, ``mask_right`` ``(1, H, W)`` float32 pixel masks (1 = scene);
        with ``include_gt``: ``gt_T_k_k1`` ``(4, 4)`` float32 (left camera, identity without poses),
        ``has_gt_pose`` ``()`` bool, ``gt_depth_k`` ``(1, H, W)`` float32 (zeros without ``depth_N``),
        ``has_gt_depth`` ``()`` bool.
    """

    def __init__(
        self,
        root,
        sequences: list[str],
        size=DEFAULT_SIZE,
        *,
        augment: bool = False,
        photometric_prob: float = _DATA["photometric_prob"],
        rotation_aug: bool = _DATA["rotation_aug"],
        turn_fraction: float = _DATA["turn_fraction"],
        reverse_prob: float = _DATA["reverse_prob"],
        flip_prob: float = _DATA["flip_prob"],
        include_gt: bool = False,
        cache: bool = _DATA["cache"],
        seed: int = 0,
        cameras=tuple(_DATA["cameras"]),
        turn_threshold_deg: float = 1.0,
        max_turn_repeat: int = 10,
        static_threshold: float = _DATA["static_threshold"],
        static_keep: float = _DATA["static_keep"],
        mask_bottom: float = _DATA["mask_bottom"],
    ):
        self.root = Path(root)
        if isinstance(sequences, (str, bytes)):
            raise ValueError(f"sequences must be a list of sequence names, e.g. [{sequences!r}], not a string")
        names = [s if isinstance(s, KittiSequence) else str(s) for s in sequences]
        if not names:
            available = sorted(p.name for p in (self.root / "sequences").glob("*") if p.is_dir())
            raise DataError(
                f"{self.root}: argument 'sequences' is empty; name at least one of "
                f"{', '.join(available) if available else '(none found under sequences/)'}"
            )
        if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and v > 0 for v in size):
            raise ValueError(f"size must be (width, height) in positive pixels, got {size!r}")
        self.width, self.height = int(size[0]), int(size[1])
        self.augment = bool(augment)
        self.photometric_prob = _check_probability("photometric_prob", photometric_prob)
        self.reverse_prob = _check_probability("reverse_prob", reverse_prob)
        self.flip_prob = _check_probability("flip_prob", flip_prob)
        if not 0.0 <= turn_fraction < 1.0:
            raise ValueError(f"turn_fraction must be in [0, 1), got {turn_fraction}")
        self.rotation_aug = bool(rotation_aug)
        self.turn_fraction = float(turn_fraction)
        self.turn_threshold_deg = float(turn_threshold_deg)
        self.max_turn_repeat = int(max_turn_repeat)
        if not 0.0 <= static_threshold <= 255.0:
            raise ValueError(f"static_threshold must be in [0, 255] grey levels, got {static_threshold}")
        self.static_threshold = float(static_threshold)
        if not 0.0 < static_keep <= 1.0:
            raise ValueError(f"static_keep must be in (0, 1], got {static_keep}")
        self.static_keep = float(static_keep)
        if not 0.0 <= mask_bottom < 1.0:
            raise ValueError(f"mask_bottom must be in [0, 1), got {mask_bottom}")
        self.mask_bottom = float(mask_bottom)
        if int(seed) != seed or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        self.epoch = 0
        self.include_gt = bool(include_gt)
        self.cache = bool(cache)

        self.sequences: list[KittiSequence] = [
            n if isinstance(n, KittiSequence) else KittiSequence(self.root, n, cameras=cameras) for n in names
        ]
        for seq in self.sequences:
            if len(seq) < 2:
                raise DataError(
                    f"{seq.path / f'image_{seq.left_cam}'}: {len(seq)} frame(s); a training pair needs at least 2"
                )
        #: Per-sequence left camera at the network size (KITTI sequences differ: 00-02, 03, 04-10).
        self.cameras: list[Camera] = [seq.camera.resized(self.width, self.height) for seq in self.sequences]
        self._K = [torch.as_tensor(cam.K, dtype=torch.float32) for cam in self.cameras]
        self._baseline = [torch.tensor(seq.baseline, dtype=torch.float32) for seq in self.sequences]
        self._poses_left = [seq.poses_left() if include_gt else None for seq in self.sequences]

        # Every unique pair (sequence s, frame k) -> (k, k+1); samples index into these.
        starts = [_pair_starts(q) for q in self.sequences]
        self.pair_sequence = np.concatenate([np.full(len(k), s) for s, k in enumerate(starts)])
        self.pair_frame = np.concatenate(starts)

        self._left: list[np.ndarray] | None = None
        self._right: list[np.ndarray] | None = None
        self._depth: list[np.ndarray | None] | None = None
        if self.cache:
            self._left, self._right, self._depth = self._load_all()
        self._turn_shifts: np.ndarray | None = None
        self._motion_scores: np.ndarray | None = None
        #: Per sequence ``(left, right)`` pixel masks ``(H, W)`` float32 at the network size.
        self.masks = [self._camera_masks(s) for s in range(len(self.sequences))]
        self.has_masks = any(not (m == 1).all() for pair in self.masks for m in pair)
        self._mask_tensors = [tuple(torch.from_numpy(m)[None] for m in pair) for pair in self.masks]
        self._sample_pairs = np.arange(len(self.pair_frame))
        # What sampling reads of every pair, measured in one pass over the images (each decoded once
        # when the images are not cached).
        self._measure_pairs(*(name for name, wanted in (("motion", self.static_threshold > 0),
                                                         ("turn", self.rotation_aug)) if self.augment and wanted))
        #: Unique pairs found stationary, and those of them left out (training only; see thin_stationary).
        self.static_pairs = np.zeros(len(self.pair_frame), dtype=bool)
        self.dropped_pairs = np.zeros(len(self.pair_frame), dtype=bool)
        if self.augment and self.static_threshold > 0:
            self.static_pairs = self.motion_scores < self.static_threshold
            self.dropped_pairs = thin_stationary(self.static_pairs, self.pair_sequence, self.pair_frame, self.static_keep)
            self._sample_pairs = self._sample_pairs[~self.dropped_pairs]
        if self.augment and self.rotation_aug:
            turning = self.is_turning[self._sample_pairs]
            repeats = turning_repeats(turning, self.turn_fraction, self.max_turn_repeat)
            self._sample_pairs = np.repeat(self._sample_pairs, repeats)

    # -- public helpers ----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._sample_pairs)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose random draws ``__getitem__`` uses (call with the sampler's set_epoch)."""
        if int(epoch) != epoch or epoch < 0:
            raise ValueError(f"epoch must be a non-negative integer, got {epoch!r}")
        self.epoch = int(epoch)

    @property
    def camera(self) -> Camera:
        """The left camera at the network size, when all sequences share it (else use ``sample["K"]``).

        Raises:
            DataError: the sequences have different intrinsics (e.g. KITTI 00-02 vs 04-10); the
                per-sample ``K`` or :attr:`cameras` then say which camera each sample comes from.
        """
        first = self.cameras[0]
        for seq, cam in zip(self.sequences, self.cameras):
            if not np.allclose(cam.K, first.K, rtol=1e-6, atol=1e-6):
                raise DataError(
                    f"{seq.path / 'calib.txt'}: left camera (fx {cam.fx:.3f}, cx {cam.cx:.3f} at the network size) "
                    f"differs from sequence {self.sequences[0].name}'s (fx {first.fx:.3f}, cx {first.cx:.3f}); "
                    "no single dataset camera, use the per-sample K or dataset.cameras"
                )
        return first

    @property
    def turn_shifts(self) -> np.ndarray:
        """``(P,)`` float64 signed horizontal shift (network pixels) of the upper image half per unique pair.

        Positive: content moves right from ``k`` to ``k+1`` (a left turn); ``shift ~= -fx * tan(yaw)``.
        """
        if self._turn_shifts is None:
            self._measure_pairs("turn")
        return self._turn_shifts

    @property
    def turn_scores(self) -> np.ndarray:
        """``(P,)`` float64 image-estimated yaw magnitude per unique pair, degrees: ``atan(|shift| / fx)``."""
        fx = np.array([self.cameras[s].fx for s in self.pair_sequence])
        return np.degrees(np.arctan(np.abs(self.turn_shifts) / fx))

    @property
    def is_turning(self) -> np.ndarray:
        """``(P,)`` bool: the pair's estimated yaw is at least ``turn_threshold_deg``."""
        return self.turn_scores >= self.turn_threshold_deg

    @property
    def motion_scores(self) -> np.ndarray:
        """``(P,)`` float64 :func:`motion_score` (0-255) of the left images of every unique pair."""
        if self._motion_scores is None:
            self._measure_pairs("motion")
        return self._motion_scores

    @property
    def sample_pairs(self) -> np.ndarray:
        """``(len(self),)`` int64: the unique pair each sample index reads (turning pairs repeated)."""
        return self._sample_pairs

    # -- samples -----------------------------------------------------------------------------------------

    def __getitem__(self, index: int) -> dict:
        index = int(index)
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"sample index {index} out of range for {len(self)} samples")
        pair = int(self._sample_pairs[index])
        s, k = int(self.pair_sequence[pair]), int(self.pair_frame[pair])

        # The draws happen in a fixed order whatever the flags, so toggling one does not reshuffle the rest.
        rng = np.random.default_rng([self.seed, self.epoch, index])
        reverse = self.augment and rng.random() < self.reverse_prob
        jitter = self.augment and rng.random() < self.photometric_prob
        params = sample_photometric_params(rng)
        flip = self.augment and rng.random() < self.flip_prob  # drawn last: earlier draws keep their values

        a, b = (k + 1, k) if reverse else (k, k + 1)
        images = torch.stack(
            [_to_float_rgb(self._image(s, a, "left")), _to_float_rgb(self._image(s, b, "left")),
             _to_float_rgb(self._image(s, a, "right")), _to_float_rgb(self._image(s, b, "right"))]
        )  # (4, 3, H, W)
        K = self._K[s].clone()
        if flip:
            # Mirror the rig: the flipped right image is the new left one and vice versa.
            images = images.flip(-1)[[2, 3, 0, 1]]
            K[0, 2] = (self.width - 1) - K[0, 2]
        if jitter:
            images = photometric_augment(images, *params)
        masks = {}
        if self.has_masks:
            left_mask, right_mask = self._mask_tensors[s]
            if flip:  # as the images: mirrored, and the cameras swapped
                left_mask, right_mask = right_mask.flip(-1), left_mask.flip(-1)
            masks = {"mask_left": left_mask.clone(), "mask_right": right_mask.clone()}
        sample = {
            "left_k": images[0], "left_k1": images[1], "right_k": images[2], "right_k1": images[3],
            "K": K,
            "flipped": torch.tensor(flip),
            "baseline": self._baseline[s].clone(),
            "index": torch.tensor(index, dtype=torch.int64),
            "reversed": torch.tensor(reverse),
            "sequence": torch.tensor(s, dtype=torch.int64),
            "frame_k": torch.tensor(a, dtype=torch.int64),
            "frame_k1": torch.tensor(b, dtype=torch.int64),
            **masks,
        }
        if self.include_gt:
            sample.update(self._ground_truth(s, a, b, flip))
        return sample

    def _ground_truth(self, s: int, a: int, b: int, flip: bool = False) -> dict:
        poses = self._poses_left[s]
        if poses is not None:
            T = np.linalg.inv(poses[a]) @ poses[b]
            if flip:
                # The new left camera is the mirrored right one: conjugate by the baseline shift,
                # then by the mirror M = diag(-1, 1, 1).
                T_left_right = np.eye(4)
                T_left_right[0, 3] = float(self._baseline[s])
                T = np.linalg.inv(T_left_right) @ T @ T_left_right
                M = np.diag([-1.0, 1.0, 1.0, 1.0])
                T = M @ T @ M
            T_k_k1 = torch.as_tensor(T, dtype=torch.float32)
        else:
            T_k_k1 = torch.eye(4)
        depth = None if flip else self._depth_map(s, a)  # no GT depth for the right camera
        return {
            "gt_T_k_k1": T_k_k1,
            "has_gt_pose": torch.tensor(poses is not None),
            # A copy: the cached array must not be reachable from (and modified through) a sample.
            "gt_depth_k": torch.tensor(depth)[None] if depth is not None else torch.zeros(1, self.height, self.width),
            "has_gt_depth": torch.tensor(depth is not None),
        }

    # -- image access --------------------------------------------------------------------------------------

    def _image(self, s: int, frame: int, side: str) -> np.ndarray:
        """``(H, W, C)`` uint8 at the network size, from the cache or from disk."""
        if self.cache:
            return (self._left if side == "left" else self._right)[s][frame]
        seq = self.sequences[s]
        raw = seq.read_left(frame) if side == "left" else seq.read_right(frame)
        return resize_image(raw, self.width, self.height)

    def _depth_map(self, s: int, frame: int) -> np.ndarray | None:
        """``(H, W)`` float32 GT depth at the network size, or None when the sequence has none."""
        if self.cache:
            stored = self._depth[s]
            return None if stored is None else stored[frame]
        seq = self.sequences[s]
        return resize_depth(seq.read_depth(frame), self.width, self.height) if seq.has_depth() else None

    def _load_all(self):
        """Decode and resize every image once: per sequence ``(N, H, W, C)`` uint8 (and depth if asked)."""
        size = (self.width, self.height)
        lefts, rights, depths = [], [], []
        for seq in self.sequences:
            frames = range(len(seq))
            lefts.append(np.stack([resize_image(seq.read_left(i), *size) for i in frames]))
            rights.append(np.stack([resize_image(seq.read_right(i), *size) for i in frames]))
            wants_depth = self.include_gt and seq.has_depth()
            depths.append(np.stack([resize_depth(seq.read_depth(i), *size) for i in frames]) if wants_depth else None)
        return lefts, rights, depths

    def _camera_masks(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """``(left, right)`` pixel masks of sequence ``s`` from a sample of its frames (:mod:`undeepvo.data.masks`)."""
        frames = sample_indices(len(self.sequences[s]))
        return tuple(camera_mask(np.stack([self._image(s, int(i), side) for i in frames]), self.mask_bottom)
                     for side in ("left", "right"))

    def _measure_pairs(self, *names: str) -> None:
        """Fill :attr:`turn_shifts` (``"turn"``) and :attr:`motion_scores` (``"motion"``): ``(P,)`` float64
        each, from the left images of every unique pair, in one pass over the images."""
        if not names:
            return

        def shift(s, previous, current):
            max_shift = math.ceil(self.cameras[s].fx * math.tan(math.radians(MAX_YAW_SEARCH_DEG)))
            return turn_shift(previous, current, max_shift, TURN_ANALYSIS_WIDTH)

        measures = {"turn": shift, "motion": lambda s, previous, current: motion_score(previous, current)}
        values = {name: np.zeros(len(self.pair_frame), dtype=np.float64) for name in names}
        last = (None, None, None)  # (sequence, frame, image): consecutive pairs share a frame
        for pair, (s, k) in enumerate(zip(self.pair_sequence.tolist(), self.pair_frame.tolist())):
            previous = last[2] if last[:2] == (s, k) else self._image(s, k, "left")
            current = self._image(s, k + 1, "left")
            for name in names:
                values[name][pair] = measures[name](s, previous, current)
            last = (s, k + 1, current)
        if "turn" in values:
            self._turn_shifts = values["turn"]
        if "motion" in values:
            self._motion_scores = values["motion"]
