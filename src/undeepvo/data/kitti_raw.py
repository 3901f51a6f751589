"""Readers and writers for the KITTI raw layout, and the standard split lists.

Layout (``root`` holds one folder per recording date)::

    root/DATE/calib_cam_to_cam.txt                S_0i, K_0i, D_0i, R_0i, T_0i (unrectified camera i),
                                                  S_rect_0i, R_rect_0i, P_rect_0i (rectified), i = 0..3
    root/DATE/calib_velo_to_cam.txt               R, T: velodyne -> unrectified cam0
    root/DATE/DATE_drive_NNNN_sync/image_0i/data/0000000000.png ...   (the "sync" product is rectified)
    root/DATE/DATE_drive_NNNN_sync/image_0i/timestamps.txt            "YYYY-MM-DD HH:MM:SS.nnnnnnnnn"
    root/DATE/DATE_drive_NNNN_sync/velodyne_points/data/0000000000.bin  float32 (x, y, z, reflectance)
    root/DATE/DATE_drive_NNNN_sync/velodyne_points/timestamps.txt

Frames: ``x_i = R_0i x_0 + T_0i`` maps unrectified cam0 points into unrectified camera ``i``;
``R_rect_00`` rotates unrectified cam0 into the rectified frame shared by all four rectified cameras,
and ``P_rect_0i`` projects rectified-cam0 points into rectified image ``i``. So a velodyne point
reaches image ``i`` through ``P_rect_0i @ R_rect_00 @ T_cam0_velo`` (the KITTI devkit's chain).

Split lists (``DATE/DATE_drive_NNNN_sync FRAME [l|r]`` for raw drives, ``SEQ FRAME [l|r]`` for
odometry sequences) ship with the package (``undeepvo/data/splits/NAME/*_files.txt``, see the
PROVENANCE.md there), so ``data.split=eigen_zhou`` works offline.

Every reader raises :class:`~undeepvo.errors.DataError` naming the file (and the line) on bad input.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from undeepvo.data.kitti import KittiCalib, KittiSequence, _atomic_write_text, _parse_floats, _read_lines, image_size
from undeepvo.data.kitti import read_calib
from undeepvo.data.kitti import list_images, read_depth_png
from undeepvo.errors import DataError, where

RAW_CAMERAS = (0, 1, 2, 3)
SPLIT_PARTS = ("train", "val", "test")
FRAME_DIGITS = 10  # raw frame files are 0000000000.png / .bin
RAW_CALIB_NAME = "calib_cam_to_cam.txt"  # a date's camera calibration
VELODYNE_POINT_BYTES = 16  # float32 x, y, z, reflectance


# ---------------------------------------------------------------------------------------------
# Calibration files
# ---------------------------------------------------------------------------------------------


def read_key_values(path) -> dict[str, tuple[int, str]]:
    """``KEY: value`` lines of a KITTI raw calib file -> ``{key: (line number, value text)}``."""
    entries = {}
    for lineno, line in enumerate(_read_lines(path), 1):
        if not line.strip():
            continue
        if ":" not in line:
            raise DataError(f"{where(path, lineno)}: expected 'KEY: values', got {line[:40]!r}")
        key, value = line.split(":", 1)
        entries[key.strip()] = (lineno, value.strip())
    return entries


def _numbers(entries: dict, key: str, count: int, path) -> np.ndarray | None:
    if key not in entries:
        return None
    lineno, text = entries[key]
    return _parse_floats(text, path, lineno, count)


@dataclass(frozen=True)
class RawCameraCalib:
    """One camera of ``calib_cam_to_cam.txt``; fields missing from the file are None.

    ``S`` ``(2,)`` unrectified image (width, height); ``K`` ``(3, 3)``; ``D`` ``(5,)`` distortion
    (k1, k2, p1, p2, k3, OpenCV's order); ``R`` ``(3, 3)`` and ``T`` ``(3,)``: cam0 -> this camera
    (unrectified); ``S_rect`` ``(2,)``; ``R_rect`` ``(3, 3)``; ``P_rect`` ``(3, 4)``.
    """

    index: int
    S: np.ndarray | None = None
    K: np.ndarray | None = None
    D: np.ndarray | None = None
    R: np.ndarray | None = None
    T: np.ndarray | None = None
    S_rect: np.ndarray | None = None
    R_rect: np.ndarray | None = None
    P_rect: np.ndarray | None = None
    path: str = ""

    def require(self, *names: str) -> None:
        """Raise :class:`DataError` naming the first of ``names`` that the file did not give."""
        for name in names:
            if getattr(self, name) is None:
                raise DataError(f"{self.path}: no {name}_0{self.index} line")

    @property
    def rect_size(self) -> tuple[int, int]:
        """``(width, height)`` of the rectified images, from ``S_rect``."""
        self.require("S_rect")
        return int(round(self.S_rect[0])), int(round(self.S_rect[1]))


_CAMERA_FIELDS = {"S": 2, "K": 9, "D": 5, "R": 9, "T": 3, "S_rect": 2, "R_rect": 9, "P_rect": 12}


def read_cam_to_cam(path) -> dict[int, RawCameraCalib]:
    """Parse ``calib_cam_to_cam.txt``: ``{camera index: RawCameraCalib}`` for every camera it names."""
    entries = read_key_values(path)
    cameras = {}
    for index in RAW_CAMERAS:
        values = {}
        for name, count in _CAMERA_FIELDS.items():
            array = _numbers(entries, f"{name}_0{index}", count, path)
            if array is not None and count in (9, 12):
                array = array.reshape(3, -1)
            values[name] = array
        if any(v is not None for v in values.values()):
            cameras[index] = RawCameraCalib(index=index, path=str(path), **values)
    if not cameras:
        raise DataError(f"{path}: no camera calibration (K_0i / P_rect_0i lines) found")
    for cam in cameras.values():
        if cam.P_rect is not None and (cam.P_rect[0, 0] <= 0 or cam.P_rect[1, 1] <= 0):
            lineno = entries[f"P_rect_0{cam.index}"][0]
            raise DataError(f"{where(path, lineno)}: P_rect_0{cam.index} has a non-positive focal length")
    return cameras


def read_velo_to_cam(path) -> np.ndarray:
    """Parse ``calib_velo_to_cam.txt`` (``R``, ``T``): ``T_cam0_velo`` ``(4, 4)``, velodyne -> unrectified cam0."""
    entries = read_key_values(path)
    R, T = _numbers(entries, "R", 9, path), _numbers(entries, "T", 3, path)
    if R is None or T is None:
        raise DataError(f"{path}: needs both an 'R:' (9 numbers) and a 'T:' (3 numbers) line")
    T_cam0_velo = np.eye(4)
    T_cam0_velo[:3, :3], T_cam0_velo[:3, 3] = R.reshape(3, 3), T
    return T_cam0_velo


def _line(key: str, values) -> str:
    return f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(values, dtype=np.float64).reshape(-1))


def write_cam_to_cam(path, cameras: dict[int, RawCameraCalib], calib_time: str = "01-Jan-2000 00:00:00") -> None:
    """Write ``calib_cam_to_cam.txt`` in KITTI's field order (``%.12e``; fields that are None are left out)."""
    lines = [f"calib_time: {calib_time}", "corner_dist: 0.000000e+00"]
    for index in sorted(cameras):
        cam = cameras[index]
        lines += [_line(f"{name}_0{index}", getattr(cam, name))
                  for name in _CAMERA_FIELDS if getattr(cam, name) is not None]
    _atomic_write_text(path, "\n".join(lines) + "\n")


def write_velo_to_cam(path, T_cam0_velo: np.ndarray, calib_time: str = "01-Jan-2000 00:00:00") -> None:
    """Write ``calib_velo_to_cam.txt`` from ``T_cam0_velo`` ``(4, 4)``."""
    T = np.asarray(T_cam0_velo, dtype=np.float64)
    lines = [f"calib_time: {calib_time}", _line("R", T[:3, :3]), _line("T", T[:3, 3]),
             "delta_f: 0.000000e+00 0.000000e+00", "delta_c: 0.000000e+00 0.000000e+00"]
    _atomic_write_text(path, "\n".join(lines) + "\n")


@dataclass(frozen=True)
class RawCalib:
    """The calibration of one recording date: its cameras and, when present, velodyne -> cam0."""

    cameras: dict
    T_cam0_velo: np.ndarray | None = None
    path: str = ""

    def camera(self, index: int) -> RawCameraCalib:
        if index not in self.cameras:
            raise DataError(f"{self.path}: no calibration for camera {index:02d}")
        return self.cameras[index]

    @property
    def R_rect_00(self) -> np.ndarray:
        """``(4, 4)``: unrectified cam0 -> rectified cam0."""
        cam0 = self.camera(0)
        cam0.require("R_rect")
        R = np.eye(4)
        R[:3, :3] = cam0.R_rect
        return R

    def T_rect0_velo(self) -> np.ndarray:
        """``(4, 4)``: velodyne -> rectified cam0 (the odometry calib's ``Tr``)."""
        if self.T_cam0_velo is None:
            raise DataError(f"{self.path}: no calib_velo_to_cam.txt beside it")
        return self.R_rect_00 @ self.T_cam0_velo

    def velo_to_image(self, cam: int) -> np.ndarray:
        """``(3, 4)`` projection of homogeneous velodyne points into rectified image ``cam``."""
        camera = self.camera(cam)
        camera.require("P_rect")
        return camera.P_rect @ self.T_rect0_velo()

    def rectified(self) -> KittiCalib:
        """The odometry-style calib of the rectified images: ``P0..P3 = P_rect_0i``, ``Tr`` velodyne -> rect cam0."""
        P = {f"P{i}": cam.P_rect for i, cam in self.cameras.items() if cam.P_rect is not None}
        if not P:
            raise DataError(f"{self.path}: no P_rect_0i line")
        Tr = self.T_rect0_velo()[:3] if self.T_cam0_velo is not None else None
        return KittiCalib(P=P, Tr=Tr, path=self.path)


def read_raw_calib(date_dir) -> RawCalib:
    """Read ``DATE/calib_cam_to_cam.txt`` and, if present, ``DATE/calib_velo_to_cam.txt``."""
    date_dir = Path(date_dir)
    cam_path, velo_path = date_dir / "calib_cam_to_cam.txt", date_dir / "calib_velo_to_cam.txt"
    cameras = read_cam_to_cam(cam_path)
    T_cam0_velo = read_velo_to_cam(velo_path) if velo_path.is_file() else None
    return RawCalib(cameras=cameras, T_cam0_velo=T_cam0_velo, path=str(cam_path))


def read_camera_calib(path, camera_index: int) -> tuple[KittiCalib, str]:
    """A KITTI calib file with a row for camera ``camera_index``, and that row's name.

    ``calib_cam_to_cam.txt`` (KITTI raw) is read with
    :func:`read_raw_calib` (its folder's files) as ``P_rect_0i -> Pi``;
    any other name as an odometry ``calib.txt`` (:func:`~undeepvo.data.kitti.read_calib`).

    Returns:
        ``(calib, row)``: ``calib.P[f"P{camera_index}"]`` is the camera's ``(3, 4)`` rectified projection;
        ``row`` is its name in the file (``"P_rect_02"`` or ``"P2"``).

    Raises:
        DataError: naming the file and the row it lacks, or a malformed line.
    """
    path = Path(path)
    if path.name == RAW_CALIB_NAME:
        row = f"P_rect_0{camera_index}"
        raw = read_raw_calib(path.parent)
        if camera_index not in raw.cameras or raw.cameras[camera_index].P_rect is None:
            raise DataError(f"{path}: no {row} line (camera {camera_index}'s rectified projection)")
        return raw.rectified(), row
    row = f"P{camera_index}"
    calib = read_calib(path)
    if row not in calib.P:
        raise DataError(f"{path}: no {row} line (camera {camera_index}'s projection)")
    return calib, row


# ---------------------------------------------------------------------------------------------
# Timestamps and velodyne scans
# ---------------------------------------------------------------------------------------------


def read_raw_timestamps(path) -> np.ndarray:
    """Read a raw ``timestamps.txt``: ``(N,)`` float64 seconds since the Unix epoch (~0.2 us resolution at
    these magnitudes; for differences use :func:`read_raw_timestamps_ns`)."""
    return read_raw_timestamps_ns(path) / 1e9


def read_raw_timestamps_ns(path) -> np.ndarray:
    """Read a raw ``timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.nnnnnnnnn`` a line): ``(N,)`` int64 nanoseconds
    since the Unix epoch, exact."""
    values = []
    for lineno, line in enumerate(_read_lines(path), 1):
        text = line.strip()
        if not text:
            continue
        try:
            stamp = np.datetime64(text.replace(" ", "T"), "ns")
        except ValueError:
            raise DataError(
                f"{where(path, lineno)}: not a timestamp 'YYYY-MM-DD HH:MM:SS.nnnnnnnnn': {text[:40]!r}"
            ) from None
        values.append(stamp.astype(np.int64))
    return np.array(values, dtype=np.int64)


def write_raw_timestamps(path, seconds) -> None:
    """Write ``(N,)`` seconds since the epoch as a raw ``timestamps.txt`` (nanosecond digits)."""
    ns = np.round(np.asarray(seconds, dtype=np.float64) * 1e9).astype(np.int64)
    lines = [str(np.datetime64(int(t), "ns")).replace("T", " ") for t in ns]
    _atomic_write_text(path, "\n".join(lines) + "\n")


def read_velodyne_bin(path) -> np.ndarray:
    """Read one velodyne scan: ``(N, 4)`` float32 ``x, y, z, reflectance`` (velodyne frame: x forward,
    y left, z up, metres)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: velodyne scan not found")
    # Check the byte count, not the float count: np.fromfile drops a partial float at the end.
    size = path.stat().st_size
    if size % VELODYNE_POINT_BYTES:
        raise DataError(f"{path}: {size} bytes is not a multiple of {VELODYNE_POINT_BYTES} (one point is 4 float32: "
                        "x, y, z, reflectance); the scan is truncated or not a KITTI velodyne .bin")
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def write_velodyne_bin(path, points: np.ndarray) -> None:
    """Write ``(N, 4)`` ``x, y, z, reflectance`` as float32 (KITTI's ``.bin``)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, reflectance, got {points.shape}")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    np.ascontiguousarray(points, dtype=np.float32).tofile(tmp)
    os.replace(tmp, path)


def frame_name(frame: int) -> str:
    """``5`` -> ``"0000000005"``, the stem of raw frame files."""
    return f"{int(frame):0{FRAME_DIGITS}d}"


# ---------------------------------------------------------------------------------------------
# A raw drive, as a sequence the training dataset reads
# ---------------------------------------------------------------------------------------------


_UNREAD = object()  # RawDrive.poses before the oxts were read


class RawDrive(KittiSequence):
    """One drive ``root/DATE/DATE_drive_NNNN_sync`` with the interface of :class:`KittiSequence`.

    The dataset, validation and inference read it exactly like an odometry sequence: rectified
    stereo images (``image_0i/data``), ``calib`` (a :class:`KittiCalib` of the ``P_rect_0i``),
    ``times``, and ``poses`` (``T_w_cam0``, as in an odometry pose file) from the drive's oxts
    GPS/IMU (:mod:`undeepvo.data.oxts`), read when first used; None for a drive without ``oxts/``.

    Args:
        root: the raw root (holds the DATE folders).
        drive: ``"DATE/DATE_drive_NNNN_sync"`` as in the split lists.
        cameras: ``(left, right)``, ``(2, 3)`` colour or ``(0, 1)`` grey.
        require_right: whether the right images must exist.
        depth_dir: optional folder of 16-bit GT depth PNGs for the left camera, named like the images
            (e.g. the annotated ``proj_depth/groundtruth/image_02``); default: that folder inside the drive.

    Attributes beyond :class:`KittiSequence`: ``raw_calib`` (:class:`RawCalib`), ``velodyne_dir``,
    ``pair_starts`` (None: every ``(k, k+1)``; see :func:`split_sequences`).
    """

    def __init__(self, root, drive: str, cameras=(2, 3), require_right: bool = True, depth_dir=None):
        # KittiSequence.__init__ is not called: it finds its files under root/sequences/NN. This sets the
        # same attributes from the raw layout, so every KittiSequence accessor works unchanged.
        self.root = Path(root)
        self.name = str(drive).strip("/")
        self.path = self.root / self.name
        if not self.path.is_dir():
            raise DataError(f"{self.path}: raw drive folder not found")
        self.left_cam, self.right_cam = cameras
        self.grayscale = self.left_cam in (0, 1)
        self.left_files = list_images(self._image_dir(self.left_cam))
        self.right_files = []
        if require_right or self._image_dir(self.right_cam).is_dir():
            self.right_files = list_images(self._image_dir(self.right_cam))
            if [p.name for p in self.right_files] != [p.name for p in self.left_files]:
                raise DataError(
                    f"{self._image_dir(self.right_cam)}: frames differ from {self._image_dir(self.left_cam)} "
                    f"({len(self.right_files)} vs {len(self.left_files)} files, or other names)"
                )
        self.raw_calib = read_raw_calib(self.path.parent)
        self.calib = self.raw_calib.rectified()
        self.width, self.height = image_size(self.left_files[0])
        stamps = self._image_dir(self.left_cam).parent / "timestamps.txt"
        self.times = None  # seconds from the first frame
        if stamps.is_file():
            ns = read_raw_timestamps_ns(stamps)
            if len(ns) < len(self.left_files):
                raise DataError(f"{stamps}: {len(ns)} timestamps for {len(self.left_files)} frames")
            self.times = (ns[: len(self.left_files)] - ns[0]) / 1e9
        self._poses = _UNREAD
        self.depth_dir = Path(depth_dir) if depth_dir is not None else (
            self.path / "proj_depth" / "groundtruth" / f"image_0{self.left_cam}")
        self.velodyne_dir = self.path / "velodyne_points" / "data"
        self.pair_starts: np.ndarray | None = None
        self._positions = {p.stem: i for i, p in enumerate(self.left_files)}

    def _image_dir(self, cam: int) -> Path:
        return self.path / f"image_0{cam}" / "data"

    @property
    def poses(self) -> np.ndarray | None:
        """``(N, 4, 4)`` GT ``T_w_cam0`` from the oxts (None without an ``oxts/`` folder), read once.

        Raises:
            DataError: the oxts or the calibration files are malformed (named with the line).
        """
        if self._poses is _UNREAD:
            self._poses = None
            if (self.path / "oxts").is_dir():
                from undeepvo.data.oxts import drive_ground_truth  # oxts builds on this module

                T = self.T_cam0_left
                self._poses = T @ drive_ground_truth(self.root, self.name, self.left_cam) @ np.linalg.inv(T)
        return self._poses

    def position(self, frame: int) -> int:
        """Index into :attr:`left_files` of raw frame number ``frame``."""
        stem = frame_name(frame)
        if stem not in self._positions:
            raise DataError(f"{self._image_dir(self.left_cam) / (stem + '.png')}: frame not found")
        return self._positions[stem]

    def read_velodyne(self, i: int) -> np.ndarray:
        """``(N, 4)`` float32 scan of frame ``i`` (an index into :attr:`left_files`)."""
        return read_velodyne_bin(self.velodyne_dir / f"{self.left_files[i].stem}.bin")

    def read_depth(self, i: int) -> np.ndarray:
        path = self.depth_dir / (self.left_files[i].stem + ".png")
        return self._checked(read_depth_png(path), path)


# ---------------------------------------------------------------------------------------------
# Split lists
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SplitEntry:
    """One line of a split list: a drive (``DATE/DATE_drive_NNNN_sync``) or an odometry sequence
    (``"09"``), a frame number, the side (``"l"``, ``"r"`` or ``""``), and where it was read."""

    folder: str
    frame: int
    side: str
    source: str

    @property
    def is_raw(self) -> bool:
        return "/" in self.folder


def read_split(path) -> list[SplitEntry]:
    """Parse a split list (``FOLDER FRAME [l|r]`` a line; odometry sequence numbers become ``"09"``)."""
    entries = []
    for lineno, line in enumerate(_read_lines(path), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (2, 3) or not parts[1].isdigit() or (len(parts) == 3 and parts[2] not in ("l", "r")):
            raise DataError(f"{where(path, lineno)}: expected 'FOLDER FRAME [l|r]', got {line[:60]!r}")
        folder = parts[0].strip("/")
        if folder.isdigit():
            folder = f"{int(folder):02d}"
        entries.append(SplitEntry(folder, int(parts[1]), parts[2] if len(parts) == 3 else "", where(path, lineno)))
    if not entries:
        raise DataError(f"{path}: empty split list")
    return entries


def packaged_splits_dir() -> Path:
    """The folder of split lists shipped with the package."""
    return Path(str(resources.files("undeepvo.data") / "splits"))


def packaged_split_names() -> list[str]:
    return sorted(p.name for p in packaged_splits_dir().iterdir() if p.is_dir())


def split_file(split, part: str = "train") -> Path:
    """The list file of ``part`` (train / val / test) of a split.

    Args:
        split: a packaged split name (``eigen``, ``eigen_benchmark``, ``eigen_zhou``, ``odom``), a folder
            holding ``PART_files.txt``, or a list file (used for any ``part``).
    """
    if part not in SPLIT_PARTS:
        raise ValueError(f"part must be one of {SPLIT_PARTS}, got {part!r}")
    path = Path(split)
    if path.is_file():
        return path
    folder = path if path.is_dir() else packaged_splits_dir() / str(split)
    if not folder.is_dir():
        raise DataError(f"{split}: not a split list, a split folder, or a packaged split "
                        f"({', '.join(packaged_split_names())})")
    candidates = sorted(folder.glob(f"{part}_files*.txt"))
    if not candidates:
        have = ", ".join(p.name for p in sorted(folder.glob("*_files*.txt"))) or "none"
        raise DataError(f"{folder}: no {part}_files.txt (has: {have})")
    if len(candidates) > 1:
        raise DataError(f"{folder}: several {part} lists ({', '.join(p.name for p in candidates)}); name one file")
    return candidates[0]


def open_split_sequence(root, folder: str, cameras=(2, 3), require_right: bool = True) -> KittiSequence:
    """The sequence a split folder names: a :class:`RawDrive` (``DATE/DRIVE``) or an odometry
    :class:`KittiSequence` (``"09"`` under ``root/sequences``)."""
    if "/" in folder:
        return RawDrive(root, folder, cameras=cameras, require_right=require_right)
    return KittiSequence(root, folder, cameras=cameras, require_right=require_right)


def _frame_position(seq: KittiSequence, entry: SplitEntry) -> int:
    if isinstance(seq, RawDrive):
        try:
            return seq.position(entry.frame)
        except DataError as exc:
            raise DataError(f"{entry.source}: {exc}") from None
    if entry.frame >= len(seq):
        raise DataError(f"{entry.source}: frame {entry.frame} is beyond {seq.path} ({len(seq)} frames)")
    return entry.frame


def split_sequences(root, split, part: str = "train", cameras=(2, 3)) -> list[KittiSequence]:
    """The training sequences of a split: one per drive it names, each restricted to the split's pairs.

    Every listed frame ``k`` becomes the training pair ``(k, k+1)``; ``l`` and ``r`` lines of one frame
    give one pair, since every UnDeepVO sample uses both cameras. A listed last frame (no ``k+1``)
    pairs with its predecessor instead.

    Returns:
        Sequences with ``pair_starts`` ``(P,)`` int64 set (sorted, unique), in first-mention order.

    Raises:
        DataError: a drive or frame of the list is missing under ``root`` (naming the list line).
    """
    path = split_file(split, part)
    entries = read_split(path)
    by_folder: dict[str, list[SplitEntry]] = {}
    for entry in entries:
        by_folder.setdefault(entry.folder, []).append(entry)
    sequences = []
    for folder, items in by_folder.items():
        try:
            seq = open_split_sequence(root, folder, cameras)
        except DataError as exc:
            raise DataError(f"{items[0].source}: {exc}") from None
        if len(seq) < 2:
            raise DataError(f"{items[0].source}: {seq.path} has {len(seq)} frame(s); a pair needs 2")
        starts = {min(_frame_position(seq, e), len(seq) - 2) for e in items}
        seq.pair_starts = np.array(sorted(starts), dtype=np.int64)
        sequences.append(seq)
    return sequences


# ---------------------------------------------------------------------------------------------
# Drives of a raw root
# ---------------------------------------------------------------------------------------------


def is_raw_root(root) -> bool:
    """Whether ``root`` is a KITTI raw root: no ``sequences/``, and a DATE folder with a ``calib_cam_to_cam.txt``."""
    root = Path(root)
    return not (root / "sequences").is_dir() and any(root.glob("*/calib_cam_to_cam.txt"))


def find_drives(root, cameras=(2, 3)) -> list[str]:
    """Every drive ``DATE/DATE_drive_NNNN_sync`` under a raw root that has both ``cameras``' images, sorted."""
    root = Path(root)
    drives = []
    for date_dir in sorted(p.parent for p in root.glob("*/calib_cam_to_cam.txt")):
        for drive in sorted(p for p in date_dir.iterdir() if p.is_dir()):
            if all((drive / f"image_0{cam}" / "data").is_dir() for cam in cameras):
                drives.append(f"{date_dir.name}/{drive.name}")
    return drives


def drive_name(drive: str) -> str:
    """``"DATE_drive_NNNN_sync"`` or ``"DATE/DATE_drive_NNNN_sync"`` -> ``"DATE/DATE_drive_NNNN_sync"``
    (the DATE is the name's first 10 characters, e.g. ``2011_09_26``)."""
    name = str(drive).strip().strip("/")
    return name if "/" in name else f"{name[:10]}/{name}"


def open_drives(root, drives=None, cameras=(2, 3)) -> list[RawDrive]:
    """The drives to train on: ``drives`` (names, see :func:`drive_name`), or every drive of :func:`find_drives`.

    Raises:
        DataError: a named drive is missing, or ``root`` holds no drive with both cameras.
    """
    names = [drive_name(d) for d in drives] if drives else find_drives(root, cameras)
    if not names:
        raise DataError(f"{root}: no raw drive with image_0{cameras[0]}/data and image_0{cameras[1]}/data "
                        "(expected DATE/DATE_drive_NNNN_sync/ folders beside DATE/calib_cam_to_cam.txt)")
    return [RawDrive(root, name, cameras=cameras) for name in names]
