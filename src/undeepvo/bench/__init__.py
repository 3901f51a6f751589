"""Speed, cost and memory of the UnDeepVO networks on this machine (``undeepvo bench``).

What is measured, for the networks at one input size (default 416x128, the paper's):

* **Inference rates** of the pose network (one frame pair), the depth network (one image) and
  the full step (one pair + one image: what odometry with depth costs per frame), at batch 1
  (the real-time case) and batched (per-frame rate), in each variant: PyTorch fp32, bf16
  autocast, channels_last (fp32), channels_last + bf16, the ONNX export under ONNX Runtime, and
  the int8 fast path (``onnx-int8``: one call at a time; ``fast``: as ``Odometry.stream`` runs it,
  two frames in flight, so its ``full_hz`` is a stream's throughput; see :mod:`undeepvo.bench.inference`).
  Each number is the median over several repeats, after warm-up, under ``torch.inference_mode``.
  Weights are random unless a checkpoint is given: speed does not depend on them (the int8
  ranges are calibrated on a synthetic drive either way).
* **Cost**: FLOPs of each network (convolutions and matrix products, counted once with
  ``torch.utils.flop_counter.FlopCounterMode``), the achieved GFLOP/s (FLOPs x rate) and that as a
  fraction of this machine's matrix-multiply peak measured in the same run, same thread count
  (fp32, bf16, int8 under ONNX Runtime for the ONNX int8 variants and int8 under oneDNN for the
  compiled int8 one). The **ceiling** is each rate at 100 % of the fastest of those peaks: a
  target above it cannot be met on this machine at the model's multiply-add count, whatever the
  setting (the ``targets`` entries say ``reachable``).
* **Memory**: peak RSS of an inference-only process (a fresh subprocess that loads the model and
  runs batch-1 pose + depth), so the benchmark's own state does not inflate it. For ONNX Runtime
  the process imports only onnxruntime and NumPy, as a deployment would. The peak is read from
  ``/proc/self/status`` (VmHWM), not ``ru_maxrss``, which Linux inherits from the parent.
* **What users run**: each pose back end's whole inference path (networks + back end, batch 1,
  causal streaming, steady state) over a rendered synthetic drive, as ``backends`` and the
  default back end's rate as ``refined_hz`` (:mod:`undeepvo.bench.backends`).
* **Training**: samples/s of the trainer's own step (both networks, the complete loss, Adam) for
  the ``cpu`` and ``paper`` presets, eager against the fast (compiled) path in the same run, with
  their ratio and the compile time (:mod:`undeepvo.bench.training`).

Modules: :mod:`~undeepvo.bench.timing` (how time is measured), :mod:`~undeepvo.bench.inference`
(rates and FLOPs), :mod:`~undeepvo.bench.memory` and :mod:`~undeepvo.bench.probe` (peak RSS of a
fresh process), :mod:`~undeepvo.bench.training`, :mod:`~undeepvo.bench.report` (the table).

The "best setting" is the variant with the highest full-step rate at batch 1; the headline
``pose_hz``, ``depth_hz``, ``full_hz`` and ``peak_rss_mb`` all describe that one setting.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch

from undeepvo.bench.backends import bench_backends, synthetic_drive_camera
from undeepvo.bench.inference import (
    AOTI_VARIANT, FAST_VARIANT, INT8_VARIANT, ONNX_VARIANT, TORCH_VARIANTS, bench_model, count_flops, int8_matmul_peak_gops, native_bf16,
)
from undeepvo.bench.memory import peak_rss_mb
from undeepvo.bench.report import TARGETS, format_bench_table, targets_met
from undeepvo.bench.timing import Timing, matmul_peak_gflops, onednn_int8_peak_gops, seconds_per_call
from undeepvo.bench.training import bench_training, random_training_batch
from undeepvo.config import DEFAULT_SIZE, PRESETS, parse_size, resolve_config
from undeepvo.errors import ConfigError

__all__ = [
    "AOTI_VARIANT", "FAST_VARIANT", "INT8_VARIANT", "ONNX_VARIANT", "TARGETS", "TORCH_VARIANTS", "Timing", "bench_model", "bench_training", "count_flops",
    "format_bench_table", "machine_info", "matmul_peak_gflops", "parse_size", "peak_rss_mb",
    "random_training_batch", "run_bench", "seconds_per_call",
]
TRAIN_PRESETS = ("cpu", "paper")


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


def _engine_of(depth_net, pose_net, checkpoint):
    """The inference engine (fp32, as ``undeepvo infer`` runs by default) of the benchmarked networks:
    the checkpoint's, or random weights with the synthetic drive's camera as the training camera."""
    from undeepvo.inference.engine import InferenceEngine

    if checkpoint is not None:
        return InferenceEngine.from_checkpoint(checkpoint)
    return InferenceEngine(depth_net, pose_net, synthetic_drive_camera(tuple(depth_net.size)))


def _model_report(depth_net, pose_net, config: dict, source: dict, checkpoint, common: dict) -> dict:
    """:func:`bench_model` plus the model's description and the targets it meets."""
    report = bench_model(depth_net, pose_net, config=config, checkpoint=checkpoint, **common)
    report["model"] = {**source, "width": config["model"]["width"], "size": list(depth_net.size), "params": report.pop("params")}
    report["targets"] = targets_met(report)
    return report


def run_bench(preset: str = "paper", checkpoint=None, size=None, threads: int | None = None, quick: bool = False,
              batch: int = 8, compare: bool = True, train: bool = True, train_size=None, onnx: bool = True,
              train_presets=TRAIN_PRESETS, train_fast: bool = True, backends: bool = True,
              log=lambda message: None) -> dict:
    """The full benchmark (see the module docstring) as a JSON-ready dict.

    Args:
        preset: model to benchmark when no checkpoint is given ("paper" or "cpu"), random weights.
        checkpoint: benchmark this trained model instead (its own size).
        size: ``(W, H)``; default 416x128 without a checkpoint. threads: torch and ORT intra-op threads.
        quick: minimal iterations (for tests; numbers are rough). batch: the batched case.
        compare: also benchmark the other preset's width at the same size (the width is a choice).
        train: measure training speed of ``train_presets`` (``train_size`` overrides their size), eager
            and, with ``train_fast``, the compiled path (``quick``: the cpu preset, eager only).
        backends: time each pose back end's whole inference path (``refined_hz``; see
            :mod:`undeepvo.bench.backends`).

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
        size = DEFAULT_SIZE
    timing = Timing.quick() if quick else Timing()
    load_before = _load_average()
    log(f"bench: {threads} threads, load average {load_before}")

    depth_net, pose_net, config, source = _primary_model(preset, checkpoint, size)
    size = tuple(depth_net.size)

    peak_timing = Timing(warmup=1, repeats=2, min_repeat_s=0.0, max_iterations=1) if quick else None
    # Without bf16 kernels (AVX2) a 2048 bf16 product takes minutes; a smaller one shows the same rate.
    bf16_n = 2048 if native_bf16() else 256
    peaks = {"fp32": matmul_peak_gflops(2048, torch.float32, peak_timing), "bf16": matmul_peak_gflops(bf16_n, torch.bfloat16, peak_timing)}
    log(f"matmul peak: fp32 {peaks['fp32']:.0f} GFLOP/s (2048x2048), bf16 {peaks['bf16']:.0f} GFLOP/s ({bf16_n}x{bf16_n})")
    int8_peak = int8_matmul_peak_gops(1024, threads, peak_timing) if onnx else None
    if int8_peak is not None:
        peaks["int8"] = int8_peak
        log(f"int8 matmul peak (ONNX Runtime, 1024x1024): {int8_peak:.0f} GOP/s")
    onednn_peak = onednn_int8_peak_gops(1024, peak_timing)
    if onednn_peak is not None:
        peaks["int8_onednn"] = onednn_peak
        log(f"int8 matmul peak (oneDNN, the compiled int8 kernels; 1024x1024): {onednn_peak:.0f} GOP/s")
    common = dict(batch=batch, timing=timing, threads=threads, matmul_peaks=peaks, onnx=onnx, log=log)
    log(f"model: {source} width {config['model']['width']} at {size[0]}x{size[1]}")
    result = _model_report(depth_net, pose_net, config, source, checkpoint, common)
    if backends:
        engine = _engine_of(depth_net, pose_net, checkpoint)
        result.update(bench_backends(engine, size, frames=12 if quick else 40, warmup=3 if quick else 8, log=log))
    result["matmul_peak_gflops"] = peaks["fp32"]
    result["matmul_peak_gflops_bf16"] = peaks["bf16"]
    result["matmul_peak_gops_int8"] = peaks.get("int8")
    result["matmul_peak_gops_int8_onednn"] = peaks.get("int8_onednn")
    if compare:
        from undeepvo.models.factory import build_models

        other = "cpu" if config["model"]["width"] != PRESETS["cpu"]["model"]["width"] else "paper"
        other_config = resolve_config(other, overrides=[f"data.size=[{size[0]}, {size[1]}]"])
        other_depth, other_pose = build_models(other_config)
        log(f"comparison model: {other} preset width {other_config['model']['width']} at {size[0]}x{size[1]}")
        other_source = {"preset": other, "checkpoint": None}
        result["comparison"] = _model_report(other_depth, other_pose, other_config, other_source, None, common)
    if train:
        presets = ("cpu",) if quick else train_presets
        overrides = [] if train_size is None else [f"data.size=[{train_size[0]}, {train_size[1]}]"]
        result["training"] = {}
        for name in presets:
            train_config = resolve_config(name, overrides=overrides)
            log(f"training speed: {name} preset")
            result["training"][name] = bench_training(
                train_config, fast=train_fast and not quick, warmup=0 if quick else 1, repeats=1 if quick else 5, log=log,
            )
    result["machine"] = machine_info(threads)
    result["machine"]["load_average_before"] = load_before
    result["machine"]["load_average_after"] = _load_average()
    result["settings"] = {"quick": quick, "batch": batch, "timing": timing.__dict__, "threads": threads}
    return result


