"""Write synthetic sequences in exactly the KITTI odometry layout, with exact ground truth.

For each sequence ``NN`` under ``out_dir``::

    sequences/NN/image_2/000000.png ...   left colour camera (cam2), RGB uint8
    sequences/NN/image_3/000000.png ...   right colour camera (cam3)
    sequences/NN/depth_2/000000.png ...   exact z-depth of cam2's pixel centres, KITTI 16-bit PNG
                                          (metres x 256; 0 for sky and beyond 80 m)
    sequences/NN/dynamic_2/000000.png ... uint8 mask of cam2: 255 where the pixel shows a moving
                                          vehicle, 0 elsewhere (all 0 in sequences without traffic).
                                          Photometric checks with exact depth and poses hold only
                                          where it is 0: moving things break the static-scene warp.
    sequences/NN/calib.txt                P0..P3 (rectified, KITTI-like) and Tr
    sequences/NN/times.txt                0.1 s steps
    poses/NN.txt                          T_w_cam0 per frame, frame-0 coordinates

and, written last, ``synth.json``: the manifest (seed, size, sequences, frame counts,
``train_sequences`` / ``test_sequences`` split, version, and per sequence in ``sequence_info``:
its frames per driving profile, its length, and how many moving vehicles it has). A dataset
without a manifest is incomplete (:func:`read_manifest` says so). Frame ``k`` shows the world at
time ``k / 10`` s (``times.txt``), which is where the moving vehicles are.

Camera rig (as in KITTI, cam0 is the reference): ``P_i = K [I | -c_i]`` with centres
``c_0 = 0``, ``c_1 = (0.54, 0, 0)``, ``c_2 = (0.06, 0, 0)``, ``c_3 = (0.60, 0, 0)`` metres, so the
colour pair (2, 3) has a 0.54 m baseline. Intrinsics: ``fx = fy = 0.58 W``, principal point at the
image centre.
"""

from __future__ import annotations

import json
import os
import re
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from undeepvo import __version__
from undeepvo.data.kitti import (
    DEPTH_MAX_M,
    DEPTH_SCALE,
    write_calib,
    write_depth_png,
    write_image,
    write_poses,
    write_times,
)
from undeepvo.errors import ConfigError, DataError
from undeepvo.geometry.camera import Camera
from undeepvo.synth import DEFAULT_FRAMES, DEFAULT_SIZE, DEFAULT_TEST_SEQUENCES, DEFAULT_TRAIN_SEQUENCES
from undeepvo.synth.render import render_views_with_mask, stereo_poses, to_uint8
from undeepvo.synth.route import PROFILES
from undeepvo.synth.world import FRAME_RATE_HZ, build_world, exposure_schedule
from undeepvo.utils.paths import check_dataset_output, partial_manifest_name
from undeepvo.utils.progress import Progress

SYNTH_FORMAT = "undeepvo-synth"
SYNTH_VERSION = 2  # 2: KITTI-like motion (curved roads, stops, hills), moving traffic, dynamic_2 masks
DYNAMIC_FOLDER = "dynamic_2"
DYNAMIC_VALUE = 255  # mask value of pixels showing a moving vehicle
MANIFEST_NAME = "synth.json"
FOCAL_PER_WIDTH = 0.58  # fx / W, as KITTI's 718.9 px at 1241 px
BASELINE_M = 0.54
LEFT_COLOUR_OFFSET_M = 0.06  # cam2's centre on cam0's x axis
# Centres of cam0..cam3 on cam0's x axis (metres): greyscale pair (0, 1), colour pair (2, 3).
CAMERA_CENTRES_X = (0.0, BASELINE_M, LEFT_COLOUR_OFFSET_M, LEFT_COLOUR_OFFSET_M + BASELINE_M)
# KITTI's axis swap from the velodyne frame (x forward, y left, z up) to cam0, with its offset.
TR_VELO_TO_CAM0 = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
_FRAME_FILE = re.compile(r"^\d{6}\.png$")


def synth_camera(width: int, height: int) -> Camera:
    """The rectified camera of every synthetic sequence at ``width x height``."""
    f = FOCAL_PER_WIDTH * width
    return Camera(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=int(width), height=int(height))


def projection_matrices(camera: Camera) -> dict:
    """``{"P0".."P3": (3, 4)}`` rectified projections ``K [I | -c_i]`` of the four KITTI cameras."""
    K = camera.K
    return {f"P{i}": K @ np.hstack([np.eye(3), -np.array([[x], [0.0], [0.0]])]) for i, x in enumerate(CAMERA_CENTRES_X)}


def read_manifest(root) -> dict:
    """The manifest of a synthetic dataset; raises :class:`DataError` if missing (incomplete)."""
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        raise DataError(f"{path}: no manifest; the synthetic dataset is missing or was not finished")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: unreadable manifest ({exc})") from None
    if manifest.get("format") != SYNTH_FORMAT:
        raise DataError(f"{path}: not an undeepvo synthetic dataset manifest")
    return manifest


def _check_arguments(sequences, frames, size, seed, exposure_jitter, workers):
    if not sequences:
        raise ConfigError("no sequences to synthesize")
    for name in sequences:
        if not isinstance(name, str) or not _NAME.match(name):
            raise ConfigError(f"bad sequence name {name!r}: use 1-32 letters, digits, '_' or '-'")
    if len(set(sequences)) != len(sequences):
        raise ConfigError(f"sequence names repeat: {list(sequences)}")
    if not isinstance(frames, (int, np.integer)) or frames < 2:
        raise ConfigError(f"frames must be an integer >= 2 (a sequence needs a frame pair), got {frames!r}")
    if len(size) != 2 or not all(isinstance(v, (int, np.integer)) for v in size):
        raise ConfigError(f"size must be (width, height) integers, got {size!r}")
    if size[0] < 16 or size[1] < 16 or size[0] > 4096 or size[1] > 4096:
        raise ConfigError(f"size must be between 16 and 4096 pixels per side, got {size[0]}x{size[1]}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    if not (0.0 <= float(exposure_jitter) <= 1.0):
        raise ConfigError(f"exposure jitter must be in [0, 1], got {exposure_jitter}")
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")


@contextmanager
def _torch_threads(n: int):
    """Run with ``n`` intra-op threads, restoring the previous setting afterwards."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _clear_frames(folder: Path) -> None:
    """Remove frames of an earlier run so that a shorter rerun leaves no stale images."""
    folder.mkdir(parents=True, exist_ok=True)
    for f in folder.iterdir():
        if _FRAME_FILE.match(f.name):
            f.unlink()


def _write_sequence(out_dir, sequence: str, frames: int, size=DEFAULT_SIZE, seed: int = 0,
                   exposure_jitter: float = 0.0, workers: int = 1, on_frame=None) -> dict:
    """Render and write one sequence (see the module docstring for the layout); arguments checked.

    Args:
        out_dir: dataset root. sequence: its name, e.g. ``"00"``. frames: number of frames.
        size: ``(width, height)``. seed: world seed. exposure_jitter: see
            :func:`~undeepvo.synth.world.exposure_schedule`. workers: render threads.
        on_frame: optional callable ``(done, total)`` called as frames finish.

    Returns:
        ``{"frames": n, "seconds": s, "info": {...}}``, ``info`` as in the manifest's
        ``sequence_info``.
    """
    root = Path(out_dir)
    seq_dir = root / "sequences" / sequence
    camera = synth_camera(*size)
    start = time.perf_counter()
    world, route = build_world(seed, sequence, frames)
    write_calib(seq_dir / "calib.txt", projection_matrices(camera), TR_VELO_TO_CAM0)
    write_times(seq_dir / "times.txt", np.arange(frames) / FRAME_RATE_HZ)
    write_poses(root / "poses" / f"{sequence}.txt", route.kitti_poses())
    folders = [seq_dir / "image_2", seq_dir / "image_3", seq_dir / "depth_2", seq_dir / DYNAMIC_FOLDER]
    for folder in folders:
        _clear_frames(folder)
    gains = exposure_schedule(seed, sequence, frames, exposure_jitter)

    def render_and_write(k: int) -> None:
        T = stereo_poses(route.T_world_cam0[k], LEFT_COLOUR_OFFSET_M, BASELINE_M)
        rgb, depth, moving = render_views_with_mask(world, T, camera, exposure=float(gains[k]),
                                                    time=k / FRAME_RATE_HZ)
        images = to_uint8(rgb)
        name = f"{k:06d}.png"
        # Level 1 PNG compression: ~6x faster to write than the default, ~20% larger files.
        write_image(folders[0] / name, images[0], compress_level=1)
        write_image(folders[1] / name, images[1], compress_level=1)
        write_depth_png(folders[2] / name, depth[0].numpy(), compress_level=1)
        write_image(folders[3] / name, moving[0].numpy().astype(np.uint8) * DYNAMIC_VALUE, compress_level=1)

    done = 0
    if workers > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for _ in pool.map(render_and_write, range(frames)):
                done += 1
                if on_frame:
                    on_frame(done, frames)
    else:
        for k in range(frames):
            render_and_write(k)
            done += 1
            if on_frame:
                on_frame(done, frames)
    steps = np.linalg.norm(np.diff(route.T_world_cam0[:, :3, 3], axis=0), axis=1)
    info = {
        "profile_frames": {p: int((route.profile == i).sum()) for i, p in enumerate(PROFILES)},
        "distance_m": round(float(steps.sum()), 1),
        "moving_vehicles": len(world.traffic),
    }
    return {"frames": frames, "seconds": time.perf_counter() - start, "info": info}


def _settings(seed: int, size, exposure_jitter: float) -> dict:
    """The manifest fields that must agree for sequences to share one dataset root."""
    return {"version": SYNTH_VERSION, "seed": int(seed), "width": int(size[0]), "height": int(size[1]),
            "exposure_jitter": float(exposure_jitter)}


def _kept_sequences(root: Path, settings: dict, rewriting) -> tuple[dict, set, dict]:
    """Sequences of an earlier run into ``root`` that this run keeps:
    ``({name: frames}, test names, {name: sequence info})``.

    Raises:
        ConfigError: they were made with other settings (one root holds one world seed and size).
    """
    if not (root / MANIFEST_NAME).is_file():
        return {}, set(), {}
    try:
        old = read_manifest(root)
    except DataError:
        return {}, set(), {}  # unreadable: the earlier run's sequences are simply not listed any more
    kept = {name: n for name, n in old.get("frames", {}).items() if name not in rewriting}
    differs = {key: (old.get(key), value) for key, value in settings.items() if old.get(key) != value}
    if kept and differs:
        what = ", ".join(f"{key} {a} (now {b})" for key, (a, b) in differs.items())
        raise ConfigError(
            f"{root} already holds synthetic sequences {' '.join(sorted(kept))} made with {what}; "
            "write to another folder, or use the same settings"
        )
    info = {name: value for name, value in old.get("sequence_info", {}).items() if name in kept}
    return kept, set(old.get("test_sequences", [])) & set(kept), info


def synthesize(out_dir, sequences=None, frames: int = DEFAULT_FRAMES, size=DEFAULT_SIZE, seed: int = 0,
               exposure_jitter: float = 0.0, progress: bool = True, workers: int | None = None,
               test_sequences=None, force: bool = False) -> dict:
    """Write a synthetic stereo dataset in the KITTI odometry layout.

    The output is a pure function of the arguments (byte-identical files for the same seed);
    each sequence has its own world and route, drawn from ``(seed, sequence name)``. Several
    calls may fill one root (e.g. training sequences, then longer test sequences): the manifest
    lists every sequence written with the same seed, size and exposure jitter.

    Args:
        out_dir: dataset root (created if needed). Existing frames of the written sequences are
            replaced; other sequences are left alone.
        sequences: names; default :data:`DEFAULT_TRAIN_SEQUENCES` + :data:`DEFAULT_TEST_SEQUENCES`.
        frames: frames per sequence (>= 2), at 10 Hz.
        size: ``(width, height)`` of the images.
        seed: non-negative integer.
        exposure_jitter: amplitude of a smooth per-frame exposure change; 0 (default) keeps
            brightness constancy exact.
        progress: print one status line per sequence to stderr.
        workers: render threads (default: up to 2, one per CPU core). Each uses one torch thread:
            on a shared machine, busy-waiting intra-op threads are far slower than this.
        test_sequences: which names form the held-out split in the manifest; default
            :data:`DEFAULT_TEST_SEQUENCES`.
        force: write into ``out_dir`` even when it is a non-empty folder that is not a synthetic
            dataset, or holds sequences its manifest does not list (refused otherwise, see
            :func:`undeepvo.utils.paths.check_dataset_output`).

    Returns:
        Summary: ``out``, ``manifest``, ``sequences`` and ``frames`` (written by this call),
        ``size``, ``seed``, ``seconds`` and ``frames_per_second`` (stereo frames including depth,
        world building and writing).

    Raises:
        ConfigError: bad arguments, or ``out_dir`` holds sequences made with other settings.
        OutputPathError: ``out_dir`` is not ours to write (without ``force``), a file or read-only.
    """
    sequences = list(DEFAULT_TRAIN_SEQUENCES + DEFAULT_TEST_SEQUENCES) if sequences is None else list(sequences)
    test_sequences = set(DEFAULT_TEST_SEQUENCES if test_sequences is None else test_sequences)
    size = tuple(size)
    _check_arguments(sequences, frames, size, seed, exposure_jitter, workers)
    workers = workers or max(1, min(2, os.cpu_count() or 1))
    root = Path(out_dir)
    check_dataset_output(root, "--out", manifest=MANIFEST_NAME, format=SYNTH_FORMAT, force=force,
                         parts={n: [f"sequences/{n}", f"poses/{n}.txt"] for n in sequences}, what="synthetic dataset")
    root.mkdir(parents=True, exist_ok=True)
    settings = _settings(seed, size, exposure_jitter)
    kept_frames, kept_test, kept_info = _kept_sequences(root, settings, sequences)
    manifest_path = root / MANIFEST_NAME
    # Until we finish the dataset is visibly incomplete; the partial marker lets a rerun recognise it.
    partial_path = root / partial_manifest_name(MANIFEST_NAME)
    partial_path.write_text(json.dumps({"format": SYNTH_FORMAT, **settings, "status": "incomplete",
                                        "sequences": sorted(set(kept_frames) | set(sequences))}) + "\n")
    manifest_path.unlink(missing_ok=True)
    start = time.perf_counter()
    info = dict(kept_info)
    with _torch_threads(1):
        for name in sequences:
            with Progress(frames, f"sequence {name}", unit="frame", enabled=progress) as bar:
                written = _write_sequence(root, name, frames, size, seed, exposure_jitter, workers,
                                          lambda done, total: bar.update(done - bar.n))
            info[name] = written["info"]
    seconds = time.perf_counter() - start

    all_frames = {**kept_frames, **{name: int(frames) for name in sequences}}
    names = sorted(all_frames)
    test = kept_test | (set(sequences) & test_sequences)
    camera = synth_camera(*size)
    manifest = {
        "format": SYNTH_FORMAT,
        **settings,
        "undeepvo_version": __version__,
        "sequences": names,
        "frames": {name: all_frames[name] for name in names},
        "train_sequences": [name for name in names if name not in test],
        "test_sequences": [name for name in names if name in test],
        "frame_rate_hz": FRAME_RATE_HZ,
        "camera": {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy},
        "baseline_m": BASELINE_M,
        "depth_png": {"camera": 2, "scale": DEPTH_SCALE, "max_m": DEPTH_MAX_M},
        "dynamic_png": {"camera": 2, "folder": DYNAMIC_FOLDER, "moving": DYNAMIC_VALUE, "static": 0},
        "sequence_info": {name: info[name] for name in names if name in info},
    }
    tmp = manifest_path.with_name(MANIFEST_NAME + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, manifest_path)
    partial_path.unlink(missing_ok=True)
    total = frames * len(sequences)
    return {
        "out": str(root),
        "manifest": str(manifest_path),
        "sequences": sequences,
        "frames": {name: int(frames) for name in sequences},
        "size": [int(size[0]), int(size[1])],
        "seed": int(seed),
        "seconds": seconds,
        "frames_per_second": total / max(seconds, 1e-9),
    }
