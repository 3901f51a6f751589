"""Depth ground truth from KITTI velodyne scans, and from the annotated depth maps.

The projection is the KITTI devkit's chain: velodyne -> unrectified cam0 (``calib_velo_to_cam.txt``)
-> rectified cam0 (``R_rect_00``) -> rectified image ``i`` (``P_rect_0i``), see
:meth:`~undeepvo.data.kitti_raw.RawCalib.velo_to_image`. Where several points land on one pixel the
nearest is kept. Two conventions (:data:`GT_CONVENTIONS`):

``"eigen"`` (default): exactly what monodepth2's ``export_gt_depth.py`` writes for the Eigen split, so
    scores compare with the published tables (monodepth, monodepth2, UnDeepVO's 0.183):
    points with velodyne ``x < 0`` dropped (its "behind the image plane" approximation); pixel
    ``round(u) - 1, round(v) - 1`` (the "minus 1 to match the KITTI matlab code": one pixel up and
    left of the point's projection in 0-based pixel-centre coordinates); the depth stored is the
    velodyne ``x`` (monodepth2 calls ``generate_depth_map(..., vel_depth=True)``), which is the
    camera z plus ~0.27 m (the velodyne sits behind the cameras); image size ``S_rect_0i``.
    One artefact is not reproduced: monodepth2's ``sub2ind`` uses ``row * (W - 1) + col - 1``, which
    lets the last column of a row collide with the first of the next; the Garg crop never sees either.
``"exact"``: the geometric ground truth of this package's conventions: points behind the camera
    (``z <= 0``) dropped, pixel ``round(u), round(v)`` (pixel centres at integers), depth = z in the
    rectified camera. Used to check the synthetic lidar against rendered depth.

Annotated depth maps (KITTI depth benchmark, ``data_depth_annotated``): 16-bit PNGs
``DRIVE/proj_depth/groundtruth/image_0i/FRAME.png`` (metres x 256), found either inside the raw tree
(``RAW/DATE/DRIVE/...``, monodepth2's arrangement) or in the benchmark's own ``train/`` and ``val/``
folders (:func:`annotated_depth_path`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from undeepvo.data.kitti import read_depth_png
from undeepvo.data.kitti_raw import RawCalib, SplitEntry, frame_name, read_raw_calib, read_velodyne_bin
from undeepvo.errors import DataError

GT_CONVENTIONS = ("eigen", "exact")


def scatter_nearest(rows: np.ndarray, cols: np.ndarray, values: np.ndarray, height: int, width: int) -> np.ndarray:
    """``(height, width)`` float32 map holding, at each pixel, the smallest of the ``values`` landing on it.

    Args:
        rows, cols: ``(N,)`` integer pixel indices, inside the image. values: ``(N,)`` depths (> 0).
    """
    depth = np.zeros((height, width), dtype=np.float32)
    if len(values) == 0:
        return depth
    flat = rows.astype(np.int64) * width + cols.astype(np.int64)
    order = np.lexsort((values, flat))  # by pixel, then nearest first
    flat, values = flat[order], values[order]
    first = np.ones(len(flat), dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    depth.reshape(-1)[flat[first]] = values[first]
    return depth


def project_velodyne(points: np.ndarray, P_velo_image: np.ndarray, width: int, height: int,
                     convention: str = "eigen") -> np.ndarray:
    """Sparse depth map of one scan.

    Args:
        points: ``(N, 3)`` or ``(N, 4)`` velodyne points (x forward, y left, z up, metres; a 4th column,
            the reflectance, is ignored).
        P_velo_image: ``(3, 4)`` velodyne -> rectified image projection (``P_rect @ R_rect_00 @ T_cam0_velo``).
        width, height: image size in pixels.
        convention: ``"eigen"`` or ``"exact"`` (see the module docstring).

    Returns:
        ``(height, width)`` float32 metres, 0 where no point landed.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got {points.shape}")
    P = np.asarray(P_velo_image, dtype=np.float64)
    if P.shape != (3, 4):
        raise ValueError(f"P_velo_image must be (3, 4), got {P.shape}")
    if convention not in GT_CONVENTIONS:
        raise ValueError(f"convention must be one of {GT_CONVENTIONS}, got {convention!r}")
    xyz = points[:, :3].astype(np.float64)
    eigen = convention == "eigen"
    if eigen:
        xyz = xyz[xyz[:, 0] >= 0]
    image = xyz @ P[:, :3].T + P[:, 3]
    z = image[:, 2]
    if not eigen:
        keep = z > 0
        xyz, image, z = xyz[keep], image[keep], z[keep]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = image[:, 0] / z, image[:, 1] / z
    shift = 1 if eigen else 0
    col, row = np.round(u) - shift, np.round(v) - shift
    inside = (col >= 0) & (row >= 0) & (col < width) & (row < height)  # False for nan
    depth = (xyz[:, 0] if eigen else z)[inside]
    return scatter_nearest(row[inside].astype(np.int64), col[inside].astype(np.int64), depth, height, width)


def velodyne_depth(calib: RawCalib, points: np.ndarray, cam: int = 2, convention: str = "eigen",
                   size: tuple[int, int] | None = None) -> np.ndarray:
    """Depth map ``(H, W)`` of one scan in rectified camera ``cam``, at ``size`` (default ``S_rect_0cam``)."""
    width, height = size if size is not None else calib.camera(cam).rect_size
    return project_velodyne(points, calib.velo_to_image(cam), width, height, convention)


def annotated_depth_path(annotated_root, folder: str, frame: int, cam: int = 2) -> Path:
    """The annotated depth PNG of raw frame ``folder`` / ``frame``.

    Looks in ``annotated_root/DATE/DRIVE/proj_depth/groundtruth/image_0cam/`` (inside a raw tree),
    ``annotated_root/{train,val}/DRIVE/...`` (the ``data_depth_annotated`` download) and
    ``annotated_root/DRIVE/...``.

    Raises:
        DataError: none exists (the message lists the places tried).
    """
    root, drive = Path(annotated_root), Path(folder).name
    tail = Path("proj_depth") / "groundtruth" / f"image_0{cam}" / f"{frame_name(frame)}.png"
    candidates = [root / folder / tail, root / "train" / drive / tail, root / "val" / drive / tail, root / drive / tail]
    for path in candidates:
        if path.is_file():
            return path
    raise DataError(f"no annotated depth map for {folder} frame {frame}; looked for {', '.join(map(str, candidates))}")


def split_entry_depth(raw_root, entry: SplitEntry, source: str = "velodyne", convention: str = "eigen",
                      annotated_root=None, cam: int = 2, calibs: dict | None = None) -> np.ndarray:
    """Ground-truth depth ``(H, W)`` float32 metres of one split line (0 = none).

    Args:
        raw_root: the raw root (holds the DATE folders).
        entry: the split line (a raw drive and frame).
        source: ``"velodyne"`` (project the scan) or ``"annotated"`` (read the annotated PNG).
        convention: velodyne projection convention, see :data:`GT_CONVENTIONS`.
        annotated_root: where the annotated maps are (default: ``raw_root``).
        calibs: optional cache ``{DATE folder: RawCalib}`` shared between calls.
    """
    if not entry.is_raw:
        raise DataError(f"{entry.source}: {entry.folder!r} is not a raw drive (DATE/DATE_drive_NNNN_sync)")
    drive_dir = Path(raw_root) / entry.folder
    if source == "annotated":
        return read_depth_png(annotated_depth_path(annotated_root or raw_root, entry.folder, entry.frame, cam))
    if source != "velodyne":
        raise ValueError(f"source must be 'velodyne' or 'annotated', got {source!r}")
    if not drive_dir.is_dir():
        raise DataError(f"{entry.source}: {drive_dir}: raw drive folder not found")
    calibs = {} if calibs is None else calibs
    date_dir = drive_dir.parent
    if date_dir not in calibs:
        calibs[date_dir] = read_raw_calib(date_dir)
    scan = read_velodyne_bin(drive_dir / "velodyne_points" / "data" / f"{frame_name(entry.frame)}.bin")
    return velodyne_depth(calibs[date_dir], scan, cam, convention)
