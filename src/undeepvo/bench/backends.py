"""What users run: the whole inference path of each pose back end, one frame at a time.

``undeepvo infer`` and :class:`~undeepvo.inference.odometry.Odometry` give each new frame to the
networks (pose of the pair it closes, depth of the frame) and then to the pose back end
(:mod:`undeepvo.inference.backends`). This module times exactly that, :func:`infer_frames` with
batch 1 and causal streaming, over a rendered synthetic drive: the refinement's work depends on
the images (how fast it converges, how many pixels have texture), so random frames would time
something users never run. The first frames are warm-up (allocator, oneDNN primitives, the
window filling), and the rate is that of the frames after them: the steady state.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from undeepvo.geometry.camera import Camera
from undeepvo.inference.backends import BACKENDS, DEFAULT_BACKEND, with_backend
from undeepvo.inference.engine import Engine
from undeepvo.inference.odometry import infer_frames
from undeepvo.synth.render import render_views
from undeepvo.synth.world import build_world

# Where the drive starts on the route of world 0, sequence 00: moving, with parked cars and a bend.
DRIVE_START = 100


def synthetic_drive_camera(size) -> Camera:
    """The camera of :func:`synthetic_drive` at ``size = (w, h)``: KITTI's field of view, centred."""
    w, h = size
    return Camera(0.58 * w, 0.58 * w, (w - 1) / 2, (h - 1) / 2, w, h)


def synthetic_drive(size, frames: int) -> tuple[torch.Tensor, Camera]:
    """``frames`` consecutive views ``(frames, 3, h, w)`` in [0, 1] of a synthetic drive at
    ``size = (w, h)``, and their camera (:func:`synthetic_drive_camera`)."""
    camera = synthetic_drive_camera(size)
    world, route = build_world(seed=0, sequence="00", frames=DRIVE_START + frames)
    poses = route.T_world_cam0[DRIVE_START : DRIVE_START + frames]
    rgb, _ = render_views(world, poses, camera)
    return rgb.permute(0, 3, 1, 2).contiguous(), camera


def stream_rate(engine: Engine, frames: torch.Tensor, camera: Camera, warmup: int) -> dict:
    """Frames per second of ``engine`` over ``frames`` ``(N, 3, h, w)`` fed one at a time
    (pose of the pair it closes, then its depth), timed after the first ``warmup`` frames."""
    if len(frames) <= warmup + 1:
        raise ValueError(f"need more than warmup + 1 = {warmup + 1} frames, got {len(frames)}")
    seconds = []
    previous = None
    for i in range(len(frames)):
        start = time.perf_counter()
        infer_frames(engine, frames[i : i + 1], previous, camera, with_depth=True)
        seconds.append(time.perf_counter() - start)
        previous = frames[i : i + 1]
    steady = np.asarray(seconds[warmup:])
    return {"hz": float(len(steady) / steady.sum()), "ms_per_frame": float(1e3 * steady.mean()),
            "ms_median": float(1e3 * np.median(steady)), "ms_max": float(1e3 * steady.max()), "frames": int(len(steady))}


def bench_backends(engine: Engine, size, frames: int = 40, warmup: int = 8, log=lambda message: None) -> dict:
    """:func:`stream_rate` of every back end of :data:`BACKENDS` on ``engine`` (its networks and
    precision), over a synthetic drive at ``size = (w, h)``.

    Returns ``{"backends": {name: rates}, "refined_hz": the default back end's rate,
    "default_backend": its name, "frames": ..., "warmup": ...}``.
    """
    drive, camera = synthetic_drive(size, frames)
    rates = {}
    for name in BACKENDS:
        # A fresh back end each time, so no state (a window, a cached depth) carries over.
        rates[name] = stream_rate(with_backend(engine, name), drive, camera, warmup)
        log(f"backend {name}: {rates[name]['hz']:.1f} frames/s ({rates[name]['ms_per_frame']:.1f} ms a frame, "
            f"networks included, batch 1, streaming)")
    return {"backends": rates, "refined_hz": rates[DEFAULT_BACKEND]["hz"], "default_backend": DEFAULT_BACKEND,
            "frames": frames, "warmup": warmup}
