"""Checkpoints: atomic writes, and loading that can never execute code.

A checkpoint is a plain dict of tensors and Python primitives, saved with ``torch.save`` and
read back with ``torch.load(weights_only=True)``: PyTorch's restricted unpickler, which refuses
any object that is not a tensor, a container or a primitive, so a malicious file cannot run code.
"""

from __future__ import annotations

import os
import pickle
import re
import tempfile
import warnings
from pathlib import Path

import torch

from undeepvo import __version__
from undeepvo.errors import CheckpointError

FORMAT = "undeepvo-checkpoint"
FORMAT_VERSION = 1


def save_checkpoint(path, payload: dict) -> Path:
    """Write ``payload`` to ``path`` atomically: a temp file in the same folder, fsync, rename.

    A reader (or a crash) therefore sees either the old complete file or the new complete file.
    A failed write (a full disk, a file-size limit, a read-only folder) removes the temp file and
    leaves the previous checkpoint as it was.

    Raises:
        CheckpointError: the write failed; the message names the file and says what was kept.
    """
    path = Path(path)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__, **payload}
    tmp = writer = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            writer = _RecordingWriter(f)
            torch.save(payload, writer)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, (OSError, RuntimeError)):
            kept = "the previous checkpoint is kept" if path.is_file() else "no earlier checkpoint exists"
            # torch.save reports a failed write as a bare RuntimeError; the OSError behind it says why.
            cause = exc if isinstance(exc, OSError) else getattr(writer, "error", None)
            if cause is not None and cause.strerror:
                reason = cause.strerror
            else:
                reason = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
            raise CheckpointError(f"{path}: could not write the checkpoint ({reason}); {kept}") from None
        raise
    return path


class _RecordingWriter:
    """A binary file for ``torch.save`` that remembers the ``OSError`` of a failed write (a full
    disk, a file-size limit), which torch only reports as "unexpected pos"."""

    def __init__(self, file):
        self.file, self.error = file, None

    def write(self, data) -> int:
        try:
            return self.file.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self.file.flush()


def _unloadable_reason(path: Path, exc: Exception) -> str:
    """Why ``torch.load(weights_only=True)`` refused ``path``, as one short sentence of our own.

    Torch's own message for a refused pickle advises re-running with ``weights_only=False``: that
    is the one thing a user must never do with a file from an unknown source, so it is not shown.
    """
    text = str(exc)
    if isinstance(exc, pickle.UnpicklingError) or "Weights only load failed" in text:
        found = re.search(r"GLOBAL (\S+)", text)
        held = (f"it holds Python objects other than tensors and plain values ({found.group(1)}); "
                if found else "it holds data other than tensors and plain values; ")
        return f"{path}: not a loadable checkpoint: not a trusted undeepvo checkpoint ({held}the safe loader refused it, nothing in it was run)"
    if isinstance(exc, EOFError) or "central directory" in text or "failed reading" in text:
        return f"{path}: not a loadable checkpoint (truncated or corrupt: the file ends early)"
    return f"{path}: not a loadable checkpoint (not a PyTorch checkpoint file)"


def load_checkpoint(path, map_location="cpu") -> dict:
    """Load and check a checkpoint written by :func:`save_checkpoint`.

    Raises:
        CheckpointError: the file is missing, empty, truncated, holds objects other than tensors
            and plain values (never unpickled), or is not ours. The message is one line.
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: is a folder, not a checkpoint file (e.g. RUN/checkpoints/last.pt)")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: not a loadable checkpoint (empty file)")
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols of foreign files
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ... by cause
        raise CheckpointError(_unloadable_reason(path, exc)) from None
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


def model_payload(config: dict, depth_net, pose_net, train_camera, step: int = 0) -> dict:
    """What every checkpoint holds about the model: the resolved config, both networks' weights,
    the camera they were trained with (a :class:`~undeepvo.geometry.camera.Camera` at the network
    resolution; inference scales depth and translation by focal length against it) and the step.
    Training checkpoints add their optimizer and loop state to this dict."""
    return {
        "config": config,
        "models": {"depth": depth_net.state_dict(), "pose": pose_net.state_dict()},
        "train_camera": train_camera.to_dict(),
        "step": int(step),
    }


def load_model_state(payload: dict, depth_net, pose_net, path) -> None:
    """Load both networks' weights of a checkpoint ``payload`` (read from ``path``), checked."""
    models = payload.get("models") or {}
    load_state_checked(depth_net, models.get("depth", {}), path, "depth network")
    load_state_checked(pose_net, models.get("pose", {}), path, "pose network")


def load_resized_model_state(payload: dict, depth_net, pose_net, path) -> list[str]:
    """Load a checkpoint's weights into networks built for its input size or another one.

    The depth network is fully convolutional and loads as it is. Of the pose network, every
    tensor whose shape still matches is loaded; the others (the first fully connected layer of
    each head, whose input is the flattened last feature map) keep their fresh initialisation.

    Returns:
        The names of the pose network's parameters that were not loaded (none at the same size).

    Raises:
        CheckpointError: anything else differs (another width, norm or layout).
    """
    models = payload.get("models") or {}
    load_state_checked(depth_net, models.get("depth", {}), path, "depth network")
    stored, own = models.get("pose", {}), pose_net.state_dict()
    if set(stored) != set(own):
        raise CheckpointError(f"{path}: pose network weights do not match the model built from the config "
                              f"(different parameters: {sorted(set(stored) ^ set(own))[:4]})")
    restarted = [name for name in own if stored[name].shape != own[name].shape]
    if any(not name.endswith((".0.weight", ".0.bias")) or "head" not in name for name in restarted):
        raise CheckpointError(f"{path}: pose network differs in more than its input size ({restarted[:4]})")
    load_state_checked(pose_net, {name: (own[name] if name in restarted else stored[name]) for name in own},
                       path, "pose network")
    return restarted


def train_camera_of(payload: dict, path):
    """The :class:`~undeepvo.geometry.camera.Camera` stored in a checkpoint ``payload``."""
    from undeepvo.geometry.camera import Camera

    values = payload.get("train_camera")
    if not values:
        raise CheckpointError(f"{path}: checkpoint has no 'train_camera' (intrinsics at training time)")
    try:
        return Camera.from_dict(values)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: its 'train_camera' is not a camera ({exc})") from None


def networks_from_checkpoint(path, map_location="cpu"):
    """``(depth_net, pose_net, config, train_camera, payload)`` of a checkpoint file, every part checked.

    The stored config is completed first (:func:`undeepvo.config.complete_config`), so checkpoints
    written before a config key existed build the networks they were trained as.
    """
    from undeepvo.config import complete_config
    from undeepvo.errors import ConfigError
    from undeepvo.models.factory import build_models

    payload = load_checkpoint(path, map_location=map_location)
    try:
        config = complete_config(payload["config"])
        depth_net, pose_net = build_models(config)
    except (KeyError, TypeError, ValueError, ConfigError) as exc:
        raise CheckpointError(f"{path}: its config cannot build the networks ({exc})") from None
    load_model_state(payload, depth_net, pose_net, path)
    return depth_net, pose_net, config, train_camera_of(payload, path), payload


def save_model_checkpoint(path, config: dict, depth_net, pose_net, train_camera) -> Path:
    """Write an inference-only checkpoint (no optimizer state) that :func:`load_checkpoint` and
    :meth:`undeepvo.inference.engine.InferenceEngine.from_checkpoint` accept.

    Args:
        train_camera: :class:`~undeepvo.geometry.camera.Camera` at the network resolution.
    """
    return save_checkpoint(path, model_payload(config, depth_net, pose_net, train_camera))
