"""How the benchmark measures time, and this machine's matrix-multiply peak."""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Timing:
    """How long to measure: ``warmup`` calls, then ``repeats`` timed runs of enough calls to last
    ``min_repeat_s`` each (at most ``max_iterations``); the result is the median repeat."""

    warmup: int = 3
    repeats: int = 5
    min_repeat_s: float = 0.3
    max_iterations: int = 500

    @classmethod
    def quick(cls) -> "Timing":
        """One warm-up and two single-call repeats: for tests, numbers are rough."""
        return cls(warmup=1, repeats=2, min_repeat_s=0.0, max_iterations=1)


def seconds_per_call(fn, timing: Timing) -> float:
    """Median (over ``timing.repeats``) of the mean wall time of one ``fn()`` call, in seconds."""
    for _ in range(timing.warmup):
        fn()
    start = time.perf_counter()
    fn()
    one = time.perf_counter() - start
    iterations = max(1, min(timing.max_iterations, math.ceil(timing.min_repeat_s / max(one, 1e-9))))
    samples = []
    for _ in range(timing.repeats):
        start = time.perf_counter()
        for _ in range(iterations):
            fn()
        samples.append((time.perf_counter() - start) / iterations)
    return statistics.median(samples)


def random_frames(batch: int, size, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Two random image batches ``(batch, 3, H, W)`` in [0, 1] for ``size = (W, H)``."""
    W, H = size
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, H, W, generator=generator), torch.rand(batch, 3, H, W, generator=generator)


@torch.inference_mode()
def matmul_peak_gflops(n: int = 2048, dtype=torch.float32, timing: Timing | None = None) -> float:
    """Achieved GFLOP/s of an ``(n, n) @ (n, n)`` product: this machine's practical peak."""
    generator = torch.Generator().manual_seed(0)
    a = torch.rand(n, n, generator=generator).to(dtype)
    b = torch.rand(n, n, generator=generator).to(dtype)
    seconds = seconds_per_call(lambda: torch.mm(a, b), timing or Timing(warmup=2, repeats=5, min_repeat_s=0.3))
    return 2.0 * n**3 / seconds / 1e9


def onednn_int8_peak_gops(n: int = 1024, timing: Timing | None = None) -> float | None:
    """Achieved GOP/s of oneDNN's uint8 x int8 product, ``(n, n) @ (n, n)`` as a 1x1 convolution
    of ``n`` pixels from ``n`` to ``n`` channels, through the operator that the compiled int8
    packages call (``onednn::qconv_pointwise``): the practical peak of their kernels. None where
    this torch lacks the operator."""
    try:
        prepack, conv = torch.ops.onednn.qconv_prepack, torch.ops.onednn.qconv_pointwise
    except (AttributeError, RuntimeError):
        return None
    generator = torch.Generator().manual_seed(0)
    side = int(round(n**0.5))
    x = torch.randint(0, 256, (1, n, side, n // side), generator=generator, dtype=torch.uint8).contiguous(memory_format=torch.channels_last)
    w = torch.randint(-64, 64, (n, n, 1, 1), generator=generator, dtype=torch.int8)
    w_scale, w_zero = torch.full((n,), 0.01), torch.zeros(n, dtype=torch.int64)
    geometry = ([1, 1], [0, 0], [1, 1], 1)
    packed = prepack(w, w_scale, 0.02, 0, *geometry, list(x.shape))
    call = lambda: conv(x, 0.02, 0, packed, w_scale, w_zero, None, *geometry, 1.0, 0, torch.float32, "none", [], "")  # noqa: E731
    seconds = seconds_per_call(call, timing or Timing(warmup=2, repeats=5, min_repeat_s=0.3))
    return 2.0 * n * x.shape[2] * x.shape[3] * n / seconds / 1e9
