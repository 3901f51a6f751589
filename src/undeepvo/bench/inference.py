"""Inference rates and cost of the networks: PyTorch variants, ONNX Runtime fp32 and the int8 fast path.

Variants (each at batch 1 and batched unless said otherwise):

* the PyTorch ones of :data:`TORCH_VARIANTS` (eager);
* ``aoti``: both networks compiled ahead of time by TorchInductor with frozen weights, as
  ``undeepvo export --format aoti`` writes them (bf16 where the CPU computes it natively, else
  fp32; :mod:`undeepvo.export_compiled`). Compiling takes a minute or more, so ``--quick`` skips it;
* ``aoti-int8``: the same with ``--precision int8`` (every convolution on int8 data in oneDNN,
  calibrated on a synthetic drive; :mod:`undeepvo.models.quantized`); skipped by ``--quick`` too;
* ``onnxruntime``: the fp32 export, one session per network with its own 2-thread pool (ORT's default setup);
* ``onnx-int8``: the fast path's int8 networks (:mod:`undeepvo.export_quantize`, calibrated on a
  synthetic drive) used one call at a time: the pose network's two mirror passes on the two
  cores at once, depth on a 2-thread session that does not spin;
* ``fast`` (batch 1 only): the same networks as ``Odometry.stream`` runs them, every session
  single-threaded and two frames in flight, one per core. ``full_hz`` is then the stream's
  throughput, ``depth_hz`` depth-only throughput, and ``latency_ms`` the time one frame takes
  (what a frame waits from capture to result).

:func:`measure_handoff` measures why two fp32 sessions with spinning pools, called in turn, are
slower together than alone (see :mod:`undeepvo.inference.onnx_runtime`).
"""

from __future__ import annotations

import copy
import statistics
import tempfile
import time

import torch

from undeepvo.bench.memory import best_settings_rss
from undeepvo.bench.report import fmt_number, rates_line
from undeepvo.bench.timing import Timing, random_frames, seconds_per_call
from undeepvo.errors import UndeepvoError
from undeepvo.utils.precision import autocast_context

# name -> (precision, channels_last)
TORCH_VARIANTS = {
    "fp32": ("fp32", False),
    "bf16": ("bf16", False),
    "channels_last": ("fp32", True),
    "channels_last+bf16": ("bf16", True),
}
ONNX_VARIANT = "onnxruntime"
INT8_VARIANT = "onnx-int8"
FAST_VARIANT = "fast"
AOTI_VARIANT = "aoti"
AOTI_INT8_VARIANT = "aoti-int8"
AOTI_PRECISIONS = {AOTI_VARIANT: "auto", AOTI_INT8_VARIANT: "int8"}  # variant -> --precision
STREAM_FRAMES_PER_WORKER = 4  # frames per timed stream call: the pipeline's fill and drain stay small


def native_bf16() -> bool:
    """Whether oneDNN has bf16 kernels for this CPU (AVX-512 or AMX). Elsewhere (AVX2) torch falls
    back to reference code: :func:`bf16_slowdown` measures how much slower that is than fp32."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return True


@torch.inference_mode()
def bf16_slowdown() -> float:
    """Time of a 3x3 convolution (32 -> 32 channels, 32x104) under bf16 autocast over its fp32 time."""
    x = torch.rand(1, 32, 32, 104)
    w = torch.rand(32, 32, 3, 3) * 0.1
    timing = Timing(warmup=1, repeats=3, min_repeat_s=0.0, max_iterations=1)
    fp32 = seconds_per_call(lambda: torch.nn.functional.conv2d(x, w, padding=1), timing)
    with autocast_context("bf16", "cpu"):
        bf16 = seconds_per_call(lambda: torch.nn.functional.conv2d(x, w, padding=1), timing)
    return bf16 / fp32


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
    with torch.inference_mode(), autocast_context(precision, "cpu"):
        return measure_rates(lambda: pose_net(frame_k, frame_k1), lambda: depth_net(frame_k1)[0], batch, timing)


def bench_onnx_variant(models, batch: int, timing: Timing) -> dict:
    """:func:`measure_rates` of exported models called one at a time (:class:`~undeepvo.export.OnnxModels`,
    :class:`~undeepvo.inference.onnx_runtime.FastModels` or :class:`~undeepvo.inference.compiled.AotiModels`)."""
    frame_k, frame_k1 = (x.numpy() for x in random_frames(batch, models.size))
    return measure_rates(lambda: models.pose(frame_k, frame_k1), lambda: models.depth(frame_k1), batch, timing)


def bench_fast_variant(models, timing: Timing) -> dict:
    """Batch-1 rates of :class:`~undeepvo.inference.onnx_runtime.FastModels` as a stream runs it:
    ``workers`` frames in flight (:meth:`~undeepvo.inference.onnx_runtime.FastModels.map_ordered`),
    each frame's pose and depth single-threaded. ``pose_hz`` is the one-pair call rate (its two
    mirror passes on two cores), ``depth_hz`` and ``full_hz`` stream throughputs, ``latency_ms``
    the time of one frame's pose + depth on one core."""
    frames = [x.numpy() for x in random_frames(2, models.size)]
    count = STREAM_FRAMES_PER_WORKER * models.workers

    def stream(with_pose: bool):
        pairs = ((frames[i % 2] if with_pose else None, frames[(i + 1) % 2]) for i in range(count))
        for _ in models.map_ordered(lambda pair: models.step(*pair), pairs):
            pass

    t_pose = seconds_per_call(lambda: models.pose(frames[0], frames[1]), timing)
    t_depth = seconds_per_call(lambda: stream(False), timing) / count
    t_full = seconds_per_call(lambda: stream(True), timing) / count
    t_latency = seconds_per_call(lambda: models.call_inline(models.step, frames[0], frames[1]), timing)
    return {
        "batch": 1, "pose_hz": 1 / t_pose, "depth_hz": 1 / t_depth, "full_hz": 1 / t_full,
        "pose_ms": 1e3 * t_pose, "depth_ms": 1e3 * t_depth, "full_ms": 1e3 * t_full, "latency_ms": 1e3 * t_latency,
        "workers": models.workers,
    }


def measure_handoff(onnx_paths, size, threads: int, timing: Timing) -> dict:
    """The fp32 ONNX sessions called in turn (pose, depth, pose, ...), with pools that spin (ORT's
    default) and with pools that sleep: the full step's rate against the rate implied by the
    separate ones (``1 / (t_pose + t_depth)``), and one depth call timed right after a pose call
    (``depth_after_pose_ms``: the pose pool's threads are still spinning) against one timed after
    a 20 ms pause (``depth_after_pause_ms``: they have gone to sleep). A ``full_over_implied``
    well below 1 and a slower depth after pose with spinning, and neither without, is the two
    pools' spin-waiting taking the cores from each other."""
    from undeepvo.export import OnnxModels

    frame_k, frame_k1 = (x.numpy() for x in random_frames(1, size))
    out = {}
    for name, spin in (("spin", True), ("no_spin", False)):
        models = OnnxModels(onnx_paths["pose"], onnx_paths["depth"], size, threads=threads, spin=spin)
        rates = bench_onnx_variant(models, 1, timing)
        implied = 1e3 / (rates["pose_ms"] + rates["depth_ms"])
        after = {}
        for key, before in (("depth_after_pose_ms", lambda models=models: models.pose(frame_k, frame_k1)), ("depth_after_pause_ms", lambda: time.sleep(0.02))):
            samples = []
            for _ in range(max(3, timing.repeats * 3)):
                before()
                start = time.perf_counter()
                models.depth(frame_k1)
                samples.append(time.perf_counter() - start)
            after[key] = 1e3 * statistics.median(samples)
        out[name] = {"pose_hz": rates["pose_hz"], "depth_hz": rates["depth_hz"], "full_hz": rates["full_hz"],
                     "implied_full_hz": implied, "full_over_implied": rates["full_hz"] / implied, **after}
        del models
    return out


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


def bench_variants(depth_net, pose_net, batches, timing: Timing, threads: int, export_dir=None, log=lambda message: None):
    """Rates of every variant at each batch size.

    The ONNX variant exports to ``export_dir`` (skipped when None or when onnx/onnxruntime are
    missing). Returns ``(variants, skipped, onnx_paths)``: a list of rate dicts (see
    :func:`measure_rates`) with ``variant``, ``backend``, ``precision``, ``channels_last``; a dict
    of skipped variant -> reason; and the exported files (or None).
    """
    variants, skipped = [], {}
    if not native_bf16():
        # Minutes per call for the paper-size networks: the reference kernels run at ~1 GFLOP/s.
        reason = f"no bf16 kernels for this CPU (AVX2): a bf16 convolution ran {bf16_slowdown():.0f}x slower than fp32"
        skipped.update({name: reason for name, (precision, _) in TORCH_VARIANTS.items() if precision == "bf16"})
    for name, (precision, channels_last) in TORCH_VARIANTS.items():
        if name in skipped:
            continue
        for b in batches:
            rates = bench_torch_variant(depth_net, pose_net, b, precision, channels_last, timing)
            variants.append({"variant": name, "backend": "torch", "precision": precision, "channels_last": channels_last, **rates})
            log(rates_line(variants[-1]))
    if export_dir is None:
        return variants, skipped, None
    compiled_paths = {}
    for variant in AOTI_PRECISIONS:
        if timing.max_iterations <= 1:
            skipped[variant] = "--quick: compiling the networks takes minutes"
            continue
        try:
            aoti = bench_aoti_variant(depth_net, pose_net, batches, timing, export_dir, log, variant)
        except UndeepvoError as exc:
            skipped[variant] = str(exc)
            continue
        variants.extend(aoti["variants"])
        compiled_paths[variant] = aoti["paths"]
    try:
        from undeepvo.export import OnnxModels, export_onnx

        onnx_paths = export_onnx(depth_net, pose_net, export_dir)
        models = OnnxModels(onnx_paths["pose"], onnx_paths["depth"], depth_net.size, threads=threads)
    except (ImportError, UndeepvoError) as exc:
        skipped[ONNX_VARIANT] = f"{type(exc).__name__}: {exc}"
        return variants, skipped, None
    onnx_paths.update(compiled_paths)
    for b in batches:
        rates = bench_onnx_variant(models, b, timing)
        variants.append({"variant": ONNX_VARIANT, "backend": "onnxruntime", "precision": "fp32", "channels_last": False, **rates})
        log(rates_line(variants[-1]))
    del models
    try:
        fast = export_fast_models(depth_net, pose_net, export_dir, threads, quick=timing.max_iterations <= 1, log=log)
    except (ImportError, UndeepvoError) as exc:
        skipped[FAST_VARIANT] = f"{type(exc).__name__}: {exc}"
        return variants, skipped, onnx_paths
    onnx_paths["fast"] = fast["paths"]
    for b in batches:
        rates = bench_onnx_variant(fast["models"], b, timing)
        variants.append({"variant": INT8_VARIANT, "backend": "onnxruntime", "precision": "int8", "channels_last": False, **rates})
        log(rates_line(variants[-1]))
    variants.append({"variant": FAST_VARIANT, "backend": "onnxruntime", "precision": "int8", "channels_last": False,
                     **bench_fast_variant(fast["models"], timing)})
    log(rates_line(variants[-1]) + f", latency {variants[-1]['latency_ms']:.1f} ms")
    fast["models"].close()
    return variants, skipped, onnx_paths


def bench_aoti_variant(depth_net, pose_net, batches, timing: Timing, export_dir, log=lambda message: None,
                       variant: str = AOTI_VARIANT) -> dict:
    """Compile both networks as ``undeepvo export --format aoti`` does, at the precision of
    ``variant`` (:data:`AOTI_PRECISIONS`; into ``export_dir/<variant>``), and time them at each batch
    size. Returns ``{"variants": [rate dicts], "paths": {"pose", "depth"}, "compiled": the manifest
    section}``; raises :class:`UndeepvoError` when compiling fails."""
    from pathlib import Path

    from undeepvo.export_compiled import export_compiled
    from undeepvo.inference.compiled import AotiModels

    folder = Path(export_dir) / variant
    compiled = export_compiled(depth_net, pose_net, folder, AOTI_PRECISIONS[variant], log=lambda message: log(f"{variant}: {message}"))
    log(f"{variant}: compiled in {sum(compiled['compile_seconds'].values()):.0f} s ({compiled['precision']})")
    paths = {"pose": str(folder / "pose.pt2"), "depth": str(folder / "depth.pt2")}
    models = AotiModels(paths["pose"], paths["depth"], depth_net.size, {"compiled": compiled})
    variants = []
    for b in batches:
        rates = bench_onnx_variant(models, b, timing)
        variants.append({"variant": variant, "backend": "aoti", "precision": compiled["precision"], "channels_last": False,
                         "compile_seconds": compiled["compile_seconds"], **rates})
        log(rates_line(variants[-1]))
    return {"variants": variants, "paths": paths, "compiled": compiled}


def export_fast_models(depth_net, pose_net, export_dir, workers: int, quick: bool = False, log=lambda message: None) -> dict:
    """The fast path's int8 files of the networks in ``export_dir`` (calibrated on a synthetic drive
    at their size; 2 pairs with ``quick``, else the export's default) and their
    :class:`~undeepvo.inference.onnx_runtime.FastModels` on ``workers`` threads.

    Returns ``{"models", "paths": {"pose", "depth", "mirror_signs", "workers"}, "manifest"}``.
    """
    from pathlib import Path

    from undeepvo.export_quantize import DEFAULT_CALIBRATION_PAIRS, export_fast, synthetic_calibration_pairs
    from undeepvo.inference.onnx_runtime import FastModels

    size = tuple(depth_net.size)
    log(f"fast path: calibrating int8 on a synthetic drive at {size[0]}x{size[1]}")
    frames_k, frames_k1, described = synthetic_calibration_pairs(size, 2 if quick else DEFAULT_CALIBRATION_PAIRS)
    section = export_fast(depth_net, pose_net, export_dir, frames_k, frames_k1, calibration=described)
    paths = {"pose": str(Path(export_dir) / section["files"]["pose"]), "depth": str(Path(export_dir) / section["files"]["depth"]),
             "mirror_signs": section["pose"]["mirror_signs"], "workers": int(workers)}
    models = FastModels(paths["pose"], paths["depth"], size, paths["mirror_signs"], workers=workers)
    return {"models": models, "paths": paths, "manifest": section}


def int8_matmul_peak_gops(n: int = 1024, threads: int = 1, timing: Timing | None = None) -> float | None:
    """Achieved GOP/s of ONNX Runtime's uint8 x int8 ``(n, n) @ (n, n)`` (``MatMulInteger``): the
    practical peak of the kernels the int8 networks run on. None without onnx / onnxruntime."""
    try:
        import numpy as np
        import onnx
        from onnx import TensorProto, helper

        from undeepvo.inference.onnx_runtime import import_onnxruntime

        ort = import_onnxruntime()
    except (ImportError, UndeepvoError):
        return None
    rng = np.random.default_rng(0)
    weights = helper.make_tensor("B", TensorProto.INT8, [n, n], rng.integers(-64, 64, (n, n)).astype(np.int8).tobytes(), raw=True)
    graph = helper.make_graph(
        [helper.make_node("MatMulInteger", ["A", "B"], ["Y"])], "int8_peak",
        [helper.make_tensor_value_info("A", TensorProto.UINT8, [n, n])], [helper.make_tensor_value_info("Y", TensorProto.INT32, [n, n])],
        [weights],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = min(model.ir_version, onnx.IR_VERSION, 8)
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    a = rng.integers(0, 256, (n, n)).astype(np.uint8)
    seconds = seconds_per_call(lambda: session.run(None, {"A": a}), timing or Timing(warmup=2, repeats=5, min_repeat_s=0.3))
    return 2.0 * n**3 / seconds / 1e9


def bench_model(depth_net, pose_net, *, config: dict, checkpoint=None, batch: int = 8, timing: Timing, threads: int, matmul_peaks: dict, onnx: bool = True, log=lambda message: None) -> dict:
    """Every variant of one pair of networks, their cost, and the peak RSS of the best settings.

    Returns a dict with ``pose_hz``, ``depth_hz``, ``full_hz``, ``peak_rss_mb`` (best setting,
    batch 1), ``best_variant``, ``variants`` (list of rate dicts), ``gflop_per_frame``, ``gflops``
    (achieved GFLOP/s per network at the best setting), ``peak_fraction`` (of the matmul peak of
    the best setting's precision), ``ceiling_hz`` (pose, depth and full rates at 100 % of the
    fastest peak in ``matmul_peaks``, named by ``ceiling_of``), ``peak_rss_mb_by_variant``,
    ``skipped``, ``params``.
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
        handoff = measure_handoff(onnx_paths, size, threads, timing) if onnx_paths is not None else None
    log("peak RSS of an inference-only process: " + ", ".join(f"{k} {fmt_number(v, 0)} MiB" for k, v in rss.items()))
    best = max((v for v in variants if v["batch"] == 1), key=lambda v: v["full_hz"])
    flops = count_flops(depth_net, pose_net)
    # The compiled int8 kernels are oneDNN's, the ONNX int8 ones ONNX Runtime's: each has its own peak.
    peak_name = "int8_onednn" if best["backend"] == "aoti" and best["precision"] == "int8" else best["precision"]
    peak_name = peak_name if peak_name in matmul_peaks else "fp32"
    achieved = {net: flops[net] * best[f"{net}_hz"] / 1e9 for net in ("pose", "depth", "full")}
    # The arithmetic ceiling: each rate at 100 % of the fastest peak measured in this run, of any
    # precision. Computing every multiply-add of the model, no setting can exceed it on this CPU
    # (a large matrix product is the best case of these kernels), so a target above it is out of
    # reach here, not merely unmet.
    fastest = max(matmul_peaks, key=matmul_peaks.get)
    ceiling = {net: matmul_peaks[fastest] * 1e9 / flops[net] for net in ("pose", "depth", "full")}
    return {
        "pose_hz": best["pose_hz"], "depth_hz": best["depth_hz"], "full_hz": best["full_hz"],
        "peak_rss_mb": rss[best["variant"]],
        "best_variant": best["variant"],
        "variants": variants,
        "skipped": skipped,
        "gflop_per_frame": {net: value / 1e9 for net, value in flops.items()},
        "gflops": achieved,
        "peak_fraction": {net: value / matmul_peaks[peak_name] for net, value in achieved.items()},
        "peak_fraction_of": peak_key(peak_name),
        "ceiling_hz": ceiling,
        "ceiling_of": peak_key(fastest),
        "peak_rss_mb_by_variant": rss,
        "onnx_handoff": handoff,
        "params": {"pose": _count(pose_net), "depth": _count(depth_net)},
    }


def peak_key(name: str) -> str:
    """The top-level JSON key of the matmul peak ``name`` ("fp32", "bf16", "int8", "int8_onednn")."""
    return {"fp32": "matmul_peak_gflops", "bf16": "matmul_peak_gflops_bf16"}.get(name, f"matmul_peak_gops_{name}")


def _count(module) -> int:
    return sum(p.numel() for p in module.parameters())
