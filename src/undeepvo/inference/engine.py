"""Run the trained networks on images: the core shared by validation, ``infer``, ``bench`` and the demo.

Focal-length normalisation: the networks learn metric depth for the focal length they were
trained with (``train_camera``, at the network resolution). For a camera whose focal length at
the network resolution is ``f``, an object that the network sees at depth ``Z_net`` is really at
``Z_net * f / f_train``; the same factor applies to translations. The engine applies it, which
is why inference always needs intrinsics.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from undeepvo.errors import UndeepvoError
from undeepvo.geometry.camera import Camera
from undeepvo.geometry.pose import pose_vec_to_matrix
from undeepvo.models.checkpoint import networks_from_checkpoint
from undeepvo.utils.precision import autocast_context, check_precision


def images_to_tensor(images, size) -> torch.Tensor:
    """uint8 images ``(N, H, W, 3)`` (or a list of ``(H, W, 3)`` / ``(H, W)``) -> ``(N, 3, h, w)`` float in
    [0, 1] at the network ``size = (w, h)``, resized with antialiased bilinear filtering."""
    arrays = [np.asarray(im) for im in images]
    shapes = {a.shape[:2] for a in arrays}
    if len(shapes) != 1:
        raise UndeepvoError(f"images of different sizes in one batch: {sorted(shapes)}")
    batch = np.stack([a if a.ndim == 3 else np.repeat(a[..., None], 3, -1) for a in arrays])
    x = torch.from_numpy(batch).permute(0, 3, 1, 2).float().div_(255.0)
    w, h = size
    if x.shape[-2:] != (h, w):
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
    return x


class Engine:
    """What inference needs of a pair of networks: depth and relative pose of frames at the network
    size ``size = (w, h)``, metric for the training camera ``train_camera``.

    Subclasses: :class:`InferenceEngine` (PyTorch, from a checkpoint) and
    :class:`undeepvo.inference.fast.FastEngine` (the int8 fast path of an export folder).
    ``workers``: how many frames :meth:`map_ordered` computes at once.
    """

    size: tuple[int, int]
    train_camera: Camera
    device: torch.device
    precision: str
    workers: int = 1
    checkpoint_step: int | None = None

    def focal_scale(self, camera: Camera) -> float:
        """Factor from network-space metres to real metres for ``camera`` (see module docstring)."""
        net_camera = camera.resized(*self.size)
        return net_camera.fx / self.train_camera.fx

    def depth(self, frames: torch.Tensor, camera: Camera | None = None) -> torch.Tensor:
        """Metric depth ``(N, 1, h, w)`` float32 for frames ``(N, 3, h, w)`` in [0, 1]."""
        raise NotImplementedError

    def pose_vectors(self, frames_k: torch.Tensor, frames_k1: torch.Tensor, camera: Camera | None = None) -> torch.Tensor:
        """Pose vectors ``(N, 6)`` of ``T_k_k1`` for frame pairs ``(N, 3, h, w)`` each."""
        raise NotImplementedError

    def relative_poses(self, frames_k: torch.Tensor, frames_k1: torch.Tensor, camera: Camera | None = None) -> np.ndarray:
        """``T_k_k1`` as ``(N, 4, 4)`` float64."""
        return pose_vec_to_matrix(self.pose_vectors(frames_k, frames_k1, camera).double().cpu()).numpy()

    def sequence_depths(self, frames: torch.Tensor, camera: Camera | None = None, batch: int = 8) -> np.ndarray:
        """Depth ``(N, h, w)`` float32 of frames ``(N, 3, h, w)``, ``batch`` frames per call."""
        return np.concatenate([self.depth(frames[s : s + batch], camera).cpu().numpy()[:, 0] for s in range(0, len(frames), batch)])

    def sequence_pose_vectors(self, frames: torch.Tensor, camera: Camera | None = None, batch: int = 8) -> np.ndarray:
        """Pose vectors ``(N - 1, 6)`` of every consecutive pair of frames ``(N, 3, h, w)``."""
        n = len(frames)
        return np.concatenate([
            self.pose_vectors(frames[s : min(s + batch, n - 1)], frames[s + 1 : min(s + batch, n - 1) + 1], camera).cpu().numpy()
            for s in range(0, n - 1, batch)
        ])

    def sequence_relative_poses(self, frames: torch.Tensor, camera: Camera | None = None, batch: int = 8) -> np.ndarray:
        """``T_k_k1`` ``(N - 1, 4, 4)`` float64 of every consecutive pair of frames ``(N, 3, h, w)``."""
        vectors = torch.from_numpy(self.sequence_pose_vectors(frames, camera, batch)).double()
        return pose_vec_to_matrix(vectors).numpy()

    def map_ordered(self, fn, items):
        """Yield ``fn(item)`` for each of ``items`` in order; here one at a time (the fast path
        overlaps up to ``workers`` of them)."""
        return map(fn, items)


class BackendEngine(Engine):
    """A pose back end on top of a ``base`` engine (see :mod:`undeepvo.inference.backends`): its
    networks, size, camera, device and precision are the base's, and so is its depth.

    The depth of the frames of the last :meth:`pose_vectors` call is kept (``_last_depth``, set
    by subclasses): inference asks for the depth of the same frames right after
    (:func:`~undeepvo.inference.odometry.infer_frames`), which then needs no second network pass.
    """

    def __init__(self, base: Engine):
        self.base = base
        self.size = base.size
        self.train_camera = base.train_camera
        self.device = base.device
        self.precision = base.precision
        self.workers = base.workers
        self.checkpoint_step = base.checkpoint_step
        if hasattr(base, "config"):
            self.config = base.config
        self._last_depth: tuple[torch.Tensor, Camera | None, torch.Tensor] | None = None

    def depth(self, frames, camera: Camera | None = None):
        if self._last_depth is not None:
            seen, seen_camera, depth = self._last_depth
            n = len(frames)
            if seen_camera == camera and n <= len(seen) and torch.equal(seen[-n:], frames):
                return depth[-n:]
        return self.base.depth(frames, camera)

    def map_ordered(self, fn, items):
        return self.base.map_ordered(fn, items)


class InferenceEngine(Engine):
    """Depth and relative pose from images at the network resolution, with the PyTorch networks.

    Args:
        depth_net, pose_net: the trained networks (put in eval mode).
        train_camera: intrinsics the networks were trained with, at the network resolution.
        device: where to run. precision: "fp32", "bf16" or "fp16" (autocast; fp16 needs a CUDA device). channels_last: memory format.
    """

    def __init__(self, depth_net, pose_net, train_camera: Camera, device="cpu", precision: str = "fp32", channels_last: bool = False):
        self.device = torch.device(device)
        check_precision(precision, self.device.type)
        self.precision = precision
        self.channels_last = channels_last
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        self.depth_net = depth_net.to(self.device, memory_format=fmt).eval()
        self.pose_net = pose_net.to(self.device, memory_format=fmt).eval()
        self.train_camera = train_camera
        self.size = tuple(depth_net.size)

    @classmethod
    def from_checkpoint(cls, path, device="cpu", precision: str = "fp32", channels_last: bool = False) -> "InferenceEngine":
        depth_net, pose_net, config, train_camera, payload = networks_from_checkpoint(path)
        engine = cls(depth_net, pose_net, train_camera, device, precision, channels_last)
        engine.config = config
        engine.checkpoint_step = int(payload.get("step", 0))
        return engine

    def _context(self):
        return autocast_context(self.precision, self.device.type)

    def _to_device(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.device, non_blocking=True)
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    @torch.inference_mode()
    def depth(self, frames: torch.Tensor, camera: Camera | None = None) -> torch.Tensor:
        """Metric depth ``(N, 1, h, w)`` float32 for frames ``(N, 3, h, w)`` in [0, 1]."""
        with self._context():
            d = self.depth_net(self._to_device(frames))[0].float()
        return d * (self.focal_scale(camera) if camera is not None else 1.0)

    @torch.inference_mode()
    def pose_vectors(self, frames_k: torch.Tensor, frames_k1: torch.Tensor, camera: Camera | None = None) -> torch.Tensor:
        """Pose vectors ``(N, 6)`` of ``T_k_k1`` for frame pairs ``(N, 3, h, w)`` each."""
        with self._context():
            p = self.pose_net(self._to_device(frames_k), self._to_device(frames_k1)).float()
        if camera is not None:
            p = torch.cat([p[:, :3] * self.focal_scale(camera), p[:, 3:]], 1)
        return p


def chain_poses(relative: np.ndarray) -> np.ndarray:
    """Trajectory ``T_w_k`` ``(N+1, 4, 4)`` from relative poses ``T_k_k1`` ``(N, 4, 4)``; ``T_w_0 = I``."""
    out = np.tile(np.eye(4), (len(relative) + 1, 1, 1))
    for i, T in enumerate(relative):
        out[i + 1] = out[i] @ T
    return out
