"""Readers and writers for the KITTI odometry layout.

Layout (``root`` is the folder that holds ``sequences/`` and ``poses/``)::

    root/sequences/NN/image_0|image_1|image_2|image_3/000000.png ...
    root/sequences/NN/calib.txt        P0..P3 (3x4 rectified projections), Tr (velodyne -> cam0)
    root/sequences/NN/times.txt        one timestamp (s) per frame
    root/sequences/NN/depth_2/*.png    optional: 16-bit depth for cam2, metres * 256, 0 = invalid
    root/poses/NN.txt                  optional: T_w_cam0 per frame, 12 numbers (row-major 3x4)

Every reader raises :class:`~undeepvo.errors.DataError` naming the file (and the line) on bad input.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from undeepvo.errors import DataError, where
from undeepvo.geometry.camera import Camera

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEPTH_SCALE = 256.0  # KITTI depth PNGs store metres * 256 in uint16
DEPTH_MAX_M = 80.0


# ---------------------------------------------------------------------------------------------
# Plain-text matrices: calib.txt, poses/NN.txt, times.txt
# ---------------------------------------------------------------------------------------------


def _parse_floats(text: str, path, lineno: int, expected: int | None = None) -> np.ndarray:
    try:
        values = np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError as exc:
        raise DataError(f"{where(path, lineno)}: not a list of numbers ({exc})") from None
    if expected is not None and values.size != expected:
        raise DataError(f"{where(path, lineno)}: expected {expected} numbers, found {values.size}")
    if not np.all(np.isfinite(values)):
        raise DataError(f"{where(path, lineno)}: non-finite value (nan or inf)")
    return values


def _read_lines(path) -> list[str]:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        return path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read ({exc})") from None


@dataclass(frozen=True)
class KittiCalib:
    """Rectified projection matrices ``P0..P3`` (``(3, 4)`` each) and optional ``Tr`` (``(3, 4)``)."""

    P: dict = field(default_factory=dict)  # name ("P0".."P3") -> (3, 4) float64
    Tr: np.ndarray | None = None
    path: str = ""

    def projection(self, cam: int) -> np.ndarray:
        key = f"P{cam}"
        if key not in self.P:
            raise DataError(f"{self.path}: no {key} line")
        return self.P[key]

    def camera(self, cam: int, width: int, height: int) -> Camera:
        """Intrinsics of camera ``cam`` (0..3) for images of ``width x height`` as stored on disk."""
        return Camera.from_K(self.projection(cam)[:, :3], width, height)

    def center(self, cam: int) -> np.ndarray:
        """Optical centre of camera ``cam`` in rectified cam0 coordinates (metres), ``(3,)``."""
        P = self.projection(cam)
        return -np.linalg.solve(P[:, :3], P[:, 3])

    def baseline(self, left: int = 2, right: int = 3) -> float:
        """Distance between the optical centres of two cameras, in metres."""
        return float(np.linalg.norm(self.center(right) - self.center(left)))


UNLABELLED_CALIB_ORDER = ("P0", "P1", "P2", "P3", "Tr")


def read_calib(path) -> KittiCalib:
    """Parse a KITTI odometry ``calib.txt``: lines ``P0: 12 numbers`` ... and optionally ``Tr:``.

    Files written without the labels (12 numbers a line, as some tools and dataset mirrors do)
    are read as ``P0, P1, P2, P3, Tr`` in that order. A file must not mix the two forms, and a
    key must not appear twice.
    """
    P, Tr, seen, unlabelled, labelled = {}, None, set(), 0, False
    for lineno, line in enumerate(_read_lines(path), 1):
        if not line.strip():
            continue
        if ":" in line:
            key, rest = line.split(":", 1)
            key = key.strip()
            labelled = True
        else:
            if unlabelled >= len(UNLABELLED_CALIB_ORDER):
                raise DataError(f"{where(path, lineno)}: more than {len(UNLABELLED_CALIB_ORDER)} unlabelled rows")
            key, rest = UNLABELLED_CALIB_ORDER[unlabelled], line
            unlabelled += 1
        if labelled and unlabelled:
            raise DataError(f"{where(path, lineno)}: mixes labelled ('P0: ...') and unlabelled rows")
        if key not in UNLABELLED_CALIB_ORDER:
            continue  # other keys (e.g. raw-calib extras) are not needed here
        if key in seen:
            raise DataError(f"{where(path, lineno)}: {key} appears twice")
        seen.add(key)
        m = _parse_floats(rest, path, lineno, 12).reshape(3, 4)
        if key == "Tr":
            Tr = m
        else:
            if m[0, 0] <= 0 or m[1, 1] <= 0:
                raise DataError(f"{where(path, lineno)}: {key} has a non-positive focal length")
            P[key] = m
    if not P:
        raise DataError(f"{path}: no projection matrix (P0..P3) found")
    return KittiCalib(P=P, Tr=Tr, path=str(path))


def write_calib(path, P: dict, Tr: np.ndarray | None = None) -> None:
    """Write ``calib.txt`` in KITTI's format (``%.12e``). ``P`` maps ``"P0".."P3"`` to ``(3, 4)``."""
    lines = [f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(P[k]).reshape(-1)) for k in sorted(P)]
    if Tr is not None:
        lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.asarray(Tr).reshape(-1)))
    _atomic_write_text(path, "\n".join(lines) + "\n")


def read_poses(path) -> np.ndarray:
    """Read a KITTI pose file: one ``T_w_cam`` per line, 12 numbers (row-major 3x4).

    Returns:
        ``(N, 4, 4)`` float64.
    """
    rows = []
    for lineno, line in enumerate(_read_lines(path), 1):
        if not line.strip():
            continue
        rows.append(_parse_floats(line, path, lineno, 12))
    if not rows:
        raise DataError(f"{path}: no poses")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.stack(rows).reshape(-1, 3, 4)
    return poses


def write_poses(path, poses: np.ndarray) -> None:
    """Write ``(N, 4, 4)`` (or ``(N, 3, 4)``) poses in KITTI format (``%.9e``)."""
    poses = np.asarray(poses)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must be (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    lines = [" ".join(f"{v:.9e}" for v in p[:3].reshape(-1)) for p in poses]
    _atomic_write_text(path, "\n".join(lines) + "\n")


def read_times(path) -> np.ndarray:
    """Read ``times.txt``: one timestamp in seconds per line. Returns ``(N,)`` float64."""
    values = []
    for lineno, line in enumerate(_read_lines(path), 1):
        if line.strip():
            values.append(_parse_floats(line, path, lineno, 1)[0])
    return np.array(values, dtype=np.float64)


def write_times(path, times) -> None:
    _atomic_write_text(path, "".join(f"{t:.6e}\n" for t in np.asarray(times, dtype=np.float64)))


def _atomic_write_text(path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------------


def read_image(path, grayscale: bool = False) -> np.ndarray:
    """Read an 8-bit image. Returns ``(H, W, 3)`` uint8 (or ``(H, W)`` with ``grayscale``)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image not found")
    try:
        with Image.open(path) as im:
            im = im.convert("L" if grayscale else "RGB")
            return np.asarray(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{path}: unreadable or corrupt image ({exc})") from None


def image_size(path) -> tuple[int, int]:
    """``(width, height)`` of an image, read from its header only."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise DataError(f"{path}: image not found") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{path}: unreadable or corrupt image ({exc})") from None


def write_image(path, image: np.ndarray, compress_level: int = 6) -> None:
    """Write a uint8 ``(H, W)`` or ``(H, W, 3)`` image as PNG (``compress_level`` 1 is ~6x faster
    to write than the default 6, for ~20% larger files)."""
    Image.fromarray(np.ascontiguousarray(image)).save(path, compress_level=compress_level)


def read_depth_png(path) -> np.ndarray:
    """Read a KITTI 16-bit depth PNG. Returns ``(H, W)`` float32 metres, 0 where invalid."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: depth map not found")
    try:
        with Image.open(path) as im:
            raw = np.asarray(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{path}: unreadable or corrupt depth PNG ({exc})") from None
    if raw.dtype not in (np.uint16, np.int32) or raw.ndim != 2:
        raise DataError(f"{path}: expected a single-channel 16-bit PNG, got {raw.dtype} with shape {raw.shape}")
    return raw.astype(np.float32) / DEPTH_SCALE


def write_depth_png(path, depth_m: np.ndarray, max_depth: float = DEPTH_MAX_M, compress_level: int = 6) -> None:
    """Write metres as a KITTI 16-bit depth PNG (x256); non-finite, <= 0 or > ``max_depth`` -> 0."""
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0) & (d <= max_depth)
    raw = np.where(valid, np.round(d * DEPTH_SCALE), 0).astype(np.uint16)
    Image.fromarray(raw).save(path, compress_level=compress_level)


def list_images(folder) -> list[Path]:
    """Sorted image files in ``folder``; raises if the folder is missing or has no images."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DataError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


# ---------------------------------------------------------------------------------------------
# A whole sequence
# ---------------------------------------------------------------------------------------------


class KittiSequence:
    """One odometry sequence ``root/sequences/NN`` with its stereo images, calib and optional GT.

    Args:
        root: dataset root (holds ``sequences/`` and optionally ``poses/``).
        sequence: sequence name, e.g. ``"09"``.
        cameras: ``(left, right)`` camera indices, ``(2, 3)`` for colour, ``(0, 1)`` for grey.
        require_right: whether the right images must exist (training needs them, inference not).
    """

    def __init__(self, root, sequence: str, cameras=(2, 3), require_right: bool = True):
        self.root = Path(root)
        self.name = str(sequence)
        self.path = self.root / "sequences" / self.name
        if not self.path.is_dir():
            raise DataError(f"{self.path}: sequence folder not found")
        self.left_cam, self.right_cam = cameras
        self.grayscale = self.left_cam in (0, 1)
        self.left_files = list_images(self.path / f"image_{self.left_cam}")
        self.right_files: list[Path] = []
        right_dir = self.path / f"image_{self.right_cam}"
        if require_right or right_dir.is_dir():
            self.right_files = list_images(right_dir)
            if len(self.right_files) != len(self.left_files):
                raise DataError(
                    f"{self.path}: image_{self.left_cam} has {len(self.left_files)} frames "
                    f"but image_{self.right_cam} has {len(self.right_files)}"
                )
            left_names = [p.name for p in self.left_files]
            right_names = [p.name for p in self.right_files]
            if left_names != right_names:
                bad = next(a for a, b in zip(left_names, right_names) if a != b)
                raise DataError(f"{right_dir}: file names differ from image_{self.left_cam} (first: {bad})")
        self.calib = read_calib(self.path / "calib.txt")
        self.width, self.height = image_size(self.left_files[0])
        if self.right_files:
            rsize = image_size(self.right_files[0])
            if rsize != (self.width, self.height):
                raise DataError(
                    f"{self.right_files[0]}: size {rsize[0]}x{rsize[1]} differs from the left image "
                    f"{self.left_files[0]} ({self.width}x{self.height})"
                )
        times_path = self.path / "times.txt"
        self.times = read_times(times_path) if times_path.is_file() else None
        if self.times is not None and len(self.times) != len(self.left_files):
            raise DataError(f"{times_path}: {len(self.times)} timestamps for {len(self.left_files)} frames")
        pose_path = self.root / "poses" / f"{self.name}.txt"
        self.poses = read_poses(pose_path) if pose_path.is_file() else None  # T_w_cam0, (N, 4, 4)
        if self.poses is not None and len(self.poses) != len(self.left_files):
            raise DataError(f"{pose_path}: {len(self.poses)} poses for {len(self.left_files)} frames")
        self.depth_dir = self.path / f"depth_{self.left_cam}"

    def __len__(self) -> int:
        return len(self.left_files)

    @property
    def camera(self) -> Camera:
        """Intrinsics of the left camera at the stored image size."""
        return self.calib.camera(self.left_cam, self.width, self.height)

    @property
    def baseline(self) -> float:
        return self.calib.baseline(self.left_cam, self.right_cam)

    @property
    def T_cam0_left(self) -> np.ndarray:
        """``(4, 4)`` transform from the left camera's frame to cam0's: a translation by the left camera's
        optical centre (rectified cameras share orientation; KITTI's P2 centre is (-0.060, 0.001, -0.004) m)."""
        T = np.eye(4)
        T[:3, 3] = self.calib.center(self.left_cam)
        return T

    def poses_left(self) -> np.ndarray | None:
        """GT poses of the left camera, ``T_w_left`` ``(N, 4, 4)``, in the left camera's first frame."""
        if self.poses is None:
            return None
        T = self.T_cam0_left
        return np.linalg.inv(T) @ self.poses @ T

    def read_left(self, i: int) -> np.ndarray:
        return self._checked(read_image(self.left_files[i], self.grayscale), self.left_files[i])

    def read_right(self, i: int) -> np.ndarray:
        return self._checked(read_image(self.right_files[i], self.grayscale), self.right_files[i])

    def has_depth(self) -> bool:
        return self.depth_dir.is_dir()

    def read_depth(self, i: int) -> np.ndarray:
        path = self.depth_dir / (self.left_files[i].stem + ".png")
        return self._checked(read_depth_png(path), path)

    def _checked(self, array: np.ndarray, path) -> np.ndarray:
        h, w = array.shape[:2]
        if (w, h) != (self.width, self.height):
            raise DataError(f"{path}: size {w}x{h} differs from the sequence's {self.width}x{self.height}")
        return array
