"""Monocular visual odometry and depth at test time, as in UnDeepVO (Sec. III-C).

At test time only the left camera is used: the pose network sees consecutive frames ``(k, k+1)``
and predicts ``T_k_k1``; chaining gives the trajectory ``T_w_k = T_w_(k-1) @ T_(k-1)_k`` with
``T_w_0 = I``. The depth network maps each frame to metric depth. Both outputs are in metres
because training used a stereo pair with a known baseline; :class:`InferenceEngine` rescales them
for the focal length of the camera at hand (that is why intrinsics are required).

Two ways in, with the same arithmetic (:func:`infer_frames`):

* :class:`Odometry` -- streaming, one frame per :meth:`Odometry.step`, for live use, or a
  pipeline of frames with :meth:`Odometry.stream`;
* :func:`run_sequence` -- a whole sequence in batches, written to disk (what ``undeepvo infer`` runs).

Both take a checkpoint (the PyTorch networks) or an export folder (:class:`~undeepvo.inference.fast.FastEngine`):
``undeepvo export --fast`` (the int8 fast path under ONNX Runtime) or ``undeepvo export --format
aoti`` (both networks compiled ahead of time by TorchInductor, bf16 on CPUs that compute it natively).
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, nullcontext
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from undeepvo import __version__
from undeepvo.data.kitti import write_image, write_poses
from undeepvo.errors import ConfigError, DataError
from undeepvo.geometry.camera import Camera
from undeepvo.utils.precision import check_precision
from undeepvo.utils.paths import (
    check_distinct,
    check_output_file,
    check_output_folder,
    has_entry,
    is_within,
    staged_file,
    staged_folder,
)
from undeepvo.inference.engine import Engine, InferenceEngine, chain_poses, images_to_tensor
from undeepvo.inference.backends import DEFAULT_BACKEND, backend_name, with_backend
from undeepvo.inference.io import (
    ImageSource,
    camera_to_cam0,
    frame_times,
    open_source,
    resolve_camera,
    write_tum,
)

DEPTH_SIZES = ("input", "network")
METADATA_NAME = "infer.json"  # written last: a folder with it is a finished `undeepvo infer` output
OUTPUT_NAMES = ("poses.txt", "poses_tum.txt", "trajectory.png", METADATA_NAME, "depth", "depth_png")


def load_engine(engine_or_checkpoint, device=None, precision: str = "fp32", backend: str = "none") -> Engine:
    """:func:`_load_engine` with the pose back end ``backend`` on top (see
    :mod:`undeepvo.inference.backends`: ``"none"``, the pose network alone; ``"pair"``;
    ``"window"``)."""
    return with_backend(_load_engine(engine_or_checkpoint, device, precision), backend)


def _load_engine(engine_or_checkpoint, device=None, precision: str = "fp32") -> Engine:
    """An :class:`~undeepvo.inference.engine.Engine` as given; the fast path of an ``undeepvo export
    --fast`` folder (:class:`~undeepvo.inference.fast.FastEngine`, CPU); or an
    :class:`InferenceEngine` loaded from a checkpoint path (checked, see
    :func:`undeepvo.models.checkpoint.load_checkpoint`) onto ``device`` (None: cuda when available)."""
    if isinstance(engine_or_checkpoint, Engine):
        return engine_or_checkpoint
    if Path(engine_or_checkpoint).is_dir():
        from undeepvo.inference.fast import FastEngine

        if device is not None and not str(device).startswith("cpu"):
            raise ConfigError(f"--device {device}: the fast path of an export folder runs on the CPU")
        if precision != "fp32":
            raise ConfigError(f"--precision {precision} applies to a checkpoint; an export folder's arithmetic is fixed "
                              "when it is written (see its export.json)")
        return FastEngine.from_dir(engine_or_checkpoint)
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")
    check_precision(precision, torch.device(device).type, "--precision")
    return InferenceEngine.from_checkpoint(engine_or_checkpoint, device=device, precision=precision)


def infer_frames(
    engine: Engine,
    frames: torch.Tensor,
    previous: torch.Tensor | None,
    camera: Camera,
    with_depth: bool = True,
    depth_size: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Relative poses and depth for a run of consecutive frames.

    Args:
        frames: ``(n, 3, h, w)`` in [0, 1] at the network size (see :func:`images_to_tensor`).
        previous: ``(1, 3, h, w)``, the frame just before ``frames[0]``, or None at the start.
        camera: intrinsics of the original images (for the focal-length normalisation).
        depth_size: ``(W, H)`` to resize depth to (bilinear, half-pixel centres); None keeps the network size.

    Returns:
        ``relative``: ``T_(k-1)_k`` ``(m, 4, 4)`` float64 for each consecutive pair, ``m = n`` with a
        ``previous`` frame and ``n - 1`` without. ``depth``: ``(n, H, W)`` float32 metres, or None.
    """
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(f"frames must be (n, 3, h, w), got {tuple(frames.shape)}")
    sequence = frames if previous is None else torch.cat([previous, frames], 0)
    if len(sequence) >= 2:
        relative = engine.relative_poses(sequence[:-1], sequence[1:], camera)
    else:
        relative = np.zeros((0, 4, 4))
    depth = None
    if with_depth:
        d = engine.depth(frames, camera)
        if depth_size is not None and tuple(d.shape[-2:]) != (depth_size[1], depth_size[0]):
            # Plain bilinear, like monodepth's resize to GT size: depth maps are not antialiased.
            d = F.interpolate(d, size=(depth_size[1], depth_size[0]), mode="bilinear", align_corners=False)
        depth = d[:, 0].float().cpu().numpy()
    return relative, depth


class Odometry:
    """Streaming monocular VO: feed frames one at a time.

    Args:
        engine_or_checkpoint: an :class:`~undeepvo.inference.engine.Engine`, a checkpoint path, or
            an export folder (``undeepvo export --fast``: the int8 fast path; ``--format aoti``: the compiled one).
        camera: intrinsics of the frames that will be fed, at their own size.
        device, precision: used when loading a checkpoint (device None: cuda when available).
        backend: the pose back end (:mod:`undeepvo.inference.backends`): ``"none"``, the pose
            network alone (the default here, unlike :func:`run_sequence` and ``undeepvo infer``:
            this is the lowest-latency interface, and with an export folder it computes two frames
            at once); ``"pair"`` or ``"window"`` for the refined trajectory, one frame at a time.

    Example::

        vo = Odometry("run/checkpoints/last.pt", Camera(718.9, 718.9, 607.2, 185.2, 1241, 376))
        for image in frames:                  # (H, W, 3) uint8
            T_w_k, depth = vo.step(image)     # (4, 4) float64, (h_net, w_net) float32 metres

        vo = Odometry("export_dir", camera)   # `undeepvo export --fast` or `--format aoti`: the fast CPU paths
        for T_w_k, depth in vo.stream(camera_frames):   # two frames in flight, one per core
            ...
    """

    def __init__(self, engine_or_checkpoint, camera: Camera, device=None, precision: str = "fp32", backend: str = "none"):
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a Camera, got {type(camera).__name__}")
        self.engine = load_engine(engine_or_checkpoint, device, precision, backend)
        self.camera = camera
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame and the trajectory; the next frame becomes ``T_w_0 = I``."""
        self._previous: torch.Tensor | None = None
        self._poses: list[np.ndarray] = []

    @property
    def trajectory(self) -> list[np.ndarray]:
        """``T_w_k`` ``(4, 4)`` float64 for every frame stepped so far (a copy)."""
        return [p.copy() for p in self._poses]

    def step(self, image: np.ndarray, with_depth: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Add one frame ``(H, W, 3)`` (or ``(H, W)``) uint8 of the camera's size.

        Returns:
            ``T_w_k`` ``(4, 4)`` float64 (identity for the first frame) and depth
            ``(h_net, w_net)`` float32 metres (None with ``with_depth=False``).
        """
        frame = self._network_frame(image, len(self._poses))
        relative, depth = infer_frames(self.engine, frame, self._previous, self.camera, with_depth)
        self._previous = frame
        return self._add(relative, depth)

    def stream(self, images, with_depth: bool = True):
        """:meth:`step` for each of ``images`` (an iterable of frames), yielding ``(T_w_k, depth)`` in
        order. With the fast path, up to ``engine.workers`` frames are computed at once, each on
        its own core: both cores' throughput, at the latency of one frame on one core (the frames
        are read that far ahead). With a PyTorch engine, frames are computed one at a time."""
        first = len(self._poses)

        def jobs():
            for i, image in enumerate(images):
                frame = self._network_frame(image, first + i)
                yield self._previous, frame
                self._previous = frame

        def work(job):
            previous, frame = job
            return infer_frames(self.engine, frame, previous, self.camera, with_depth)

        for relative, depth in self.engine.map_ordered(work, jobs()):
            yield self._add(relative, depth)

    def _network_frame(self, image, index: int) -> torch.Tensor:
        """Frame ``index`` ``(H, W, 3)`` uint8 checked and resized to ``(1, 3, h_net, w_net)``."""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
            raise ValueError(f"image must be (H, W, 3) or (H, W) uint8, got {image.shape} {image.dtype}")
        h, w = image.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise DataError(
                f"frame {index}: size {w}x{h} differs from the camera's "
                f"{self.camera.width}x{self.camera.height} (intrinsics are for that size)"
            )
        return images_to_tensor([image], self.engine.size)

    def _add(self, relative: np.ndarray, depth: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """Chain the next frame's ``T_(k-1)_k`` ``(1, 4, 4)`` (``(0, 4, 4)`` for the first frame)."""
        pose = np.eye(4) if not self._poses else self._poses[-1] @ relative[0]
        self._poses.append(pose)
        return pose.copy(), (depth[0] if depth is not None else None)


# ---------------------------------------------------------------------------------------------
# A whole sequence to disk
# ---------------------------------------------------------------------------------------------


def _chunks(source: ImageSource, count: int, batch: int, size):
    """Yield ``(stems, images, tensor (n, 3, h, w))`` of up to ``batch`` frames (``images``: the
    frames as read, ``(H, W, 3)`` uint8, for the video)."""
    stems, images = [], []
    for stem, image in source.frames(count):
        stems.append(stem)
        images.append(image)
        if len(images) == batch:
            yield stems, images, images_to_tensor(images, size)
            stems, images = [], []
    if images:
        yield stems, images, images_to_tensor(images, size)


def _prefetched(iterator):
    """Iterate ``iterator`` one item ahead in a worker thread: PNG decoding and resizing overlap
    the networks (both release the GIL)."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(next, iterator, None)
        while True:
            item = pending.result()
            if item is None:
                return
            pending = pool.submit(next, iterator, None)
            yield item


def _write_depth_frame(depth_dir: Path, png_dir: Path, stem: str, depth: np.ndarray) -> None:
    from undeepvo.utils.visualize import depth_to_png_array

    np.save(depth_dir / f"{stem}.npy", depth.astype(np.float32, copy=False))
    write_image(png_dir / f"{stem}.png", depth_to_png_array(depth))


def _ground_truth(source: ImageSource, setup, camera_index: int, count: int) -> tuple[np.ndarray | None, str | None, list]:
    """GT poses of the first ``count`` frames, in the frame ``poses.txt`` is written in, where they
    came from, and notes for the user (why a raw drive's oxts could not be used).

    A KITTI sequence ``root/sequences/NN``: ``root/poses/NN.txt`` (cam0). A KITTI raw drive: its oxts
    (:func:`~undeepvo.data.oxts.drive_ground_truth`, the input camera), when the drive has them
    for exactly its images (a partial copy has none). Otherwise ``(None, None, notes)``.
    """
    from undeepvo.data.kitti import read_poses

    if source.kind == "kitti" and setup.T_cam0_camera is not None:
        path = source.path.resolve().parent.parent / "poses" / f"{source.path.resolve().name}.txt"
        return (read_poses(path)[:count], str(path), []) if path.is_file() else (None, None, [])
    if source.kind == "kitti_raw" and source.files:
        from undeepvo.data.oxts import drive_ground_truth

        drive_dir = source.files[0].parent.parent.parent  # DRIVE/image_0N/data/FRAME.png
        if not (drive_dir / "oxts").is_dir():
            return None, None, []
        try:
            poses = drive_ground_truth(drive_dir.parent.parent, f"{drive_dir.parent.name}/{drive_dir.name}", camera_index)
        except DataError as exc:
            return None, None, [f"no ground truth drawn from the oxts: {exc}"]
        return poses[:count], f"{drive_dir / 'oxts'} (camera {camera_index})", []
    return None, None, []


def run_sequence(
    source,
    checkpoint_or_engine,
    out_dir,
    camera=None,
    *,
    calib=None,
    camera_index: int = 2,
    batch: int = 8,
    device=None,
    precision: str = "fp32",
    depth: bool = True,
    depth_size: str = "input",
    max_frames: int | None = None,
    fps: float | None = None,
    plot: bool = True,
    progress: bool = True,
    video=None,
    backend: str = DEFAULT_BACKEND,
) -> dict:
    """Odometry and depth over a whole sequence, written to ``out_dir``.

    Args:
        source: a KITTI sequence folder, a KITTI raw drive (or its ``image_0N`` folder), a folder of images,
            a video file, or an :class:`ImageSource` (see :func:`~undeepvo.inference.io.open_source`).
        checkpoint_or_engine: checkpoint path, ``undeepvo export --fast`` folder, or
            :class:`~undeepvo.inference.engine.Engine` (then ``device`` and ``precision`` are the engine's own). device: None picks cuda when available.
        camera: intrinsics at the images' size (:class:`Camera`, ``"fx,fy,cx,cy"`` or 4 numbers);
            None: from ``calib`` or the sequence's ``calib.txt``.
        calib: a KITTI calib.txt or raw calib_cam_to_cam.txt; ``camera_index`` picks its ``P`` (``P_rect_0N``) row
            and the camera of a sequence folder or raw drive.
        batch: frames per network call. depth: write depth maps. depth_size: ``"input"`` (the
            images' size, so ``eval depth`` compares against GT directly) or ``"network"``.
        max_frames: use only the first frames. fps: timestamps for TUM output (see :func:`frame_times`).
        video: an ``.mp4`` path, or None: also write image | depth | top view of the trajectory so far
            per frame, at the input's frame rate (:class:`undeepvo.inference.video.TrajectoryVideo`).
        backend: the pose back end (:mod:`undeepvo.inference.backends`): ``"none"`` (the pose network
            alone, the fastest), ``"pair"`` or ``"window"``; the default is
            :data:`~undeepvo.inference.backends.DEFAULT_BACKEND`, as in ``undeepvo infer``.

    The outputs are written into a temporary folder beside ``out_dir`` that replaces it once
    complete (a failed or interrupted run leaves ``out_dir`` as it was, never a partial result);
    ``out_dir`` must be new, empty or an earlier ``infer`` output, and must not be or hold an
    input (see :mod:`undeepvo.utils.paths`). A ``video`` outside ``out_dir`` is staged the same way.

    Writes (in ``out_dir``): ``poses.txt`` (KITTI, 12 numbers a line; in cam0's convention when a
    calib is known, like ``poses/NN.txt``), ``poses_tum.txt`` (same poses, ``t tx ty tz qx qy qz qw``),
    ``depth/<stem>.npy`` (float32 metres), ``depth_png/<stem>.png``, ``trajectory.png``, ``infer.json``.

    Returns:
        The metadata written to ``infer.json``: frames, intrinsics, ``calib`` (the calib file used, or
        None), ``grayscale`` and ``notes`` (what to know about the input, e.g. grayscale frames), focal scale, ``pose_frame``
        (``"cam0"`` or ``"camera"``: the input camera's own frame), timing (``frames_per_s``
        end to end, ``network_frames_per_s``), ``path_length_m``, ``video`` (see
        :meth:`~undeepvo.inference.video.TrajectoryVideo.info`; None without one) and ``paths`` (name -> file).
    """
    source_path = source.path if isinstance(source, ImageSource) else Path(source)
    inputs = {"SOURCE": source_path, "--calib": calib,
              "--checkpoint": None if isinstance(checkpoint_or_engine, Engine) else checkpoint_or_engine}
    final = Path(out_dir)
    check_output_folder(final, "--out", inputs=inputs, ours=is_infer_output, staged=True,
                        what=f"an earlier `undeepvo infer` output (no {METADATA_NAME}, or files infer did not write)")
    check_distinct({"--out": final, "--video": video})
    video_inside = video is not None and is_within(video, final)
    if video is not None and not video_inside:
        check_output_file(video, "--video", inputs=inputs, what="a video")
    options = dict(calib=calib, camera_index=camera_index, batch=batch, device=device, precision=precision, depth=depth,
                   depth_size=depth_size, max_frames=max_frames, fps=fps, plot=plot, progress=progress, backend=backend)
    with staged_folder(final) as stage, ExitStack() as files:
        if video is None:
            staged_video = None
        elif video_inside:
            staged_video = stage / Path(video).resolve().relative_to(final.resolve())
        else:
            staged_video = files.enter_context(staged_file(video))
        summary = _run_into(source, checkpoint_or_engine, stage, camera, video=staged_video, **options)
        # Name the final places, not the temporary ones, in the summary and infer.json.
        moved = {str(stage): str(final)} | ({str(staged_video): str(video)} if staged_video is not None else {})
        summary["paths"] = {k: _moved(v, moved) for k, v in summary["paths"].items()}
        if summary["video"]:
            summary["video"]["path"] = _moved(summary["video"]["path"], moved)
        (stage / METADATA_NAME).write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def is_infer_output(folder) -> bool:
    """Whether ``folder`` is an earlier ``infer`` output and nothing else, so that replacing it as a
    whole loses nothing of the user's: it has ``infer.json``, and each entry is an output name or
    a file that ``infer.json`` lists (the video)."""
    folder = Path(folder)
    if not has_entry(METADATA_NAME)(folder):
        return False
    try:
        listed = json.loads((folder / METADATA_NAME).read_text()).get("paths", {}).values()
    except (OSError, ValueError, AttributeError):
        listed = []
    allowed = set(OUTPUT_NAMES) | {Path(p).name for p in listed if Path(p).parent.resolve() == folder.resolve()}
    return all(entry.name in allowed for entry in folder.iterdir())


def _moved(path: str, moved: dict) -> str:
    """``path`` after the renames ``{old: new}`` (of a folder it lies in, or of the file itself)."""
    for old, new in moved.items():
        if path == old or path.startswith(old + "/"):
            return new + path[len(old):]
    return path


def _run_into(source, checkpoint_or_engine, out_dir, camera=None, *, calib=None, camera_index: int = 2, batch: int = 8,
              device=None, precision: str = "fp32", depth: bool = True, depth_size: str = "input",
              max_frames: int | None = None, fps: float | None = None, plot: bool = True, progress: bool = True,
              video=None, backend: str = "none") -> dict:
    """The work of :func:`run_sequence`, written into the empty folder ``out_dir``."""
    if batch < 1:
        raise ConfigError(f"--batch must be >= 1, got {batch}")
    if depth_size not in DEPTH_SIZES:
        raise ConfigError(f"--depth-size must be one of {DEPTH_SIZES}, got {depth_size!r}")
    if max_frames is not None and max_frames < 2:
        raise ConfigError(f"--max-frames must be >= 2 (odometry needs two frames), got {max_frames}")
    source = source if isinstance(source, ImageSource) else open_source(source, camera_index)
    count = len(source) if max_frames is None else min(len(source), max_frames)
    if count < 2:
        raise DataError(f"{source.path}: {len(source)} frame(s); odometry needs at least two images")
    setup = resolve_camera(source, camera, calib, camera_index)
    times, times_from = frame_times(source, count, fps)
    # A raw drive's trajectory stays in its camera's frame: its GT (`undeepvo eval export-poses`,
    # the oxts) is that camera's. An odometry sequence's goes to cam0, like poses/NN.txt.
    T_cam0_camera = setup.T_cam0_camera if source.kind != "kitti_raw" else None
    reference, reference_from, gt_notes = _ground_truth(source, setup, camera_index, count)
    video_out = None
    if video is not None:
        from undeepvo.inference.video import TrajectoryVideo, frame_rate

        video_out = TrajectoryVideo(video, frame_rate(times), T_cam0_camera, reference)
    engine = load_engine(checkpoint_or_engine, device, precision, backend)
    out = Path(out_dir)
    depth_dir, png_dir = out / "depth", out / "depth_png"
    if depth:
        depth_dir.mkdir(exist_ok=True)
        png_dir.mkdir(exist_ok=True)
    write_size = source.size if depth_size == "input" else None

    from undeepvo.utils.progress import Progress

    start = time.perf_counter()
    network_seconds = 0.0
    relative: list[np.ndarray] = []
    previous = None
    writes = []
    label = "infer" if video is None else "infer + video"
    with ThreadPoolExecutor(max_workers=2) as writer, Progress(count, label, unit="frame", enabled=progress) as bar, \
            video_out or nullcontext():
        for stems, images, frames in _prefetched(_chunks(source, count, batch, engine.size)):
            tick = time.perf_counter()
            rel, maps = infer_frames(engine, frames, previous, setup.camera, depth or video is not None, write_size)
            network_seconds += time.perf_counter() - tick
            relative.append(rel)
            previous = frames[-1:]
            if video_out is not None:
                video_out.add(images, maps, rel)
            if depth:
                writes += [writer.submit(_write_depth_frame, depth_dir, png_dir, s, d) for s, d in zip(stems, maps)]
                # Bound the queue (memory) and surface write errors early.
                while len(writes) > 4 * batch:
                    writes.pop(0).result()
            bar.update(len(stems))
        for w in writes:
            w.result()
    poses_camera = chain_poses(np.concatenate(relative))
    if len(poses_camera) != count:
        raise DataError(f"{source.path}: read {len(poses_camera)} frames, expected {count}")
    elapsed = time.perf_counter() - start

    if T_cam0_camera is not None:
        poses, pose_frame = camera_to_cam0(poses_camera, T_cam0_camera), "cam0"
    else:
        poses, pose_frame = poses_camera, "camera"
    paths = {"poses": out / "poses.txt", "poses_tum": out / "poses_tum.txt", "metadata": out / METADATA_NAME}
    write_poses(paths["poses"], poses)
    write_tum(paths["poses_tum"], times, poses)
    if plot:
        from undeepvo.inference.plots import plot_top_view

        paths["trajectory_plot"] = plot_top_view(
            poses, out / "trajectory.png", title=f"undeepvo infer: {source.path.name} ({count} frames)",
            reference=reference, reference_label="ground truth" if reference_from else "",
        )
    if depth:
        paths["depth"], paths["depth_png"] = depth_dir, png_dir
    if video_out is not None:
        paths["video"] = video_out.path

    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    summary = {
        "status": "complete",
        "undeepvo_version": __version__,
        "source": str(source.path),
        "source_kind": source.kind,
        "checkpoint": str(checkpoint_or_engine) if not isinstance(checkpoint_or_engine, Engine) else None,
        "checkpoint_step": getattr(engine, "checkpoint_step", None),
        "frames": count,
        "first_frame": source.stems[0],
        "last_frame": source.stems[count - 1],
        "image_size": list(source.size),
        "network_size": list(engine.size),
        "intrinsics": setup.camera.to_dict(),
        "intrinsics_from": setup.intrinsics_from,
        "calib": str(setup.calib_path) if setup.calib_path is not None else None,
        "grayscale": source.grayscale,
        "notes": source.notes + gt_notes,
        "train_camera": engine.train_camera.to_dict(),
        "focal_scale": engine.focal_scale(setup.camera),
        "camera_index": camera_index if setup.calib_path is not None else None,
        "pose_frame": pose_frame,
        "T_cam0_camera": setup.T_cam0_camera.tolist() if setup.T_cam0_camera is not None else None,
        "timestamps_from": times_from,
        "ground_truth": reference_from,
        "path_length_m": float(steps.sum()),
        "depth_size": (list(source.size) if depth_size == "input" else list(engine.size)) if depth else None,
        "device": str(engine.device),
        "precision": engine.precision,
        "backend": backend_name(engine),
        "pose_refinement": backend_name(engine) != "none",
        "batch": batch,
        "seconds": elapsed,
        "frames_per_s": count / elapsed if elapsed > 0 else None,
        "network_seconds": network_seconds,
        "network_frames_per_s": count / network_seconds if network_seconds > 0 else None,
        "video": video_out.info() if video_out is not None else None,
        "paths": {k: str(v) for k, v in paths.items()},
    }
    return summary
