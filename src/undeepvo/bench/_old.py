"""Speed, cost and memory of the UnDeepVO networks on this machine (``undeepvo bench``).

What is measured, for the networks at one input size (default 416x128, the paper's):

* **Inference rates** of the pose network (one frame pair), the depth network (one image) and
  the full step (one pair + one image: what odometry with depth costs per frame), at batch 1
  (the real-time case) and batched (per-frame rate), in each variant: PyTorch fp32, bf16
  autocast, channels_last (fp32), channels_last + bf16, and the ONNX export under ONNX Runtime.
  Each number is the median over several repeats, after warm-up, under ``torch.inference_mode``.
  Weights are random unless a checkpoint is given: speed does not depend on them.
* **Cost**: FLOPs of each network (convolutions and matrix products, counted once with
  ``torch.utils.flop_counter.FlopCounterMode``), the achieved GFLOP/s (FLOPs x rate) and that as a
  fraction of this machine's matrix-multiply peak measured in the same run, same thread count.
* **Memory**: peak RSS of an inference-only process (a fresh subprocess that loads the model and
  runs batch-1 pose + depth), so the benchmark's own state does not inflate it. For ONNX Runtime
  the process imports only onnxruntime and NumPy, as a deployment would. The peak is read from
  ``/proc/self/status`` (VmHWM), not ``ru_maxrss``, which Linux inherits from the parent.
* **Training**: samples/s of full training steps (both networks, the complete loss, Adam) at the
  ``cpu`` preset, in fp32, bf16 autocast and channels_last.

The "best setting" is the variant with the highest full-step rate at batch 1; the headline
``pose_hz``, ``depth_hz``, ``full_hz`` and ``peak_rss_mb`` all describe that one setting.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from undeepvo.config import PRESETS, resolve_config
from undeepvo.errors import ConfigError, UndeepvoError

TARGETS = {"pose_hz": 400.0, "full_hz": 30.0, "peak_rss_mb": 400.0}
# Which direction meets a target.
TARGET_IS_MINIMUM = {"pose_hz": True, "full_hz": True, "peak_rss_mb": False}
# name -> (precision, channels_last)
TORCH_VARIANTS = {
    "fp32": ("fp32", False),
    "bf16": ("bf16", False),
    "channels_last": ("fp32", True),
    "channels_last+bf16": ("bf16", True),
}
ONNX_VARIANT = "onnxruntime"
TRAIN_VARIANTS = ("fp32", "bf16", "channels_last")
# A KITTI colour camera (sequence 00, 1241x376); only its shape matters for speed.
KITTI_LIKE_CAMERA = (718.856, 718.856, 607.1928, 185.2157, 1241, 376)
KITTI_BASELINE_M = 0.54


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


def autocast(precision: str):
    """CPU autocast context for ``"bf16"``; nothing for ``"fp32"``."""
    if precision == "bf16":
        return torch.autocast(device_type="cpu", dtype=torch.bfloat16)
    if precision == "fp32":
        return contextlib.nullcontext()
    raise ConfigError(f"bench precision must be fp32 or bf16, got {precision!r}")


def random_frames(batch: int, size, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Two random image batches ``(batch, 3, H, W)`` in [0, 1] for ``size = (W, H)``."""
    W, H = size
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 3, H, W, generator=generator), torch.rand(batch, 3, H, W, generator=generator)


def parse_size(text: str) -> tuple[int, int]:
    """``"416x128"`` -> ``(416, 128)`` (W, H)."""
    try:
        w, h = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"size must be WxH, e.g. 416x128, got {text!r}") from None
    if w < 16 or h < 16:
        raise ConfigError(f"size must be at least 16x16, got {text!r}")
    return w, h


# -- inference rates ----------------------------------------------------------------------------


def measure_rates(pose_fn, depth_fn, batch: int, timing: Timing) -> dict:
    """Frames per second of ``pose_fn()`` (one batch of pairs), ``depth_fn()`` (one batch of
    images) and both in sequence (the full step), plus the latency of one call in ms."""
    t_pose = seconds_per_call(pose_fn, timing)
    t_depth = seconds_per_call(depth_fn, timing)
    t_full = seconds_per_call(lambda: (pose_fn(), depth_fn()), timing)
    return {
        "batch": batch,
        "pose_hz": batch / t_pose, "depth_hz": batch / t_depth, "full_hz": batch / t_full,
        "pose_ms": 1e3 * t_pose, "depth_ms": 1e3 * t_depth, "full_ms": 1e3 * t_full,
    }


def bench_torch_variant(depth_net, pose_net, batch: int, precision: str, channels_last: bool, timing: Timing) -> dict:
    """:func:`measure_rates` of the PyTorch networks in one precision and memory format."""
    if channels_last:
        # A copy, so the caller's networks keep their memory format for the other variants.
        depth_net = copy.deepcopy(depth_net).to(memory_format=torch.channels_last)
        pose_net = copy.deepcopy(pose_net).to(memory_format=torch.channels_last)
    depth_net.eval()
    pose_net.eval()
    frame_k, frame_k1 = random_frames(batch, depth_net.size)
    if channels_last:
        frame_k = frame_k.contiguous(memory_format=torch.channels_last)
        frame_k1 = frame_k1.contiguous(memory_format=torch.channels_last)
    with torch.inference_mode(), autocast(precision):
        return measure_rates(lambda: pose_net(frame_k, frame_k1), lambda: depth_net(frame_k1)[0], batch, timing)


def bench_onnx_variant(models, batch: int, timing: Timing) -> dict:
    """:func:`measure_rates` of :class:`~undeepvo.export.OnnxModels` (fp32)."""
    frame_k, frame_k1 = (x.numpy() for x in random_frames(batch, models.size))
    return measure_rates(lambda: models.pose(frame_k, frame_k1), lambda: models.depth(frame_k1), batch, timing)


@torch.inference_mode()
def count_flops(depth_net, pose_net) -> dict:
    """FLOPs of one frame: ``{"pose": one pair, "depth": one image, "full": both}``.

    Counts convolutions and matrix products (2 per multiply-add), not element-wise operations.
    """
    frame_k, frame_k1 = random_frames(1, depth_net.size)
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        pose_net.eval()(frame_k, frame_k1)
    pose = counter.get_total_flops()
    with FlopCounterMode(display=False) as counter:
        depth_net.eval()(frame_k)
    depth = counter.get_total_flops()
    return {"pose": int(pose), "depth": int(depth), "full": int(pose + depth)}


@torch.inference_mode()
def matmul_peak_gflops(n: int = 2048, dtype=torch.float32, timing: Timing | None = None) -> float:
    """Achieved GFLOP/s of an ``(n, n) @ (n, n)`` product: this machine's practical peak."""
    generator = torch.Generator().manual_seed(0)
    a = torch.rand(n, n, generator=generator).to(dtype)
    b = torch.rand(n, n, generator=generator).to(dtype)
    seconds = seconds_per_call(lambda: torch.mm(a, b), timing or Timing(warmup=2, repeats=5, min_repeat_s=0.3))
    return 2.0 * n**3 / seconds / 1e9


# -- peak memory of an inference-only process ---------------------------------------------------

# The probes below run as `python -c SCRIPT SPEC_JSON` and print {"peak_kib": ..., "source": ...}.
# They import as little as a real inference process would, nothing else.
#
# The peak is the kernel's high-water mark of this process's own memory map (VmHWM). The
# ru_maxrss of getrusage(RUSAGE_SELF) is NOT usable here: Linux carries it over fork + exec,
# so a child of a large process reports at least the parent's RSS (measured: a 10 MB child of
# a 425 MB parent reads 425 MB). ru_maxrss is only the fallback where /proc does not exist.
_PEAK_RSS = """
def peak_kib():
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]), "VmHWM"
    except OSError:
        pass
    import resource, sys
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return (maxrss / 1024 if sys.platform == "darwin" else maxrss), "ru_maxrss"
"""

TORCH_RSS_PROBE = _PEAK_RSS + """
import json, sys
spec = json.loads(sys.argv[1])
import torch
torch.set_num_threads(spec["threads"])
if spec["checkpoint"]:
    from undeepvo.inference.engine import InferenceEngine
    engine = InferenceEngine.from_checkpoint(spec["checkpoint"])
    depth_net, pose_net = engine.depth_net, engine.pose_net
else:
    from undeepvo.models.factory import build_models
    depth_net, pose_net = build_models(spec["config"])
fmt = torch.channels_last if spec["channels_last"] else torch.contiguous_format
depth_net = depth_net.to(memory_format=fmt).eval()
pose_net = pose_net.to(memory_format=fmt).eval()
W, H = spec["size"]
frame_k = torch.rand(1, 3, H, W).contiguous(memory_format=fmt)
frame_k1 = torch.rand(1, 3, H, W).contiguous(memory_format=fmt)
bf16 = spec["precision"] == "bf16"
with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
    for _ in range(spec["iterations"]):
        pose_net(frame_k, frame_k1)
        depth_net(frame_k1)
peak, source = peak_kib()
print(json.dumps({"peak_kib": peak, "source": source}))
"""

ONNX_RSS_PROBE = _PEAK_RSS + """
import json, sys
spec = json.loads(sys.argv[1])
import numpy as np
import onnxruntime as ort
options = ort.SessionOptions()
options.intra_op_num_threads = spec["threads"]
options.inter_op_num_threads = 1
pose = ort.InferenceSession(spec["pose"], options, providers=["CPUExecutionProvider"])
depth = ort.InferenceSession(spec["depth"], options, providers=["CPUExecutionProvider"])
W, H = spec["size"]
rng = np.random.default_rng(0)
frame_k = rng.random((1, 3, H, W), dtype=np.float32)
frame_k1 = rng.random((1, 3, H, W), dtype=np.float32)
for _ in range(spec["iterations"]):
    pose.run(None, {"frame_k": frame_k, "frame_k1": frame_k1})
    depth.run(None, {"image": frame_k1})
peak, source = peak_kib()
print(json.dumps({"peak_kib": peak, "source": source}))
"""


def peak_rss_mb(script: str, spec: dict, timeout_s: float = 300.0) -> float | None:
    """Peak resident memory (MiB) of a fresh ``python -c script spec`` process (one of the
    probes above); None where the platform offers neither /proc nor ``resource`` (Windows)."""
    done = subprocess.run(
        [sys.executable, "-c", script, json.dumps(spec)], capture_output=True, text=True, timeout=timeout_s,
    )
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()[-1:] or ["no output"]
        if "No module named 'resource'" in tail[0]:
            return None
        raise UndeepvoError(f"memory probe process failed (exit {done.returncode}): {tail[0][:300]}")
    return json.loads(done.stdout.strip().splitlines()[-1])["peak_kib"] / 1024


# -- one model ----------------------------------------------------------------------------------


def bench_variants(depth_net, pose_net, batches, timing: Timing, threads: int, export_dir=None, log=lambda message: None):
    """Rates of every variant at each batch size.

    The ONNX variant exports to ``export_dir`` (skipped when None or when onnx/onnxruntime are
    missing). Returns ``(variants, skipped, onnx_paths)``: a list of rate dicts (see
    :func:`measure_rates`) with ``variant``, ``backend``, ``precision``, ``channels_last``; a dict
    of skipped variant -> reason; and the exported files (or None).
    """
    variants, skipped = [], {}
    for name, (precision, channels_last) in TORCH_VARIANTS.items():
        for b in batches:
            rates = bench_torch_variant(depth_net, pose_net, b, precision, channels_last, timing)
            variants.append({"variant": name, "backend": "torch", "precision": precision, "channels_last": channels_last, **rates})
            log(_rates_line(variants[-1]))
    if export_dir is None:
        return variants, skipped, None
    try:
        from undeepvo.export import OnnxModels, export_onnx

        onnx_paths = export_onnx(depth_net, pose_net, export_dir)
        models = OnnxModels(onnx_paths["pose"], onnx_paths["depth"], depth_net.size, threads=threads)
    except (ImportError, UndeepvoError) as exc:
        skipped[ONNX_VARIANT] = f"{type(exc).__name__}: {exc}"
        return variants, skipped, None
    for b in batches:
        rates = bench_onnx_variant(models, b, timing)
        variants.append({"variant": ONNX_VARIANT, "backend": "onnxruntime", "precision": "fp32", "channels_last": False, **rates})
        log(_rates_line(variants[-1]))
    return variants, skipped, onnx_paths


def best_settings_rss(variants, onnx_paths, *, config: dict, checkpoint, size, threads: int, iterations: int) -> dict:
    """Peak RSS (MiB) of inference-only processes for the fastest PyTorch variant at batch 1 and,
    when exported, for ONNX Runtime: ``{variant name: MiB}``."""
    best_torch = max((v for v in variants if v["batch"] == 1 and v["backend"] == "torch"), key=lambda v: v["full_hz"])
    torch_spec = {
        "threads": threads, "checkpoint": str(checkpoint) if checkpoint else None, "config": config,
        "size": list(size), "precision": best_torch["precision"], "channels_last": best_torch["channels_last"],
        "iterations": iterations,
    }
    rss = {best_torch["variant"]: peak_rss_mb(TORCH_RSS_PROBE, torch_spec)}
    if onnx_paths is not None:
        onnx_spec = {"threads": threads, "pose": str(onnx_paths["pose"]), "depth": str(onnx_paths["depth"]), "size": list(size), "iterations": iterations}
        rss[ONNX_VARIANT] = peak_rss_mb(ONNX_RSS_PROBE, onnx_spec)
    return rss


def bench_model(depth_net, pose_net, *, config: dict, checkpoint=None, batch: int = 8, timing: Timing, threads: int, matmul_peaks: dict, onnx: bool = True, log=lambda message: None) -> dict:
    """Every variant of one pair of networks, their cost, and the peak RSS of the best settings.

    Returns a dict with ``pose_hz``, ``depth_hz``, ``full_hz``, ``peak_rss_mb`` (best setting,
    batch 1), ``best_variant``, ``variants`` (list of rate dicts), ``gflop_per_frame``, ``gflops``
    (achieved GFLOP/s per network at the best setting), ``peak_fraction`` (of the matmul peak of
    the best setting's precision), ``peak_rss_mb_by_variant``, ``skipped``, ``params``.
    """
    size = tuple(depth_net.size)
    with tempfile.TemporaryDirectory(prefix="undeepvo-bench-") as tmp:
        # The export folder must outlive the ONNX memory probe, which loads the files again.
        variants, skipped, onnx_paths = bench_variants(
            depth_net, pose_net, sorted({1, batch}), timing, threads, tmp if onnx else None, log
        )
        rss = best_settings_rss(
            variants, onnx_paths, config=config, checkpoint=checkpoint, size=size, threads=threads,
            iterations=2 if timing.max_iterations <= 1 else 5,
        )
    log("peak RSS of an inference-only process: " + ", ".join(f"{k} {_fmt(v, 0)} MiB" for k, v in rss.items()))
    best = max((v for v in variants if v["batch"] == 1), key=lambda v: v["full_hz"])
    flops = count_flops(depth_net, pose_net)
    peak_name = "bf16" if best["precision"] == "bf16" else "fp32"
    achieved = {net: flops[net] * best[f"{net}_hz"] / 1e9 for net in ("pose", "depth", "full")}
    return {
        "pose_hz": best["pose_hz"], "depth_hz": best["depth_hz"], "full_hz": best["full_hz"],
        "peak_rss_mb": rss[best["variant"]],
        "best_variant": best["variant"],
        "variants": variants,
        "skipped": skipped,
        "gflop_per_frame": {net: value / 1e9 for net, value in flops.items()},
        "gflops": achieved,
        "peak_fraction": {net: value / matmul_peaks[peak_name] for net, value in achieved.items()},
        "peak_fraction_of": "matmul_peak_gflops" + ("_bf16" if peak_name == "bf16" else ""),
        "peak_rss_mb_by_variant": rss,
        "params": {"pose": _count(pose_net), "depth": _count(depth_net)},
    }


def _count(module) -> int:
    return sum(p.numel() for p in module.parameters())


# -- training -----------------------------------------------------------------------------------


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


def bench_training(config: dict, variants=TRAIN_VARIANTS, timing: Timing | None = None, log=lambda message: None) -> dict:
    """Training samples/s (stereo pairs of frames per second) for each variant name in
    :data:`TORCH_VARIANTS`: forward of both networks, the complete UnDeepVO loss, backward, Adam."""
    from undeepvo.losses.undeepvo import UnDeepVOLoss
    from undeepvo.models.undeepvo import IMAGE_KEYS, UnDeepVO

    timing = timing or Timing(warmup=1, repeats=3, min_repeat_s=0.0, max_iterations=1)
    loss_fn = UnDeepVOLoss(config["loss"])
    base = random_training_batch(config)
    samples_per_s = {}
    for name in variants:
        precision, channels_last = TORCH_VARIANTS[name]
        torch.manual_seed(0)
        model = UnDeepVO(config).train()
        batch = dict(base)
        if channels_last:
            model = model.to(memory_format=torch.channels_last)
            for key in IMAGE_KEYS:
                batch[key] = batch[key].contiguous(memory_format=torch.channels_last)
        optimizer = torch.optim.Adam(model.parameters(), lr=config["train"]["lr"], betas=tuple(config["train"]["betas"]))

        def step():
            optimizer.zero_grad(set_to_none=True)
            with autocast(precision):
                depths, poses = model(batch)
            total, _, _ = loss_fn({k: batch[k] for k in IMAGE_KEYS}, depths, poses, batch["K"], batch["baseline"])
            total.backward()
            optimizer.step()

        samples_per_s[name] = config["train"]["batch_size"] / seconds_per_call(step, timing)
        log(f"training {name}: {samples_per_s[name]:.2f} samples/s")
    return samples_per_s


# -- the whole benchmark ------------------------------------------------------------------------


def machine_info(threads: int) -> dict:
    """Platform, CPU model, library versions and thread count, for reading numbers later."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu": cpu,
        "logical_cpus": os.cpu_count(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": threads,
    }
    try:
        import onnxruntime

        info["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        info["onnxruntime"] = None
    return info


def _load_average():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _targets(report: dict) -> dict:
    out = {}
    for key, target in TARGETS.items():
        value = report.get(key)
        met = None if value is None else (value >= target if TARGET_IS_MINIMUM[key] else value <= target)
        out[key] = {"target": target, "value": value, "met": met}
    return out


def _primary_model(preset: str, checkpoint, size):
    """``(depth_net, pose_net, config, description)`` of the model to benchmark."""
    if checkpoint is not None:
        from undeepvo.inference.engine import InferenceEngine

        engine = InferenceEngine.from_checkpoint(checkpoint)
        trained = tuple(engine.depth_net.size)
        if size is not None and tuple(size) != trained:
            raise ConfigError(
                f"--size {size[0]}x{size[1]} differs from the checkpoint's input size {trained[0]}x{trained[1]} "
                "(a trained network runs at its training size only)"
            )
        config = engine.config
        return engine.depth_net, engine.pose_net, config, {"preset": None, "checkpoint": str(checkpoint)}
    from undeepvo.models.factory import build_models

    overrides = [] if size is None else [f"data.size=[{size[0]}, {size[1]}]"]
    config = resolve_config(preset, overrides=overrides)
    depth_net, pose_net = build_models(config)
    return depth_net, pose_net, config, {"preset": preset, "checkpoint": None}


def _model_report(depth_net, pose_net, config: dict, source: dict, checkpoint, common: dict) -> dict:
    """:func:`bench_model` plus the model's description and the targets it meets."""
    report = bench_model(depth_net, pose_net, config=config, checkpoint=checkpoint, **common)
    report["model"] = {**source, "width": config["model"]["width"], "size": list(depth_net.size), "params": report.pop("params")}
    report["targets"] = _targets(report)
    return report


def run_bench(preset: str = "paper", checkpoint=None, size=None, threads: int | None = None, quick: bool = False, batch: int = 8, compare: bool = True, train: bool = True, train_size=None, onnx: bool = True, log=lambda message: None) -> dict:
    """The full benchmark (see the module docstring) as a JSON-ready dict.

    Args:
        preset: model to benchmark when no checkpoint is given ("paper" or "cpu"), random weights.
        checkpoint: benchmark this trained model instead (its own size).
        size: ``(W, H)``; default 416x128 without a checkpoint. threads: torch and ORT intra-op threads.
        quick: minimal iterations (for tests; numbers are rough). batch: the batched case.
        compare: also benchmark the other preset's width at the same size (the width is a choice).
        train: measure training speed at the cpu preset (``train_size`` overrides its size).

    Sets torch's intra-op thread count for the process when ``threads`` is given.
    """
    torch.manual_seed(0)
    if threads is not None:
        if threads < 1:
            raise ConfigError(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)
    threads = torch.get_num_threads()
    if batch < 1:
        raise ConfigError(f"--batch must be >= 1, got {batch}")
    if size is None and checkpoint is None:
        size = (416, 128)
    timing = Timing.quick() if quick else Timing()
    load_before = _load_average()
    log(f"bench: {threads} threads, load average {load_before}")

    depth_net, pose_net, config, source = _primary_model(preset, checkpoint, size)
    size = tuple(depth_net.size)

    peak_timing = Timing(warmup=1, repeats=2, min_repeat_s=0.0, max_iterations=1) if quick else None
    peaks = {"fp32": matmul_peak_gflops(2048, torch.float32, peak_timing), "bf16": matmul_peak_gflops(2048, torch.bfloat16, peak_timing)}
    log(f"matmul peak (2048x2048): fp32 {peaks['fp32']:.0f} GFLOP/s, bf16 {peaks['bf16']:.0f} GFLOP/s")
    common = dict(batch=batch, timing=timing, threads=threads, matmul_peaks=peaks, onnx=onnx, log=log)
    log(f"model: {source} width {config['model']['width']} at {size[0]}x{size[1]}")
    result = _model_report(depth_net, pose_net, config, source, checkpoint, common)
    result["matmul_peak_gflops"] = peaks["fp32"]
    result["matmul_peak_gflops_bf16"] = peaks["bf16"]
    if compare:
        from undeepvo.models.factory import build_models

        other = "cpu" if config["model"]["width"] != PRESETS["cpu"]["model"]["width"] else "paper"
        other_config = resolve_config(other, overrides=[f"data.size=[{size[0]}, {size[1]}]"])
        other_depth, other_pose = build_models(other_config)
        log(f"comparison model: {other} preset width {other_config['model']['width']} at {size[0]}x{size[1]}")
        other_source = {"preset": other, "checkpoint": None}
        result["comparison"] = _model_report(other_depth, other_pose, other_config, other_source, None, common)
    if train:
        train_config = resolve_config("cpu", overrides=[] if train_size is None else [f"data.size=[{train_size[0]}, {train_size[1]}]"])
        train_timing = Timing(warmup=1, repeats=1, min_repeat_s=0.0, max_iterations=1) if quick else None
        result["train_samples_per_s"] = bench_training(train_config, timing=train_timing, log=log)
        result["train"] = {
            "preset": "cpu", "size": train_config["data"]["size"], "width": train_config["model"]["width"],
            "batch_size": train_config["train"]["batch_size"], "optimizer": "Adam", "loss": "UnDeepVOLoss (all terms)",
        }
    result["machine"] = machine_info(threads)
    result["machine"]["load_average_before"] = load_before
    result["machine"]["load_average_after"] = _load_average()
    result["settings"] = {"quick": quick, "batch": batch, "timing": timing.__dict__, "threads": threads}
    return result


# -- the readable table -------------------------------------------------------------------------


def _fmt(value, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def _rates_line(v: dict) -> str:
    return (
        f"{v['variant']:<20} batch {v['batch']:>2}: pose {_fmt(v['pose_hz'])} Hz, "
        f"depth {_fmt(v['depth_hz'])} Hz, full {_fmt(v['full_hz'])} Hz"
    )


def _model_table(report: dict, model: dict) -> list[str]:
    W, H = model["size"]
    name = f"{model['preset']} preset" if model.get("preset") else f"checkpoint {model.get('checkpoint')}"
    params = model.get("params", {})
    lines = [
        f"{name}, width {model['width']}, {W}x{H}, "
        f"{params.get('pose', 0) / 1e6:.1f}M pose + {params.get('depth', 0) / 1e6:.1f}M depth parameters",
        f"  {'variant':<20}{'batch':>6}{'pose Hz':>10}{'depth Hz':>10}{'full Hz':>10}{'full ms':>10}",
    ]
    for v in report["variants"]:
        mark = " *" if v["variant"] == report["best_variant"] and v["batch"] == 1 else ""
        lines.append(
            f"  {v['variant']:<20}{v['batch']:>6}{_fmt(v['pose_hz']):>10}{_fmt(v['depth_hz']):>10}"
            f"{_fmt(v['full_hz']):>10}{_fmt(v['full_ms'], 2):>10}{mark}"
        )
    for variant, reason in report.get("skipped", {}).items():
        lines.append(f"  {variant:<20} skipped: {reason}")
    g, a, f = report["gflop_per_frame"], report["gflops"], report["peak_fraction"]
    lines.append(
        f"  * best at batch 1: {report['best_variant']}. Cost per frame: pose {g['pose']:.3f} GFLOP, depth {g['depth']:.3f} GFLOP; "
        f"achieved pose {a['pose']:.0f}, depth {a['depth']:.0f}, full {a['full']:.0f} GFLOP/s "
        f"= {100 * f['full']:.0f}% of the {report['peak_fraction_of']} measured"
    )
    rss = ", ".join(f"{k} {_fmt(v, 0)} MiB" for k, v in report["peak_rss_mb_by_variant"].items())
    lines.append(f"  peak RSS, inference-only process (batch 1): {rss}")
    t = report["targets"]
    checks = []
    for key, label, unit in (("pose_hz", "pose", "Hz"), ("full_hz", "full", "Hz"), ("peak_rss_mb", "RSS", "MiB")):
        sign = ">=" if TARGET_IS_MINIMUM[key] else "<="
        verdict = {True: "met", False: "NOT met", None: "n/a"}[t[key]["met"]]
        checks.append(f"{label} {_fmt(t[key]['value'])} {sign} {t[key]['target']:.0f} {unit}: {verdict}")
    lines.append("  targets (best setting, batch 1): " + "; ".join(checks))
    return lines


def format_bench_table(result: dict) -> str:
    """A readable summary of :func:`run_bench`'s result."""
    m = result["machine"]
    lines = [
        f"undeepvo bench: {m['cpu']} ({m['logical_cpus']} logical CPUs, {m['cpu_capability']}), "
        f"torch {m['torch']}, onnxruntime {m['onnxruntime']}, {m['threads']} threads, "
        f"load average {m.get('load_average_before')} -> {m.get('load_average_after')}",
        f"matmul peak 2048x2048: fp32 {result['matmul_peak_gflops']:.0f} GFLOP/s, bf16 {result['matmul_peak_gflops_bf16']:.0f} GFLOP/s",
        "",
    ]
    lines += _model_table(result, result["model"])
    if "comparison" in result:
        lines += [""] + _model_table(result["comparison"], result["comparison"]["model"])
    if "train_samples_per_s" in result:
        tr = result["train"]
        speeds = ", ".join(f"{k} {v:.2f}" for k, v in result["train_samples_per_s"].items())
        lines += [
            "",
            f"training, cpu preset (width {tr['width']}, {tr['size'][0]}x{tr['size'][1]}, batch {tr['batch_size']}, full loss, Adam): "
            f"{speeds} samples/s",
        ]
    if result["settings"]["quick"]:
        lines.append("(--quick: minimal iterations, numbers are rough)")
    return "\n".join(lines)
