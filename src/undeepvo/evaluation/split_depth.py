"""Depth evaluation on a KITTI raw test split (Eigen, Eigen benchmark), with the standard protocol.

Protocols (:data:`SPLIT_PROTOCOLS`), as monodepth2's ``evaluate_depth.py`` runs them:

* ``eigen``: 697 frames, GT projected from the velodyne (``"eigen"`` convention of
  :mod:`undeepvo.evaluation.velodyne`), Garg crop, GT in (1e-3, 80] m, predictions clipped to it;
* ``eigen_benchmark``: 652 frames, GT from the annotated depth maps, no crop.

Median scaling is off (UnDeepVO's depth is metric); a list file of one's own gets the Eigen protocol.
Predictions are resized bilinearly to GT size. The GT of a split can be exported once
(:func:`export_split_ground_truth`) into one ``.npz`` whose keys are the 0-based split line numbers
(``000000``, ``000001``, ...), which :func:`~undeepvo.evaluation.depth.load_depth_frames` reads.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from undeepvo.data.kitti import read_image
from undeepvo.data.kitti_raw import SplitEntry, frame_name, read_raw_calib, read_split, split_file
from undeepvo.errors import DataError
from undeepvo.evaluation.depth import (
    MAX_DEPTH_M,
    MIN_DEPTH_M,
    MatchedPredictions,
    evaluate_depth_arrays,
    load_depth_frames,
    resize_bilinear,
)
from undeepvo.evaluation.velodyne import split_entry_depth

SPLIT_PROTOCOLS = {
    "eigen": {"crop": "garg", "source": "velodyne"},
    "eigen_benchmark": {"crop": None, "source": "annotated"},
}
DEFAULT_PROTOCOL = {"crop": "garg", "source": "velodyne"}


def split_protocol(split) -> dict:
    """``{"crop", "source"}`` of a split name (a list file or folder of one's own: the Eigen protocol)."""
    return dict(SPLIT_PROTOCOLS.get(str(split), DEFAULT_PROTOCOL))


def frame_names(entries: list[SplitEntry]) -> list[str]:
    """Frame names of split lines: their 0-based line numbers, ``"000000"``..."""
    return [f"{i:06d}" for i in range(len(entries))]


class SplitGroundTruth(Sequence):
    """The GT depth maps of split lines, computed when read: ``gt[i]`` is ``(H, W)`` float32 metres."""

    def __init__(self, raw_root, entries: list[SplitEntry], source: str = "velodyne", convention: str = "eigen",
                 annotated_root=None, cam: int = 2):
        self.raw_root, self.entries, self.source, self.convention = Path(raw_root), entries, source, convention
        self.annotated_root, self.cam = annotated_root, cam
        self._calibs: dict = {}
        self._last: tuple = (None, None)

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i):
        if not 0 <= i < len(self.entries):
            raise IndexError(i)
        if self._last[0] != i:
            depth = split_entry_depth(self.raw_root, self.entries[i], self.source, self.convention,
                                      self.annotated_root, self.cam, self._calibs)
            self._last = (i, depth)
        return self._last[1]


def export_split_ground_truth(raw_root, split, out, *, source: str | None = None, convention: str = "eigen",
                              annotated_root=None, cam: int = 2, on_frame=None) -> dict:
    """Write the GT depth of every test line of ``split`` into one compressed ``.npz``.

    Args:
        raw_root: the raw root (holds the DATE folders).
        split: a packaged split name, a split folder or a list file (its ``test`` list).
        out: the ``.npz`` to write (atomically).
        source: ``"velodyne"`` or ``"annotated"``; default from :func:`split_protocol`.
        convention: velodyne projection convention (``"eigen"``: monodepth2's ``gt_depths.npz``).
        annotated_root: where the annotated depth maps are (default ``raw_root``).
        on_frame: optional callable ``(done, total)``.

    Returns:
        ``{"out", "split_file", "frames", "source", "convention", "valid_pixels"}``.
    """
    path = split_file(split, "test")
    entries = read_split(path)
    source = source or split_protocol(split)["source"]
    gt = SplitGroundTruth(raw_root, entries, source, convention, annotated_root, cam)
    arrays, valid = {}, 0
    for i, name in enumerate(frame_names(entries)):
        arrays[name] = gt[i]
        valid += int((gt[i] > 0).sum())
        if on_frame:
            on_frame(i + 1, len(entries))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, out)
    return {"out": str(out), "split_file": str(path), "frames": len(entries), "source": source,
            "convention": convention, "valid_pixels": valid}


def check_drives(raw_root, entries: list[SplitEntry]) -> None:
    """Raise one :class:`DataError` naming the drives of ``entries`` that ``raw_root`` lacks (if any)."""
    folders = list(dict.fromkeys(e.folder for e in entries))
    missing = [f for f in folders if not (Path(raw_root) / f).is_dir()]
    if missing:
        first = next(e for e in entries if e.folder == missing[0])
        raise DataError(f"{first.source}: {Path(raw_root) / missing[0]}: raw drive folder not found "
                        f"({len(missing)} of the split's {len(folders)} drives are missing under {raw_root})")


def split_image_path(raw_root, entry: SplitEntry, cam: int = 2) -> Path:
    """``RAW/DATE/DRIVE/image_0cam/data/FRAME.png`` (or another image suffix) of a split line."""
    folder = Path(raw_root) / entry.folder / f"image_0{cam}" / "data"
    matches = sorted(folder.glob(f"{frame_name(entry.frame)}.*"))
    if not matches:
        raise DataError(f"{entry.source}: no image {folder / frame_name(entry.frame)}.png")
    return matches[0]


def predict_split_depth(engine, raw_root, entries: list[SplitEntry], sizes: list[tuple[int, int]], cam: int = 2,
                        batch: int = 8, on_frame=None) -> list[np.ndarray]:
    """Metric depth of every split line's image, resized to GT size.

    Args:
        engine: an :class:`~undeepvo.inference.engine.InferenceEngine`.
        sizes: ``(height, width)`` of each line's GT.
        batch: frames per network call; a batch never spans two recording dates (cameras differ).

    Returns:
        ``(H, W)`` float32 per line.
    """
    from undeepvo.inference.engine import images_to_tensor

    calibs: dict = {}
    out: list[np.ndarray] = []
    start = 0
    while start < len(entries):
        date = Path(entries[start].folder).parent
        stop = start + 1
        while stop < len(entries) and stop - start < batch and Path(entries[stop].folder).parent == date:
            stop += 1
        images = [read_image(split_image_path(raw_root, e, cam)) for e in entries[start:stop]]
        if len({im.shape for im in images}) > 1:  # one date, one size: anything else is a broken tree
            raise DataError(f"{entries[start].source}: images of one date differ in size")
        if date not in calibs:
            calibs[date] = read_raw_calib(Path(raw_root) / date).rectified()
        camera = calibs[date].camera(cam, images[0].shape[1], images[0].shape[0])
        depth = engine.depth(images_to_tensor(images, engine.size), camera)[:, 0].cpu().numpy()
        out += [resize_bilinear(d, *sizes[i]) for i, d in zip(range(start, stop), depth)]
        start = stop
        if on_frame:
            on_frame(len(out), len(entries))
    return out


def evaluate_split_depth(raw_root, split, *, checkpoint=None, pred=None, gt=None, crop="protocol",
                         min_depth: float = MIN_DEPTH_M, max_depth: float = MAX_DEPTH_M, median_scaling: bool = False,
                         convention: str = "eigen", annotated_root=None, resize_pred: bool = False,
                         device=None, batch: int = 8) -> dict:
    """Score depth on a test split with its protocol (see the module docstring).

    Args:
        raw_root: the raw root; images (for ``checkpoint``) and, without ``gt``, the scans come from here.
        split: a packaged split name, a split folder or a list file (its ``test`` list).
        checkpoint: predict with this checkpoint; or ``pred``: saved predictions (an ``.npz`` or folder
            named like the GT frames ``000000``..., see :func:`~undeepvo.evaluation.depth.load_depth_frames`).
        gt: an ``.npz`` from :func:`export_split_ground_truth` (default: computed from ``raw_root``).
        crop: ``"protocol"`` (the split's), None, ``"garg"`` or ``"eigen"``.

    Returns:
        :func:`~undeepvo.evaluation.depth.evaluate_depth_arrays`'s dict plus ``split``, ``split_file``,
        ``gt`` (what the GT is) and ``predictions``.
    """
    if (checkpoint is None) == (pred is None):
        raise ValueError("give exactly one of checkpoint and pred")
    path = split_file(split, "test")
    entries = read_split(path)
    names = frame_names(entries)
    protocol = split_protocol(split)
    crop = protocol["crop"] if crop == "protocol" else crop
    if gt is None or checkpoint is not None:
        check_drives(raw_root, entries)
    if gt is not None:
        gt_frames = load_depth_frames(gt)
        if gt_frames.names != names:
            raise DataError(f"{gt}: holds {len(gt_frames)} frames, but {path} has {len(entries)} lines "
                            "(export it with undeepvo eval export-gt for this split)")
        gt_text = str(gt)
    else:
        gt_frames = SplitGroundTruth(raw_root, entries, protocol["source"], convention, annotated_root)
        gt_text = f"{protocol['source']} ({convention}) from {raw_root}"
    if checkpoint is not None:
        from undeepvo.inference.engine import InferenceEngine

        engine = InferenceEngine.from_checkpoint(checkpoint, device=device or "cpu")
        sizes = [gt_frames[i].shape for i in range(len(entries))]
        preds = predict_split_depth(engine, raw_root, entries, sizes, batch=batch)
        pred_text = f"computed from {checkpoint} (step {engine.checkpoint_step})"
    else:
        preds = MatchedPredictions(gt_frames if gt is not None else _Named(gt_frames, names), load_depth_frames(pred),
                                   resize_pred)
        pred_text = str(pred)
    result = evaluate_depth_arrays(gt_frames, preds, names=names, min_depth=min_depth, max_depth=max_depth,
                                   crop=crop, median_scaling=median_scaling)
    result.update(split=str(split), split_file=str(path), gt=gt_text, predictions=pred_text)
    return result


class _Named(Sequence):
    """Computed GT with the ``names`` / ``sources`` / ``position`` that prediction matching needs."""

    def __init__(self, frames: Sequence, names: list[str]):
        self.frames, self.names, self.sources = frames, names, names
        self._positions = {n: i for i, n in enumerate(names)}

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]

    def position(self, name: str):
        return self._positions.get(name)
