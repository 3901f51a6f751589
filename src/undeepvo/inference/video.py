"""Video out: each frame as image | colour-mapped depth | top view of the trajectory so far.

H.264 in MP4 (yuv420p, ``+faststart``), the one kind of video that every browser and player
opens, written by the ffmpeg binary that the ``imageio-ffmpeg`` wheel ships (the optional
``[video]`` extra: ``pip install "undeepvo[video]"``). Frames are streamed to ffmpeg as they are
made, so memory does not grow with the length of the sequence.

:class:`TrajectoryVideo` is the hook of :func:`undeepvo.inference.odometry.run_sequence`: it
takes each batch's images, depth maps and relative poses, chains the poses itself, and draws
the top view in the same frame as ``poses.txt`` (cam0's when a KITTI calib is known).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from undeepvo.errors import ConfigError, DataError
from undeepvo.inference.io import VIDEO_HINT
from undeepvo.inference.plots import FAR_M, NEAR_M, TopViewFrame, depth_colors, draw_top_view, resize_rgb

CRF = 20  # x264 constant quality: 18 is visually lossless, 23 its default; depth colours band at 23+
KEYFRAME_SECONDS = 2.0  # a keyframe every 2 s keeps seeking in a browser quick


def import_imageio_ffmpeg():
    """The ``imageio_ffmpeg`` module, or a :class:`ConfigError` that says how to install it."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise ConfigError(f"writing a video needs the optional package imageio-ffmpeg: {VIDEO_HINT}") from None
    return imageio_ffmpeg


def frame_rate(times: np.ndarray, default: float = 10.0) -> float:
    """Frames per second from timestamps ``(N,)`` seconds: 1 / median step (robust to a dropped
    frame), to 6 decimals (``arange(N) / 10`` gives 10, not 10.000000000000002); ``default`` for
    fewer than two frames or steps that do not increase."""
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1:
        raise ValueError(f"times must be (N,), got {times.shape}")
    steps = np.diff(times)
    if len(steps) == 0 or not np.median(steps) > 0:
        return float(default)
    return round(float(1.0 / np.median(steps)), 6)


class VideoWriter:
    """RGB frames -> H.264 MP4 through imageio-ffmpeg's bundled ffmpeg.

    Args:
        path: ``.mp4`` to write (parent folders are created).
        fps: frame rate, > 0 (fractional rates are kept exactly, e.g. 9.65 for KITTI's times.txt).
        size: ``(width, height)`` of every frame; both must be even (yuv420p halves the chroma).

    Use as a context manager, or call :meth:`close`; :meth:`write` takes ``(H, W, 3)`` uint8.
    """

    def __init__(self, path, fps: float, size: tuple[int, int]):
        imageio_ffmpeg = import_imageio_ffmpeg()
        if not fps > 0:
            raise ConfigError(f"video frame rate must be > 0, got {fps}")
        width, height = size
        if width % 2 or height % 2 or width < 2 or height < 2:
            raise ValueError(f"video size must be even, got {width}x{height}")
        self.path, self.fps, self.size, self.frames = Path(path), float(fps), (int(width), int(height)), 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._encoder = imageio_ffmpeg.write_frames(
            str(self.path), self.size, fps=self.fps, codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
            quality=None, macro_block_size=1, ffmpeg_log_level="error",
            output_params=["-crf", str(CRF), "-g", str(max(1, round(KEYFRAME_SECONDS * self.fps))),
                           "-movflags", "+faststart"],
        )
        self._encoder.send(None)  # starts ffmpeg

    def write(self, frame: np.ndarray) -> None:
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.shape != (self.size[1], self.size[0], 3):
            expected = (self.size[1], self.size[0], 3)
            raise ValueError(f"frame must be {expected} uint8, got {frame.shape} {frame.dtype}")
        try:
            self._encoder.send(np.ascontiguousarray(frame).tobytes())
        except (OSError, RuntimeError) as exc:
            raise DataError(f"{self.path}: ffmpeg failed while writing frame {self.frames} ({exc})") from None
        self.frames += 1

    def close(self) -> None:
        if self._encoder is not None:
            encoder, self._encoder = self._encoder, None
            encoder.close()  # waits for ffmpeg to finish the file

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def even(n: int) -> int:
    return n + (n % 2)


def compose_frame(image: np.ndarray, depth: np.ndarray | None, top_view: np.ndarray) -> np.ndarray:
    """``image | depth colours | top view`` side by side, padded (black) to even sides.

    Args:
        image: ``(H, W, 3)`` uint8. depth: ``(h, w)`` metres (resized to ``H x W``) or None (a
            black panel). top_view: ``(S, S', 3)`` uint8 with ``S = H``.

    Returns:
        ``(even(H), even(2 W + S'), 3)`` uint8.
    """
    height, width = image.shape[:2]
    if top_view.shape[0] != height:
        raise ValueError(f"top view must be {height} px high like the image, got {top_view.shape}")
    colours = np.zeros_like(image) if depth is None else resize_rgb(depth_colors(depth, NEAR_M, FAR_M), width, height)
    row = np.concatenate([image, colours, top_view], axis=1)
    padded = np.zeros((even(row.shape[0]), even(row.shape[1]), 3), np.uint8)
    padded[: row.shape[0], : row.shape[1]] = row
    return padded


class TrajectoryVideo:
    """Streams ``image | depth | top view so far`` frames of a VO run into an MP4.

    Args:
        path: the ``.mp4``. fps: the input's frame rate (see :func:`frame_rate`).
        T_cam0_camera: ``(4, 4)`` or None: draw cam0's trajectory (like ``poses.txt``) rather than
            the input camera's.
        reference: ``(M, 4, 4)`` poses drawn underneath in full (e.g. KITTI GT), or None.

    Use as a context manager (leaving it finishes the file, also after an error); :meth:`add`
    takes each batch in order; :meth:`info` describes the finished file.
    """

    def __init__(self, path, fps: float, T_cam0_camera: np.ndarray | None = None, reference: np.ndarray | None = None):
        import_imageio_ffmpeg()  # fail before the run, not after it
        self.path, self.fps = Path(path), float(fps)
        self._T = None if T_cam0_camera is None else np.asarray(T_cam0_camera, dtype=np.float64)
        self._reference = None if reference is None else np.asarray(reference, dtype=np.float64)[:, [0, 2], 3]
        self._positions: list[np.ndarray] = []  # (x, z) of every frame so far
        self._pose = None  # T_w_k of the last frame, in the input camera's frame
        self._window = TopViewFrame.around(self._reference) if self._reference is not None else None
        self._writer: VideoWriter | None = None

    def add(self, images: list[np.ndarray], depths: np.ndarray | None, relative: np.ndarray) -> None:
        """One batch: ``images`` ``n x (H, W, 3)`` uint8, ``depths`` ``(n, h, w)`` metres or None, and
        ``relative`` ``(m, 4, 4)`` ``T_(k-1)_k`` with ``m = n`` (``n - 1`` for the first batch)."""
        relative = np.asarray(relative, dtype=np.float64).reshape(-1, 4, 4)
        first = self._pose is None
        if len(relative) != len(images) - (1 if first else 0):
            raise ValueError(f"{len(images)} images need {len(images) - first} relative poses, got {len(relative)}")
        if depths is not None and len(depths) != len(images):
            raise ValueError(f"{len(images)} images but {len(depths)} depth maps")
        poses = [np.eye(4)] if first else []
        previous = np.eye(4) if first else self._pose
        for T in relative:
            previous = previous @ T
            poses.append(previous)
        self._pose = poses[-1]
        for k, (image, pose) in enumerate(zip(images, poses)):
            if self._T is not None:
                pose = self._T @ pose @ np.linalg.inv(self._T)
            self._positions.append(pose[[0, 2], 3])
            self._write(image, None if depths is None else depths[k])

    def _write(self, image: np.ndarray, depth: np.ndarray | None) -> None:
        height = image.shape[0]
        points = np.stack(self._positions)
        self._window = TopViewFrame.around(points) if self._window is None else self._window.grown(points[-1])
        length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0
        top = draw_top_view(points, height, self._window, self._reference,
                            label=f"frame {len(points) - 1}  {length:.1f} m")
        frame = compose_frame(image, depth, top)
        if self._writer is None:
            self._writer = VideoWriter(self.path, self.fps, (frame.shape[1], frame.shape[0]))
        self._writer.write(frame)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._writer is not None:
            self._writer.close()

    def info(self) -> dict:
        """``{"path", "frames", "fps", "width", "height", "duration_s", "bytes"}`` of the finished file."""
        if self._writer is None:
            raise DataError(f"{self.path}: no frame was written")
        self._writer.close()
        width, height = self._writer.size
        frames = self._writer.frames
        return {"path": str(self.path), "frames": frames, "fps": self.fps, "width": width, "height": height,
                "duration_s": frames / self.fps, "bytes": self.path.stat().st_size}


def read_video_info(path) -> dict:
    """``{"frames", "fps", "width", "height", "duration_s", "codec"}`` of a video file, as ffmpeg
    reads it (frames are counted by decoding, which is exact)."""
    imageio_ffmpeg = import_imageio_ffmpeg()
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: video not found")
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    reader.close()
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
    fps = float(meta["fps"])
    return {"frames": int(frames), "fps": fps, "width": int(meta["size"][0]), "height": int(meta["size"][1]),
            "duration_s": float(meta["duration"]), "codec": meta.get("codec")}
