"""Depth metrics in plain numpy, with the conventions of monodepth / monodepth2.

Per image (float64):
    valid pixels: GT in ``(min_depth, max_depth]`` (default ``(1e-3, 80]`` m), inside the optional
    crop; optional per-image median scaling ``pred *= median(gt) / median(pred)`` over the valid
    pixels (OFF by default: UnDeepVO predicts metric depth); then predictions clipped to
    ``[min_depth, max_depth]``. Metrics: Abs Rel ``mean(|gt - pred| / gt)``, Sq Rel
    ``mean((gt - pred)^2 / gt)``, RMSE, RMSE log, and the fractions ``a1, a2, a3`` of pixels with
    ``max(gt / pred, pred / gt) < 1.25, 1.25^2, 1.25^3``.
Over a set: each metric is the mean of the per-image values (monodepth convention: every image
weighs the same, whatever its number of valid pixels). Images without a valid GT pixel are
skipped and listed.

Distance bands (not in monodepth2; where a metric depth network goes wrong is rarely uniform): the
valid pixels of all images pooled by GT depth into ``(0, 10], (10, 20], (20, 40], (40, 80]`` m (the
last band ends at ``max_depth``), each with its share of the pixels, its Abs Rel and the median
ratio ``pred / gt``. A median ratio of 0.8 in the far band says the far scene comes out 20 % too
near, which a single Abs Rel cannot show.

Crops are the fractional boxes ``[top, bottom, left, right]`` of ``(H, W)`` used by
monodepth2's ``evaluate_depth.py`` (``garg``) and monodepth's ``evaluation_utils`` (``eigen``),
truncated to integers as they do.

Inputs on disk (see :func:`load_depth_frames`): a folder of KITTI 16-bit PNGs (metres * 256,
0 = invalid) or float ``.npy`` files (metres), or an ``.npz`` with a ``depth`` array
``(N, H, W)`` or one 2-D array per frame. Frames are matched by name (file stem / npz key).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from undeepvo.data.kitti import read_depth_png
from undeepvo.errors import DataError

MIN_DEPTH_M = 1e-3
MAX_DEPTH_M = 80.0
CROPS = {
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}
METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
BAND_EDGES_M = (0.0, 10.0, 20.0, 40.0, 80.0)
# The median ratio of a band comes from a histogram of log(pred / gt): bins of 1e-3 (0.1 %) over
# ratios 1/20 to 20, so a whole test set needs no list of every pixel. An odd number of bins puts
# ratio 1 at the centre of one, so a perfect prediction reads 1.000.
_LOG_RATIO_BINS = np.linspace(-np.log(20.0), np.log(20.0), 5992)


# ---------------------------------------------------------------------------------------------
# Pure metrics
# ---------------------------------------------------------------------------------------------


def depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict:
    """The seven standard metrics of matched valid depths ``gt``, ``pred`` ``(M,)`` (metres, > 0)."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.shape != pred.shape or gt.ndim != 1 or gt.size == 0:
        raise ValueError(f"gt and pred must be equal non-empty (M,) arrays, got {gt.shape} and {pred.shape}")
    ratio = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25**2)),
        "a3": float(np.mean(ratio < 1.25**3)),
    }


def crop_mask(height: int, width: int, crop: str | None) -> np.ndarray:
    """``(H, W)`` bool mask of the named crop ("garg", "eigen") or all True for ``None``."""
    mask = np.zeros((height, width), dtype=bool)
    if crop is None:
        mask[:] = True
        return mask
    if crop not in CROPS:
        raise ValueError(f"crop must be one of {sorted(CROPS)} or None, got {crop!r}")
    top, bottom, left, right = CROPS[crop]
    box = np.array([top * height, bottom * height, left * width, right * width]).astype(np.int32)
    mask[box[0]:box[1], box[2]:box[3]] = True
    return mask


def valid_mask(
    gt: np.ndarray, min_depth: float = MIN_DEPTH_M, max_depth: float = MAX_DEPTH_M, crop: str | None = None
) -> np.ndarray:
    """``(H, W)`` bool: GT in ``(min_depth, max_depth]`` (NaN is invalid) and inside ``crop``."""
    gt = np.asarray(gt)
    if gt.ndim != 2:
        raise ValueError(f"gt must be (H, W), got {gt.shape}")
    with np.errstate(invalid="ignore"):
        in_range = (gt > min_depth) & (gt <= max_depth)
    return in_range & crop_mask(*gt.shape, crop)


def evaluate_depth_image(
    gt: np.ndarray,
    pred: np.ndarray,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
    crop: str | None = None,
    median_scaling: bool = False,
) -> dict | None:
    """Metrics of one image.

    Args:
        gt: ``(H, W)`` metres, <= 0 / NaN invalid. pred: ``(H, W)`` metres, finite.

    Returns:
        ``{**metrics, "valid_pixels", "scale"}`` (``scale`` is 1 without median scaling), or
        ``None`` when the image has no valid GT pixel.
    """
    matched = _scored_pixels(gt, pred, min_depth, max_depth, crop, median_scaling)
    if matched is None:
        return None
    return _image_result(*matched)


def _image_result(g: np.ndarray, p: np.ndarray, scale: float) -> dict:
    return {**depth_errors(g, p), "valid_pixels": int(g.size), "scale": scale}


def _scored_pixels(gt, pred, min_depth, max_depth, crop, median_scaling):
    """``(g, p, scale)``: the valid GT pixels ``(M,)`` and their predictions, scaled and clipped as
    the metrics see them; None when the image has no valid GT pixel."""
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.ndim != 2 or pred.shape != gt.shape:
        raise ValueError(f"gt and pred must both be (H, W) of one size, got {gt.shape} and {pred.shape}")
    mask = valid_mask(gt, min_depth, max_depth, crop)
    if not mask.any():
        return None
    g = gt[mask].astype(np.float64)
    p = pred[mask].astype(np.float64)
    scale = 1.0
    if median_scaling:
        median_pred = np.median(p)
        # a prediction that is 0 on every valid pixel cannot be scaled; clipping then decides
        scale = float(np.median(g) / median_pred) if median_pred > 0 else 1.0
        p = p * scale
    return g, np.clip(p, min_depth, max_depth), scale


def band_edges(max_depth: float = MAX_DEPTH_M, edges=BAND_EDGES_M) -> list[float]:
    """The band edges in metres up to ``max_depth``: ``edges`` below it, then ``max_depth``."""
    return [e for e in edges if e < max_depth] + [float(max_depth)]


class DepthBands:
    """Pooled per-band statistics of matched depths, added one image at a time.

    A pixel with GT ``g`` falls in band ``i`` when ``edges[i] < g <= edges[i + 1]``.
    """

    def __init__(self, edges):
        self.edges = [float(e) for e in edges]
        if len(self.edges) < 2 or any(b <= a for a, b in zip(self.edges, self.edges[1:])):
            raise ValueError(f"band edges must rise, got {edges}")
        n = len(self.edges) - 1
        self.count = np.zeros(n, dtype=np.int64)
        self.abs_rel_sum = np.zeros(n)
        self.log_ratio_hist = np.zeros((n, len(_LOG_RATIO_BINS) - 1), dtype=np.int64)

    def add(self, g: np.ndarray, p: np.ndarray) -> None:
        """Matched GT and predicted depths ``(M,)``, metres (as :func:`depth_errors` takes them)."""
        band = np.searchsorted(self.edges, g, side="left") - 1  # edges[i] < g <= edges[i + 1]
        keep = (band >= 0) & (band < len(self.count))
        band, g, p = band[keep], g[keep], p[keep]
        self.count += np.bincount(band, minlength=len(self.count))
        self.abs_rel_sum += np.bincount(band, weights=np.abs(g - p) / g, minlength=len(self.count))
        log_ratio = np.clip(np.log(p / g), _LOG_RATIO_BINS[0], _LOG_RATIO_BINS[-1])
        bin_index = np.clip(np.searchsorted(_LOG_RATIO_BINS, log_ratio, side="right") - 1, 0, len(_LOG_RATIO_BINS) - 2)
        bins = self.log_ratio_hist.shape[1]
        self.log_ratio_hist += np.bincount(band * bins + bin_index, minlength=self.log_ratio_hist.size).reshape(-1, bins)

    def summary(self) -> list[dict]:
        """Per band: ``{"min_m", "max_m", "pixels", "share", "abs_rel", "median_ratio"}``, the last
        two None for an empty band; ``median_ratio`` (pred / gt) is exact to about 0.1 %."""
        total = max(int(self.count.sum()), 1)
        rows = []
        for i, n in enumerate(self.count):
            row = {"min_m": self.edges[i], "max_m": self.edges[i + 1], "pixels": int(n), "share": float(n / total),
                   "abs_rel": None, "median_ratio": None}
            if n:
                row["abs_rel"] = float(self.abs_rel_sum[i] / n)
                row["median_ratio"] = float(np.exp(_histogram_median(self.log_ratio_hist[i], _LOG_RATIO_BINS)))
            rows.append(row)
        return rows


def _histogram_median(counts: np.ndarray, bins: np.ndarray) -> float:
    """Median of the values counted in ``counts`` over ``bins`` (linear within the bin)."""
    cumulative = np.cumsum(counts)
    half = cumulative[-1] / 2.0
    i = int(np.searchsorted(cumulative, half, side="left"))
    before = cumulative[i - 1] if i else 0
    fraction = (half - before) / counts[i] if counts[i] else 0.5
    return float(bins[i] + fraction * (bins[i + 1] - bins[i]))


def evaluate_depth_arrays(
    gt_list,
    pred_list,
    *,
    names=None,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
    crop: str | None = None,
    median_scaling: bool = False,
) -> dict:
    """Evaluate matched depth maps; the core of ``undeepvo eval depth``.

    Args:
        gt_list, pred_list: sequences (or lazy sequences, read one frame at a time) of ``(H, W)``
            depth maps in metres, of equal length; ``pred_list[i]`` must have ``gt_list[i]``'s size.
        names: optional frame names (for messages and ``skipped_images``).
        min_depth, max_depth: valid GT range ``(min, max]`` and prediction clip range.
        crop: None, "garg" or "eigen".
        median_scaling: per-image median scaling (off by default).

    Returns:
        ``{"metrics": {abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3}, "num_images", "valid_pixels",
        "skipped_images", "crop", "min_depth", "max_depth", "averaging", "scaling": {"median_scaling",
        "scale_mean", "scale_std"}, "bands": [...]}``; metrics are means over images, ``bands``
        (:meth:`DepthBands.summary`) pools the pixels of all images by GT distance.
    """
    if crop is not None and crop not in CROPS:
        raise ValueError(f"crop must be one of {sorted(CROPS)} or None, got {crop!r}")
    if len(gt_list) != len(pred_list):
        raise ValueError(f"{len(gt_list)} GT depth maps but {len(pred_list)} predictions")
    names = list(names) if names is not None else [f"{i:06d}" for i in range(len(gt_list))]
    per_image, skipped = [], []
    bands = DepthBands(band_edges(max_depth))
    for i, name in enumerate(names):
        gt, pred = np.asarray(gt_list[i]), np.asarray(pred_list[i])
        if gt.shape != pred.shape:
            raise DataError(f"frame {name}: prediction is {_size(pred)} but its GT is {_size(gt)}")
        if not np.all(np.isfinite(pred)):
            raise DataError(f"frame {name}: prediction has non-finite values (nan or inf)")
        matched = _scored_pixels(gt, pred, min_depth, max_depth, crop, median_scaling)
        if matched is None:
            skipped.append(name)
            continue
        per_image.append(_image_result(*matched))
        bands.add(*matched[:2])
    if not per_image:
        raise DataError(f"no image with a valid GT pixel in ({min_depth:g}, {max_depth:g}] m among {len(names)}")
    scales = np.array([r["scale"] for r in per_image])
    return {
        "metrics": {m: float(np.mean([r[m] for r in per_image])) for m in METRIC_NAMES},
        "num_images": len(per_image),
        "valid_pixels": int(sum(r["valid_pixels"] for r in per_image)),
        "skipped_images": skipped,
        "crop": crop,
        "min_depth": float(min_depth),
        "max_depth": float(max_depth),
        "averaging": "mean over images of per-image metrics",
        "scaling": {
            "median_scaling": bool(median_scaling),
            "scale_mean": float(scales.mean()),
            "scale_std": float(scales.std()),
        },
        "bands": bands.summary(),
    }


def _size(array: np.ndarray) -> str:
    return "x".join(str(s) for s in array.shape[::-1]) if array.ndim == 2 else str(array.shape)


# ---------------------------------------------------------------------------------------------
# Resizing (only on request)
# ---------------------------------------------------------------------------------------------


def evaluate_depth_predictions(gt_list, predictions, **options) -> dict:
    """:func:`evaluate_depth_arrays` of predictions at any size (e.g. the network's), each brought
    to its GT's size with :func:`resize_bilinear` first, as monodepth2 does."""
    return evaluate_depth_arrays(gt_list, [resize_bilinear(p, *np.shape(g)) for p, g in zip(predictions, gt_list)], **options)


def resize_bilinear(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize of ``(h, w)`` to ``(height, width)`` with half-pixel centres.

    Same sampling as OpenCV's ``INTER_LINEAR`` / torch ``align_corners=False`` (what monodepth2
    uses to bring predictions to GT size), without antialiasing.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    h, w = depth.shape

    def axis(n_out, n_in):
        x = np.clip((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0, n_in - 1)
        lo = np.floor(x).astype(np.int64)
        hi = np.minimum(lo + 1, n_in - 1)
        return lo, hi, (x - lo).astype(np.float32)

    y0, y1, fy = axis(height, h)
    x0, x1, fx = axis(width, w)
    top = depth[y0][:, x0] * (1 - fx) + depth[y0][:, x1] * fx
    bottom = depth[y1][:, x0] * (1 - fx) + depth[y1][:, x1] * fx
    return top * (1 - fy)[:, None] + bottom * fy[:, None]


# ---------------------------------------------------------------------------------------------
# Loading frames from disk, lazily
# ---------------------------------------------------------------------------------------------


class DepthFrames(Sequence):
    """Named depth maps on disk, read one at a time: ``frames[i]`` is ``(H, W)`` float32 metres.

    Built by :func:`load_depth_frames`. ``names[i]`` is the frame name, ``sources[i]`` says where
    it comes from (a file, or ``file.npz[key]``) for error messages. The last frame read is kept,
    so reading it again (as the size check of a GT / prediction pair does) costs nothing.
    """

    def __init__(self, names: list[str], sources: list[str], reader):
        self.names, self.sources, self._reader = names, sources, reader
        self._positions = {n: i for i, n in enumerate(names)}
        self._last: tuple[int | None, np.ndarray | None] = (None, None)

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i):
        if not 0 <= i < len(self.names):
            raise IndexError(i)
        if self._last[0] != i:
            self._last = (i, self._reader(i))
        return self._last[1]

    def position(self, name: str) -> int | None:
        """Index of the frame called ``name``, or None."""
        return self._positions.get(name)


def _as_depth_2d(array: np.ndarray, source: str) -> np.ndarray:
    """Accept ``(H, W)``, or with leading singleton axes such as ``(1, H, W)`` / ``(1, 1, H, W)``."""
    array = np.asarray(array)
    while array.ndim > 2 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 2:
        raise DataError(f"{source}: expected a (H, W) depth map, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise DataError(f"{source}: expected real numbers, got dtype {array.dtype}")
    return array.astype(np.float32, copy=False)


def _read_npy(path: Path) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise DataError(f"{path}: unreadable .npy ({exc})") from None
    return _as_depth_2d(array, str(path))


def _open_npz(path: Path):
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise DataError(f"{path}: unreadable .npz ({exc})") from None


def _npz_frames(path: Path) -> DepthFrames:
    """``.npz`` with key ``depth`` ``(N, H, W)`` (frames named 000000, 000001, ...) or one 2-D array per key."""
    archive = _open_npz(path)
    keys = list(archive.files)
    if not keys:
        raise DataError(f"{path}: empty .npz")
    if "depth" in keys:
        try:
            stack = archive["depth"]
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: cannot read key 'depth' ({exc})") from None
        if stack.ndim != 3:
            raise DataError(f"{path}: key 'depth' must be (N, H, W), got shape {stack.shape}")
        names = [f"{i:06d}" for i in range(len(stack))]
        return DepthFrames(names, [f"{path}[depth][{i}]" for i in range(len(stack))],
                           lambda i: _as_depth_2d(stack[i], f"{path}[depth][{i}]"))
    keys = sorted(keys)

    def read(i):
        try:
            array = archive[keys[i]]
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}[{keys[i]}]: unreadable ({exc})") from None
        return _as_depth_2d(array, f"{path}[{keys[i]}]")

    return DepthFrames(keys, [f"{path}[{k}]" for k in keys], read)


def load_depth_frames(path) -> DepthFrames:
    """Depth maps of a folder or an ``.npz``, lazily.

    Supported: a folder of ``.npy`` files (float metres, ``(H, W)`` or with leading singleton
    axes), or of 16-bit KITTI depth ``.png`` files (metres * 256, 0 invalid); a folder holding
    both kinds is ambiguous and refused. An ``.npz`` file: key ``depth`` holding ``(N, H, W)``
    (frames named ``000000``...), otherwise one 2-D array per key (frames named by key).
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: not found")
    if path.is_file():
        if path.suffix.lower() != ".npz":
            raise DataError(f"{path}: expected a folder of .npy/.png depth maps or an .npz file")
        return _npz_frames(path)
    npy = sorted(p for p in path.iterdir() if p.suffix.lower() == ".npy" and p.is_file())
    png = sorted(p for p in path.iterdir() if p.suffix.lower() == ".png" and p.is_file())
    if npy and png:
        raise DataError(f"{path}: holds both .npy and .png files; keep one kind of depth map per folder")
    files = npy or png
    if not files:
        raise DataError(f"{path}: no depth maps (.npy or 16-bit .png)")
    reader = _read_npy if npy else read_depth_png
    return DepthFrames([p.stem for p in files], [str(p) for p in files], lambda i: reader(files[i]))


class MatchedPredictions(Sequence):
    """Predictions reordered to follow the GT frames by name; size-checked (or resized) when read."""

    def __init__(self, gt: DepthFrames, pred: DepthFrames, resize_pred: bool = False):
        missing = [n for n in gt.names if pred.position(n) is None]
        if missing:
            shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            raise DataError(
                f"no prediction for {len(missing)} of {len(gt)} GT frames ({shown}): "
                f"GT {gt.sources[gt.position(missing[0])]} has no prediction named {missing[0]!r} "
                f"(predictions are matched by name, e.g. {pred.sources[0]})"
            )
        self.gt, self.pred, self.resize_pred = gt, pred, resize_pred
        self.order = [pred.position(n) for n in gt.names]
        self.unused = len(pred) - len(self.order)

    def __len__(self) -> int:
        return len(self.order)

    def __getitem__(self, i):
        j = self.order[i]
        pred, gt_shape = self.pred[j], self.gt[i].shape
        if pred.shape != gt_shape:
            if not self.resize_pred:
                raise DataError(
                    f"{self.pred.sources[j]}: prediction is {_size(pred)} but its GT {self.gt.sources[i]} "
                    f"is {_size(self.gt[i])} (--resize-pred resizes predictions bilinearly)"
                )
            pred = resize_bilinear(pred, *gt_shape)
        return pred


def evaluate_depth_files(gt_path, pred_path, *, resize_pred: bool = False, **options) -> dict:
    """Load GT and predictions (see :func:`load_depth_frames`), match them by frame name, evaluate.

    Args:
        resize_pred: resize predictions of another size bilinearly to GT size (otherwise a size
            mismatch is a :class:`DataError` naming both files).
        options: ``min_depth``, ``max_depth``, ``crop``, ``median_scaling`` of
            :func:`evaluate_depth_arrays`.

    Returns:
        :func:`evaluate_depth_arrays`'s dict plus ``gt``, ``pred``, ``resize_pred`` and
        ``unused_predictions`` (predictions without GT, ignored).
    """
    gt = load_depth_frames(gt_path)
    pred = load_depth_frames(pred_path)
    matched = MatchedPredictions(gt, pred, resize_pred)
    result = evaluate_depth_arrays(gt, matched, names=gt.names, **options)
    result.update(
        gt=str(gt_path), pred=str(pred_path), resize_pred=bool(resize_pred), unused_predictions=matched.unused
    )
    return result
