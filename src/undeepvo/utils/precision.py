"""Numeric precision of the networks: the one list of choices, the device rules and the autocast.

``"fp32"`` runs as is; ``"bf16"`` and ``"fp16"`` run the networks under ``torch.autocast``
(geometry and losses always switch autocast off and run in fp32). fp16 needs a CUDA device (and,
in training, a GradScaler); bf16 works on CPUs and GPUs.
"""

from __future__ import annotations

import contextlib

from undeepvo.errors import ConfigError

PRECISIONS = ("fp32", "bf16", "fp16")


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
