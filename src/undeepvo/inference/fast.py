"""The fast paths as an inference engine, and their agreement with the fp32 PyTorch model.

:class:`FastEngine` runs the networks of an export folder, either the int8 networks of
``undeepvo export --fast`` (:class:`~undeepvo.inference.onnx_runtime.FastModels`, ONNX Runtime)
or the compiled ones of ``undeepvo export --format aoti``
(:class:`~undeepvo.inference.compiled.AotiModels`, AOTInductor), behind the interface of
:class:`~undeepvo.inference.engine.Engine`, so :class:`~undeepvo.inference.odometry.Odometry`,
:func:`~undeepvo.inference.odometry.run_sequence` and ``undeepvo infer`` take an export folder
wherever they take a checkpoint.

:func:`agreement` compares it with the fp32 PyTorch engine on frames without ground truth;
:func:`undeepvo.evaluation.fast_path.accuracy_table` scores both on a held-out sequence.
"""

from __future__ import annotations

import numpy as np
import torch

from undeepvo.errors import CheckpointError
from undeepvo.geometry.camera import Camera
from undeepvo.inference.engine import Engine, InferenceEngine
from undeepvo.inference.onnx_runtime import FastModels, read_manifest

class FastEngine(Engine):
    """Depth and relative pose with the fast networks of an export folder.

    Args:
        models: the loaded fast path (:class:`FastModels` or :class:`~undeepvo.inference.compiled.AotiModels`).
        train_camera: intrinsics at training time, at the network size.

    Shapes as :class:`~undeepvo.inference.engine.Engine`: ``depth`` ``(N, 3, h, w) -> (N, 1, h, w)``
    metres, ``pose_vectors`` two ``(N, 3, h, w)`` -> ``(N, 6)``; float32 CPU tensors.
    """

    def __init__(self, models: FastModels, train_camera: Camera, source: dict | None = None):
        self.models = models
        self.size = models.size
        self.train_camera = train_camera
        self.device = torch.device("cpu")
        self.precision = models.precision
        self.workers = models.workers
        self.source = source or {}
        self.checkpoint_step = self.source.get("step")

    @classmethod
    def from_dir(cls, export_dir, workers: int | None = None) -> "FastEngine":
        """The compiled networks of an ``aoti`` export, else the int8 fast path of an ``--fast`` one."""
        manifest = read_manifest(export_dir)
        cam = manifest.get("train_camera")
        if not cam:
            raise CheckpointError(f"{export_dir}: the export manifest has no 'train_camera' (intrinsics at training time)")
        camera = Camera.from_dict(cam)
        if manifest.get("backend") == "aoti":
            from undeepvo.inference.compiled import AotiModels

            return cls(AotiModels.from_dir(export_dir), camera, manifest.get("source"))
        return cls(FastModels.from_dir(export_dir, workers), camera, manifest.get("source"))

    @staticmethod
    def _array(frames: torch.Tensor) -> np.ndarray:
        return frames.detach().to("cpu", torch.float32).contiguous().numpy()

    def depth(self, frames: torch.Tensor, camera: Camera | None = None) -> torch.Tensor:
        d = self.models.depth(self._array(frames))
        if camera is not None:
            d *= np.float32(self.focal_scale(camera))  # in NumPy: no torch thread team from a worker thread
        return torch.from_numpy(d)

    def pose_vectors(self, frames_k: torch.Tensor, frames_k1: torch.Tensor, camera: Camera | None = None) -> torch.Tensor:
        p = self.models.pose(self._array(frames_k), self._array(frames_k1))
        if camera is not None:
            p[:, :3] *= np.float32(self.focal_scale(camera))
        return torch.from_numpy(p)

    def map_ordered(self, fn, items):
        return self.models.map_ordered(fn, items)

    def close(self) -> None:
        self.models.close()


# -- accuracy --------------------------------------------------------------------------------------


def pose_difference(reference: np.ndarray, other: np.ndarray) -> dict:
    """How far pose vectors ``other`` are from ``reference`` (both ``(N, 6)``): the RMS of the
    difference of the translations (and of the rotation vectors) relative to the RMS of the
    reference's, plus the absolute RMS in metres and degrees."""
    reference, other = np.asarray(reference, np.float64), np.asarray(other, np.float64)
    if reference.shape != other.shape or reference.ndim != 2 or reference.shape[1] != 6 or len(reference) == 0:
        raise ValueError(f"pose vectors must be two equal (N, 6) arrays, got {reference.shape} and {other.shape}")

    def rms(x):
        return float(np.sqrt(np.mean(np.sum(x**2, axis=1))))

    t_diff, r_diff = rms(other[:, :3] - reference[:, :3]), rms(other[:, 3:] - reference[:, 3:])
    t_ref, r_ref = rms(reference[:, :3]), rms(reference[:, 3:])
    return {
        "translation_rel_rms": t_diff / t_ref if t_ref > 0 else float("nan"),
        "rotation_rel_rms": r_diff / r_ref if r_ref > 0 else float("nan"),
        "translation_rms_m": t_diff,
        "rotation_rms_deg": float(np.degrees(r_diff)),
        "pairs": int(len(reference)),
    }


def agreement(reference: Engine, fast: Engine, frames_k: torch.Tensor, frames_k1: torch.Tensor) -> dict:
    """Fast path against the reference on pairs ``(N, 3, h, w)`` (no ground truth needed): the mean
    relative depth difference ``|d_fast / d_ref - 1|`` of ``frames_k`` and :func:`pose_difference`."""
    d_ref, d_fast = reference.depth(frames_k).numpy(), fast.depth(frames_k).numpy()
    p_ref, p_fast = reference.pose_vectors(frames_k, frames_k1).numpy(), fast.pose_vectors(frames_k, frames_k1).numpy()
    return {"depth_mean_rel_diff": float(np.mean(np.abs(d_fast / d_ref - 1.0))), **pose_difference(p_ref, p_fast)}


def load_reference(checkpoint) -> InferenceEngine:
    """The fp32 PyTorch engine of ``checkpoint`` on the CPU: what the fast path is measured against."""
    return InferenceEngine.from_checkpoint(checkpoint, device="cpu", precision="fp32")
