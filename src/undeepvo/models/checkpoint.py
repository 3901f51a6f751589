"""Checkpoints: atomic writes, and loading that can never execute code.

A checkpoint is a plain dict of tensors and Python primitives, saved with ``torch.save`` and
read back with ``torch.load(weights_only=True)``: PyTorch's restricted unpickler, which refuses
any object that is not a tensor, a container or a primitive, so a malicious file cannot run code.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from undeepvo import __version__
from undeepvo.errors import CheckpointError

FORMAT = "undeepvo-checkpoint"
FORMAT_VERSION = 1


def save_checkpoint(path, payload: dict) -> Path:
    """Write ``payload`` to ``path`` atomically: a temp file in the same folder, fsync, rename.

    A reader (or a crash) therefore sees either the old complete file or the new complete file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__, **payload}
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path, map_location="cpu") -> dict:
    """Load and check a checkpoint written by :func:`save_checkpoint`.

    Raises:
        CheckpointError: the file is missing, corrupt, contains non-tensor objects, or is not ours.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ... by cause
        raise CheckpointError(f"{path}: not a loadable undeepvo checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an undeepvo checkpoint (no '{FORMAT}' marker)")
    if payload.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {payload['format_version']} is newer than this undeepvo supports ({FORMAT_VERSION})")
    for key in ("config", "models"):
        if key not in payload:
            raise CheckpointError(f"{path}: checkpoint has no '{key}'")
    return payload


def load_state_checked(module: torch.nn.Module, state: dict, path, name: str) -> None:
    """``module.load_state_dict(state)`` with a clear error naming the checkpoint on mismatch."""
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()
        raise CheckpointError(f"{path}: {name} weights do not match the model built from its config ({' '.join(first[:2])[:300]})") from None


def save_model_checkpoint(path, config: dict, depth_net, pose_net, train_camera) -> Path:
    """Write an inference-only checkpoint (no optimizer state) that :func:`load_checkpoint` and
    :meth:`undeepvo.inference.engine.InferenceEngine.from_checkpoint` accept.

    Args:
        train_camera: :class:`~undeepvo.geometry.camera.Camera` at the network resolution.
    """
    cam = train_camera
    return save_checkpoint(
        path,
        {
            "config": config,
            "models": {"depth": depth_net.state_dict(), "pose": pose_net.state_dict()},
            "train_camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width, "height": cam.height},
            "step": 0,
        },
    )
