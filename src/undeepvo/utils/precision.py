"""Numeric precision of the networks: the one list of choices, the device rules and the autocast.

``"fp32"`` runs as is; ``"bf16"`` and ``"fp16"`` run the networks under ``torch.autocast``
(geometry and losses always switch autocast off and run in fp32). fp16 needs a CUDA device (and,
in training, a GradScaler); bf16 works on CPUs and GPUs.

Training also takes ``"auto"`` (:func:`resolve_precision`): bf16 where the device has native bf16
arithmetic (a CPU with AVX512-BF16 or AMX, a CUDA GPU that supports it), fp32 elsewhere. A CPU
without them emulates bf16, and a bf16 convolution then ran 77-83x *slower* than fp32 (AVX2 EPYC).
"""

from __future__ import annotations

import contextlib

from undeepvo.errors import ConfigError

PRECISIONS = ("fp32", "bf16", "fp16")
TRAIN_PRECISIONS = ("auto", *PRECISIONS)


def native_bf16(device_type: str) -> bool:
    """Whether ``device_type`` ("cpu", "cuda") computes in bf16 natively on this machine."""
    import torch

    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device_type == "cpu":
        probes = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
        return any(probe() for probe in probes if probe is not None)
    return False


def resolve_precision(setting: str, device_type: str, name: str = "train.precision") -> str:
    """The precision a run uses: ``setting`` itself (checked for ``device_type``), or for ``"auto"``
    bf16 where :func:`native_bf16`, else fp32."""
    if setting == "auto":
        return "bf16" if native_bf16(device_type) else "fp32"
    return check_precision(setting, device_type, name)


def check_precision(precision: str, device_type: str | None = None, name: str = "precision") -> str:
    """``precision`` if it is one of :data:`PRECISIONS` and runs on ``device_type`` ("cpu",
    "cuda"; None: not checked); else a :class:`ConfigError` naming ``name``."""
    if precision not in PRECISIONS:
        raise ConfigError(f"{name} must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "fp16" and device_type is not None and device_type != "cuda":
        raise ConfigError(f"{name}=fp16 needs a CUDA GPU; use bf16 or fp32 on the CPU")
    return precision


def autocast_context(precision: str, device_type: str):
    """The context the networks run in: none for fp32, ``torch.autocast`` to bf16 / fp16."""
    check_precision(precision)
    if precision == "fp32":
        return contextlib.nullcontext()
    import torch  # here, so that config (which takes PRECISIONS) does not import torch

    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=device_type, dtype=dtype)


def fp32_region(device_type: str):
    """A context in which autocast is off, entered only when autocast is on.

    Geometry and the loss run in float32 (see :func:`undeepvo.geometry.warp` and the loss). When
    autocast is already off, as in the trainer's loss call, an ``autocast(enabled=False)`` block
    would change nothing, but ``torch.compile`` records it, and AOT autograd then bypasses its
    on-disk cache, so every run would redo the tracing of the loss.
    """
    import torch

    if torch.is_autocast_enabled(device_type):
        return torch.autocast(device_type=device_type, enabled=False)
    return contextlib.nullcontext()
