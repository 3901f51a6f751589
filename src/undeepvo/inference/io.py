"""What ``undeepvo infer`` reads and writes: image sources, intrinsics, trajectory files.

Sources (:func:`open_source`):

* a KITTI odometry sequence folder (``sequences/NN``): images from ``image_<camera>/``,
  intrinsics and extrinsics from ``calib.txt``, timestamps from ``times.txt``;
* a KITTI raw drive (``RAW_ROOT/DATE/DATE_drive_NNNN_sync``, its ``image_0<camera>/`` or
  ``image_0<camera>/data/``; see :mod:`undeepvo.data.kitti_raw`): images from ``image_0<camera>/data/``,
  intrinsics and extrinsics from row ``P_rect_0<camera>`` of ``DATE/calib_cam_to_cam.txt`` (two levels
  above ``image_0<camera>``), timestamps from ``image_0<camera>/timestamps.txt`` (seconds from the first frame);
* any folder of images (``.png``/``.jpg``, sorted by name; a ``times.txt`` beside them is used);
* a video file (H.264 MP4 and whatever else ffmpeg decodes), read with ``imageio`` and the
  ffmpeg binary of ``imageio-ffmpeg`` (the optional ``[video]`` extra: ``pip install "undeepvo[video]"``).

Grayscale frames (odometry's ``image_0``/``image_1``, raw ``image_00``/``image_01``) are accepted: the
channel is repeated to RGB as they are read, and the source says so once (:attr:`ImageSource.notes`),
since the networks were trained on colour. Frames of one source must share one size
(:func:`check_same_size`); an unreadable or truncated image is a :class:`~undeepvo.errors.DataError`
naming the file.

Trajectory files: KITTI (12 numbers a line, via :func:`undeepvo.data.kitti.write_poses`) and
TUM (``t tx ty tz qx qy qz qw``, the format of the TUM RGB-D benchmark and of ``evo``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from PIL import Image

from undeepvo.data.kitti import (
    IMAGE_SUFFIXES,
    image_size,
    list_images,
    read_image,
    read_times,
)
from undeepvo.data.kitti_raw import RAW_CALIB_NAME, read_camera_calib, read_raw_timestamps_ns
from undeepvo.errors import ConfigError, DataError, where
from undeepvo.geometry.camera import Camera
from undeepvo.geometry.pose import quaternion_to_rotation, rotation_to_quaternion

KITTI_CAMERAS = (0, 1, 2, 3)
DEFAULT_FPS = 10.0  # KITTI's frame rate; used for TUM timestamps when nothing better is known
VIDEO_HINT = 'pip install "undeepvo[video]" (imageio and imageio-ffmpeg, which ships its own ffmpeg)'
# Containers ffmpeg decodes that cameras, phones and dashcams write. Any other file is refused
# up front (a .txt or a checkpoint given by mistake would otherwise fail inside the decoder).
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".ts", ".mts", ".m2ts",
                  ".3gp", ".flv", ".wmv", ".ogv", ".gif", ".h264", ".264", ".hevc", ".h265")
RAW_CAMERA_DIR = re.compile(r"image_0([0-3])")  # a raw drive's camera folder; odometry's are image_[0-3]
GRAY_MODES = ("1", "L", "LA", "I", "I;16", "I;16L", "I;16B", "F")  # PIL modes with one colour channel
GRAYSCALE_NOTE = ("grayscale images: the channel is repeated to RGB; the network was trained on colour images, "
                  "so expect poorer depth and poses than on colour")


# ---------------------------------------------------------------------------------------------
# Image sources
# ---------------------------------------------------------------------------------------------


def as_rgb(image: np.ndarray, name: str) -> np.ndarray:
    """``(H, W)``, ``(H, W, 1)``, ``(H, W, 3)`` or ``(H, W, 4)`` uint8 -> ``(H, W, 3)`` uint8."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise DataError(f"{name}: expected an 8-bit image, got dtype {image.dtype}")
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
        raise DataError(f"{name}: expected an (H, W), (H, W, 3) or (H, W, 4) image, got shape {image.shape}")
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    return np.ascontiguousarray(image[..., :3])


def check_same_size(files: list[Path]) -> tuple[int, int]:
    """``(width, height)`` shared by all ``files`` (read from headers only).

    Raises:
        DataError: naming the first file whose size differs from the first file's, and both sizes.
    """
    width, height = image_size(files[0])
    for path in files[1:]:
        size = image_size(path)
        if size != (width, height):
            raise DataError(
                f"{path}: image size {size[0]}x{size[1]} differs from {files[0].name} ({width}x{height}); "
                "all frames of a sequence must have the same size"
            )
    return width, height


def is_grayscale(path) -> bool:
    """Whether the image file ``path`` has one colour channel (read from its header only)."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            return im.mode in GRAY_MODES
    except (OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{path}: unreadable or corrupt image ({exc})") from None


@dataclass
class ImageSource:
    """A sequence of frames with what is known about them.

    Attributes:
        path: what the user gave. kind: ``"kitti"``, ``"kitti_raw"``, ``"folder"`` or ``"video"``.
        size: ``(width, height)`` of every frame. stems: one name per frame (output file stems).
        times: ``(N,)`` seconds, or None. times_path: where they came from.
        calib_path: the KITTI ``calib.txt`` of a sequence folder or the ``calib_cam_to_cam.txt`` of a
            raw drive, or None.
        fps: frame rate stored in a video, or None.
        grayscale: whether the frames on disk have one channel (they are yielded as RGB all the same).
    """

    path: Path
    kind: str
    size: tuple[int, int]
    stems: list[str]
    times: np.ndarray | None = None
    times_path: Path | None = None
    calib_path: Path | None = None
    fps: float | None = None
    files: list[Path] | None = None
    grayscale: bool = False

    def __len__(self) -> int:
        return len(self.stems)

    @property
    def notes(self) -> list[str]:
        """What the user should know about these frames, once per source (printed and in infer.json)."""
        return [GRAYSCALE_NOTE] if self.grayscale else []

    def frames(self, limit: int | None = None) -> Iterator[tuple[str, np.ndarray]]:
        """Yield ``(stem, image (H, W, 3) uint8)`` in order, at most ``limit`` of them."""
        count = len(self) if limit is None else min(limit, len(self))
        for stem, path in zip(self.stems[:count], self.files[:count]):
            yield stem, self._checked(read_image(path), path)

    def _checked(self, image: np.ndarray, name) -> np.ndarray:
        image = as_rgb(image, str(name))
        h, w = image.shape[:2]
        if (w, h) != self.size:
            raise DataError(f"{name}: image size {w}x{h} differs from the first frame's {self.size[0]}x{self.size[1]}")
        return image


class VideoSource(ImageSource):
    """Frames of a video file, decoded with ``imageio`` (one pass; the frame count is read up front)."""

    def __init__(self, path: Path):
        iio = _import_imageio(path)
        try:
            meta = iio.immeta(path)
            first = next(iter(iio.imiter(path)), None)
        except Exception as exc:  # imageio raises plugin-specific errors for unreadable files
            raise DataError(
                f"{path}: cannot read video frames ({type(exc).__name__}: {str(exc)[:200]}); "
                f"is ffmpeg there? {VIDEO_HINT}"
            ) from None
        if first is None:
            raise DataError(f"{path}: the video has no frames")
        first = as_rgb(first, f"{path} frame 0")
        count = _video_frame_count(iio, path, meta)
        fps = meta.get("fps")
        super().__init__(
            path=path, kind="video", size=(first.shape[1], first.shape[0]),
            stems=[f"{i:06d}" for i in range(count)], fps=float(fps) if fps else None,
        )

    def frames(self, limit: int | None = None) -> Iterator[tuple[str, np.ndarray]]:
        iio = _import_imageio(self.path)
        count = len(self) if limit is None else min(limit, len(self))
        produced = 0
        try:
            for i, frame in enumerate(iio.imiter(self.path)):
                if i >= count:
                    break
                yield self.stems[i], self._checked(frame, f"{self.path} frame {i}")
                produced += 1
        except DataError:
            raise
        except Exception as exc:
            raise DataError(f"{self.path}: cannot decode frame {produced} ({type(exc).__name__}: {str(exc)[:200]})") from None


def _import_imageio(path):
    try:
        import imageio.v3 as iio
    except ImportError:
        raise DataError(
            f"{path}: reading video needs the optional packages imageio and imageio-ffmpeg: {VIDEO_HINT}; "
            "or extract the frames to a folder of PNGs and pass the folder"
        ) from None
    return iio


def _video_frame_count(iio, path, meta) -> int:
    # Counting by decoding is exact for every container; metadata counts are often missing or
    # rounded. Decoding twice costs time but keeps the progress bar and the stems honest.
    try:
        return sum(1 for _ in iio.imiter(path))
    except Exception as exc:
        raise DataError(f"{path}: cannot count video frames ({type(exc).__name__}: {str(exc)[:200]})") from None


def open_source(path, camera_index: int = 2) -> ImageSource:
    """Open a KITTI sequence folder, a KITTI raw drive, a folder of images, or a video file (see module docstring).

    Args:
        path: the sequence folder (holds ``image_<camera_index>/``), a raw drive folder (holds
            ``image_0<camera_index>/data/``) or its ``image_0<camera_index>`` or ``.../data`` folder,
            an image folder, or a video.
        camera_index: which KITTI camera's images to read from a sequence folder or raw drive.

    Raises:
        DataError: naming the path when it is missing, holds no images, or its frames differ in size;
            naming a raw drive's ``timestamps.txt`` when it lacks a frame's line.
        ConfigError: ``path`` is raw camera ``N``'s folder and ``camera_index`` is not ``N``.
    """
    path = Path(path)
    if camera_index not in KITTI_CAMERAS:
        raise ConfigError(f"--camera must be one of {KITTI_CAMERAS}, got {camera_index}")
    if not path.exists():
        raise DataError(f"{path}: not found (expected a KITTI sequence folder, a KITTI raw drive, a folder of images "
                        "or a video file)")
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            raise DataError(f"{path}: a single image; odometry needs at least two frames (pass their folder)")
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            raise DataError(
                f"{path}: not a video or an image folder (videos: {', '.join(VIDEO_SUFFIXES[:6])}, ...; "
                "or give a folder of images or a KITTI sequence folder)"
            )
        return VideoSource(path)
    raw_camera_dir = raw_camera_folder(path, camera_index)
    if raw_camera_dir is not None:
        return _open_raw_camera(path, raw_camera_dir)
    kitti_dirs = sorted(p.name for p in path.glob("image_[0-3]") if p.is_dir())
    if kitti_dirs:
        image_dir = path / f"image_{camera_index}"
        if not image_dir.is_dir():
            raise DataError(
                f"{image_dir}: not found; this KITTI sequence has {', '.join(kitti_dirs)} "
                f"(choose one with --camera)"
            )
        kind, calib_path = "kitti", path / "calib.txt"
    else:
        image_dir, kind, calib_path = path, "folder", None
    files, stems, size = _listed_frames(image_dir)
    times_path = path / "times.txt"
    times = None
    if times_path.is_file():
        times = read_times(times_path)
        if len(times) != len(files):
            raise DataError(f"{times_path}: {len(times)} timestamps for {len(files)} images in {image_dir}")
    return ImageSource(
        path=path, kind=kind, size=size, stems=stems, files=files,
        times=times, times_path=times_path if times is not None else None,
        calib_path=calib_path if calib_path is not None and calib_path.is_file() else None,
        grayscale=is_grayscale(files[0]),
    )


def _listed_frames(image_dir: Path) -> tuple[list[Path], list[str], tuple[int, int]]:
    """``(files, stems, (width, height))`` of the images in ``image_dir``: stems unique, one size."""
    files = list_images(image_dir)
    stems = [p.stem for p in files]
    if len(set(stems)) != len(stems):
        duplicate = next(s for s in stems if stems.count(s) > 1)
        raise DataError(f"{image_dir}: two images share the name {duplicate!r} (outputs are named by file stem)")
    return files, stems, check_same_size(files)


def raw_camera_folder(path, camera_index: int = 2) -> Path | None:
    """The ``image_0N`` folder of a KITTI raw drive named by ``path``, or None when ``path`` is not one.

    ``path`` may be the drive folder (then ``N = camera_index``), ``image_0N`` (holding ``data/``)
    or ``image_0N/data``.

    Raises:
        ConfigError: ``path`` is camera ``N``'s folder and ``camera_index`` differs (the intrinsics
            and the camera's place in the rig follow ``camera_index``, so a silent mismatch would be wrong).
        DataError: a drive folder without ``image_0<camera_index>`` (naming the cameras it has).
    """
    path = Path(path)
    if path.name == "data" and RAW_CAMERA_DIR.fullmatch(path.parent.name):
        camera_dir = path.parent
    elif RAW_CAMERA_DIR.fullmatch(path.name) and (path / "data").is_dir():
        camera_dir = path
    else:
        cameras = sorted(p.name for p in path.glob("image_0[0-3]") if p.is_dir())
        if not cameras:
            return None
        camera_dir = path / f"image_0{camera_index}"
        if not camera_dir.is_dir():
            raise DataError(f"{camera_dir}: not found; this KITTI raw drive has {', '.join(cameras)} "
                            "(choose one with --camera)")
        return camera_dir
    named = int(RAW_CAMERA_DIR.fullmatch(camera_dir.name).group(1))
    if named != camera_index:
        raise ConfigError(f"{path}: this is raw camera {named}'s folder ({camera_dir.name}) but --camera is "
                          f"{camera_index}; pass --camera {named}")
    return camera_dir


def _open_raw_camera(path: Path, camera_dir: Path) -> ImageSource:
    """The frames of ``camera_dir`` (``DRIVE/image_0N``), its timestamps and the date's calibration."""
    files, stems, size = _listed_frames(camera_dir / "data")
    times_path = camera_dir / "timestamps.txt"
    times = raw_frame_times(times_path, stems) if times_path.is_file() else None
    calib_path = camera_dir.parent.parent / RAW_CALIB_NAME  # DATE/calib_cam_to_cam.txt
    return ImageSource(
        path=path, kind="kitti_raw", size=size, stems=stems, files=files,
        times=times, times_path=times_path if times is not None else None,
        calib_path=calib_path if calib_path.is_file() else None, grayscale=is_grayscale(files[0]),
    )


def raw_frame_times(path, stems: list[str]) -> np.ndarray:
    """``(N,)`` seconds from the first of ``stems``, read from a raw ``timestamps.txt``.

    Raw frames are named by their number (``0000000005.png``) and line ``k + 1`` of the file stamps
    frame ``k``, so a drive copied in part (or with gaps) still gets each frame's own time.
    Frames with other names are matched to the lines in order, which needs one line per frame.

    Raises:
        DataError: naming ``path`` when a frame has no line.
    """
    ns = read_raw_timestamps_ns(path)
    if all(stem.isdigit() for stem in stems):
        lines = np.array([int(stem) for stem in stems], dtype=np.int64)
        if lines.max() >= len(ns):
            raise DataError(f"{path}: {len(ns)} timestamps, but frame {stems[int(lines.argmax())]} needs line "
                            f"{int(lines.max()) + 1}")
    elif len(ns) == len(stems):
        lines = np.arange(len(stems))
    else:
        raise DataError(f"{path}: {len(ns)} timestamps for {len(stems)} frames (not named by frame number, "
                        "so they are matched in order)")
    return (ns[lines] - ns[lines[0]]) / 1e9


# ---------------------------------------------------------------------------------------------
# Intrinsics and the camera's place in the KITTI rig
# ---------------------------------------------------------------------------------------------


def parse_intrinsics(text: str, width: int, height: int) -> Camera:
    """``"fx,fy,cx,cy"`` (pixels, at the images' own size) -> :class:`Camera` of ``width x height``.

    Raises:
        ConfigError: naming ``--intrinsics`` unless the text is 4 numbers with positive fx, fy.
    """
    parts = [p for p in str(text).replace(" ", ",").split(",") if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 4 or not all(np.isfinite(values)) or values[0] <= 0 or values[1] <= 0:
        raise ConfigError(
            f"--intrinsics must be 4 numbers fx,fy,cx,cy in pixels with fx, fy > 0 "
            f"(e.g. 718.856,718.856,607.19,185.22), got {text!r}"
        )
    return Camera(values[0], values[1], values[2], values[3], int(width), int(height))


@dataclass(frozen=True)
class CameraSetup:
    """Intrinsics of the frames, and where the camera sits in a KITTI rig when a calib says so.

    Attributes:
        camera: intrinsics at the frames' size.
        intrinsics_from: where they came from (for infer.json).
        T_cam0_camera: ``(4, 4)`` pose of this camera in cam0's frame (rectified rig: an x shift),
            or None when no calib is known; then trajectories stay in the camera's own frame.
        calib_path: the calib file used (``calib.txt`` or ``calib_cam_to_cam.txt``), or None.
    """

    camera: Camera
    intrinsics_from: str
    T_cam0_camera: np.ndarray | None = None
    calib_path: Path | None = None


def resolve_camera(source: ImageSource, camera=None, calib=None, camera_index: int = 2) -> CameraSetup:
    """Intrinsics for ``source``: ``camera`` (a :class:`Camera`, ``"fx,fy,cx,cy"`` or 4 numbers),
    else ``calib`` (a KITTI calib.txt, row ``P<camera_index>``, or a raw ``calib_cam_to_cam.txt``, row
    ``P_rect_0<camera_index>``), else the sequence's own calib.txt or the raw drive's ``calib_cam_to_cam.txt``.

    A :class:`Camera` for another image size is resized to the frames' size. Extrinsics
    (``T_cam0_camera``) come from whichever calib is known, even when ``camera`` gives the intrinsics.

    Raises:
        ConfigError: both ``camera`` and ``calib`` given, malformed ``--intrinsics``, or no intrinsics.
        DataError: a malformed calib file (named with its line).
    """
    if camera is not None and calib is not None:
        raise ConfigError("give either --intrinsics or --calib, not both")
    width, height = source.size
    calib_path = Path(calib) if calib is not None else source.calib_path
    if calib is not None and not calib_path.is_file():
        raise DataError(f"{calib_path}: calib file not found (--calib)")
    kitti_calib, row = read_camera_calib(calib_path, camera_index) if calib_path is not None else (None, None)
    T_cam0_camera = None
    if kitti_calib is not None:
        T_cam0_camera = np.eye(4)
        T_cam0_camera[:3, 3] = kitti_calib.center(camera_index)
    if camera is not None:
        if isinstance(camera, Camera):
            cam = camera if (camera.width, camera.height) == (width, height) else camera.resized(width, height)
            origin = "camera argument"
        else:
            text = camera if isinstance(camera, str) else ",".join(str(v) for v in camera)
            cam = parse_intrinsics(text, width, height)
            origin = "--intrinsics"
        return CameraSetup(cam, origin, T_cam0_camera, calib_path)
    if kitti_calib is None:
        found = (f"; a KITTI raw drive uses {source.files[0].parents[3] / RAW_CALIB_NAME}, which is not there"
                 if source.kind == "kitti_raw" else "; a KITTI sequence folder uses its calib.txt")
        raise ConfigError(
            f"{source.path}: no intrinsics: pass --intrinsics fx,fy,cx,cy (pixels at the images' size) "
            f"or --calib FILE (KITTI calib.txt or calib_cam_to_cam.txt){found}"
        )
    cam = kitti_calib.camera(camera_index, width, height)
    return CameraSetup(cam, f"{calib_path} {row}", T_cam0_camera, calib_path)


def camera_to_cam0(poses: np.ndarray, T_cam0_camera: np.ndarray) -> np.ndarray:
    """Trajectory of camera ``c`` -> trajectory of cam0, both relative to their own frame 0.

    ``T_w_cam0 = T_cam0_c @ T_w_c @ T_c_cam0``: what KITTI's ``poses/NN.txt`` hold.

    Args:
        poses: ``(N, 4, 4)`` ``T_w_c`` with ``T_w_0 = I``. T_cam0_camera: ``(4, 4)``.

    Returns:
        ``(N, 4, 4)`` float64.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
    return T_cam0_camera @ poses @ np.linalg.inv(T_cam0_camera)


# ---------------------------------------------------------------------------------------------
# Timestamps and TUM trajectories
# ---------------------------------------------------------------------------------------------


def frame_times(source: ImageSource, count: int, fps: float | None = None) -> tuple[np.ndarray, str]:
    """``(count,)`` timestamps in seconds and where they came from.

    Order: an explicit ``fps`` (``--fps``), the source's ``times.txt``, a video's own frame rate,
    then KITTI's 10 Hz.
    """
    if fps is not None:
        if not fps > 0:
            raise ConfigError(f"--fps must be > 0, got {fps}")
        return np.arange(count) / float(fps), f"frame index / {fps:g} Hz (--fps)"
    if source.times is not None:
        return source.times[:count].astype(np.float64), str(source.times_path)
    rate = source.fps or DEFAULT_FPS
    origin = "the video's frame rate" if source.fps else "default"
    return np.arange(count) / rate, f"frame index / {rate:g} Hz ({origin})"


def write_tum(path, times: np.ndarray, poses: np.ndarray) -> Path:
    """Write ``t tx ty tz qx qy qz qw`` per frame. ``times (N,)`` seconds, ``poses (N, 4, 4)`` ``T_w_k``."""
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or times.shape != (len(poses),):
        raise ValueError(f"need times (N,) and poses (N, 4, 4), got {times.shape} and {poses.shape}")
    q = rotation_to_quaternion(poses[:, :3, :3])
    rows = np.concatenate([times[:, None], poses[:, :3, 3], q], 1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{r[0]:.6f} " + " ".join(f"{v:.9e}" for v in r[1:]) + "\n" for r in rows))
    return path


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: ``(times (N,), poses (N, 4, 4))``; lines starting with ``#`` are skipped."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError as exc:
            raise DataError(f"{where(path, lineno)}: not a list of numbers ({exc})") from None
        if len(values) != 8:
            raise DataError(f"{where(path, lineno)}: expected 8 numbers (t tx ty tz qx qy qz qw), found {len(values)}")
        rows.append(values)
    if not rows:
        raise DataError(f"{path}: no poses")
    rows = np.array(rows)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, 3] = rows[:, 1:4]
    poses[:, :3, :3] = quaternion_to_rotation(rows[:, 4:8])
    return rows[:, 0], poses
