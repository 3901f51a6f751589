"""Training speed: samples/s of the trainer's own step (:class:`~undeepvo.training.step.TrainStep`),
fp32 eager against the default fast path (the preset's precision, compiled loss and networks), measured in the
same run and interleaved.

A sample is one stereo pair of frames (4 images, 2 pose pairs). The paths' steps alternate
after warm-up, so a change in machine load hits both alike and their ratio stays meaningful.
"""

from __future__ import annotations

import statistics
import time

import torch

from undeepvo.training.distributed import DistInfo
from undeepvo.utils.precision import resolve_precision

# A KITTI colour camera (sequence 00, 1241x376); only its shape matters for speed.
KITTI_LIKE_CAMERA = (718.856, 718.856, 607.1928, 185.2157, 1241, 376)
KITTI_BASELINE_M = 0.54


def random_training_batch(config: dict) -> dict:
    """A training batch of random images at ``config``'s size and batch size, with KITTI-like
    intrinsics: ``{"left_k", ..., "right_k1"}`` ``(B, 3, H, W)``, ``"K"`` ``(B, 3, 3)``, ``"baseline"`` ``(B,)``."""
    from undeepvo.geometry.camera import Camera
    from undeepvo.models.undeepvo import IMAGE_KEYS

    W, H = config["data"]["size"]
    B = config["train"]["batch_size"]
    generator = torch.Generator().manual_seed(0)
    batch = {key: torch.rand(B, 3, H, W, generator=generator) for key in IMAGE_KEYS}
    camera = Camera(*KITTI_LIKE_CAMERA).resized(W, H)
    batch["K"] = camera.K_tensor().expand(B, 3, 3).contiguous()
    batch["baseline"] = torch.full((B,), KITTI_BASELINE_M)
    return batch


def build_train_step(config: dict, compile: bool, precision: str | None = None, channels_last: bool | None = None):
    """The trainer's step for ``config`` on the CPU, with fresh networks (seed 0) and Adam.
    ``precision``, ``channels_last``: override ``train.precision`` (None: that setting, resolved on
    this machine) and ``train.channels_last`` (the networks' layout; batches stay NCHW, as in the trainer)."""
    from undeepvo.losses.undeepvo import UnDeepVOLoss
    from undeepvo.models.undeepvo import UnDeepVO
    from undeepvo.training.step import TrainStep, adam

    torch.manual_seed(0)
    model = UnDeepVO(config).train()
    tcfg = config["train"]
    if tcfg["channels_last"] if channels_last is None else channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer = adam(model.parameters(), tcfg)
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    cpu = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
    precision = precision or resolve_precision(tcfg["precision"], "cpu")
    return TrainStep(model, model, UnDeepVOLoss(config["loss"]), optimizer, scaler, precision=precision,
                     dist=cpu, grad_clip=tcfg["grad_clip"], compile=compile)


def _seconds(step, batch) -> float:
    start = time.perf_counter()
    step(batch)
    return time.perf_counter() - start


def bench_training(config: dict, *, fast: bool = True, warmup: int = 1, repeats: int = 5, log=lambda message: None) -> dict:
    """Samples/s of the reference step and of the default (fast) training path for ``config``.

    The paths, timed interleaved in one run:

    * ``eager``: fp32, contiguous (NCHW) tensors, eager loss. The reference: what is optimised, at
      full precision, with no speed setting.
    * ``eager_precision``: eager at ``train.precision`` as resolved on this machine (e.g. the cpu
      preset's ``auto`` = bf16 on a CPU with native bf16) and in its ``train.channels_last`` layout;
      measured only when either differs from the reference, so the gain of precision and layout and
      that of compilation can be told apart.
    * ``fast`` (with ``fast``): what ``undeepvo train`` runs by default: that precision and layout,
      and the compiled loss and networks.

    Returns ``{"size", "width", "pose_width", "batch_size", "precision", "eager_samples_per_s",
    "eager_precision_samples_per_s", "fast_samples_per_s", "speedup", "compile_speedup",
    "compile_seconds", "fast_compiled", "channels_last"}``. ``precision`` and ``channels_last`` are the fast path's; ``speedup`` is fast over
    fp32 eager, ``compile_speedup`` fast over eager at the same precision. Entries that were not
    measured are None; ``fast_compiled`` is False when compilation failed and the fast step fell
    back to eager. Rates are medians over ``repeats`` interleaved steps of each path.
    """
    batch = random_training_batch(config)
    batch_size = config["train"]["batch_size"]
    precision = resolve_precision(config["train"]["precision"], "cpu")
    channels_last = bool(config["train"]["channels_last"])
    paths = {"eager": build_train_step(config, compile=False, precision="fp32", channels_last=False)}
    if precision != "fp32" or channels_last:
        paths["eager_precision"] = build_train_step(config, compile=False, precision=precision)
    compile_seconds = None
    if fast:
        paths["fast"] = build_train_step(config, compile=True, precision=precision)
        log(f"training: compiling the fast path ({config['data']['size'][0]}x{config['data']['size'][1]}, "
            f"batch {batch_size}, {precision}; minutes on 2 cores)")
        paths["fast"](batch)  # the compiling call
        compile_seconds = paths["fast"].compile_seconds
        log(f"training: compiled in {compile_seconds:.0f} s")
    for _ in range(warmup):
        for name, step in paths.items():
            step(batch)
    times = {name: [] for name in paths}
    for _ in range(repeats):
        for name, step in paths.items():
            times[name].append(_seconds(step, batch))
    rates = {name: batch_size / statistics.median(t) for name, t in times.items()}
    same_precision = rates.get("eager_precision", rates["eager"])
    m = config["model"]
    result = {
        "size": list(config["data"]["size"]), "width": m["width"], "pose_width": m["pose_width"] or m["width"],
        "batch_size": batch_size, "precision": precision,
        "eager_samples_per_s": rates["eager"],
        "eager_precision_samples_per_s": rates.get("eager_precision"),
        "fast_samples_per_s": rates.get("fast"),
        "speedup": rates["fast"] / rates["eager"] if fast else None,
        "compile_speedup": rates["fast"] / same_precision if fast else None,
        "compile_seconds": compile_seconds,
        "fast_compiled": paths["fast"].compiled if fast else None,
        "channels_last": channels_last,
    }
    log(f"training: eager fp32 {rates['eager']:.2f} samples/s"
        + (f", eager {precision}{' channels_last' if channels_last else ''} {rates['eager_precision']:.2f}"
           if "eager_precision" in rates else "")
        + (f", fast {rates['fast']:.2f} samples/s (x{result['speedup']:.2f})" if fast else ""))
    return result
