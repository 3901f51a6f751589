"""Each lever of the paper-size model's CPU fast path, measured on its own (issue 14).

    python benchmarks/fast_inference_levers.py --preset paper --json levers.json

Random weights (speed does not depend on them; int8 ranges are calibrated on a synthetic drive).
Two kinds of numbers:

* ``cpu_ms``: CPU time of one single-threaded call (``time.thread_time``), the median of a few.
  It is what a call costs a core, and it hardly moves when other processes share the machine,
  so levers that change the work (graph optimisation, int8, ELU rewrite, pruning) are compared by it;
* ``hz`` / ``wall_ms``: wall-clock rates with both cores, for the levers that change how the
  cores are used (threads, spinning, overlap). On a loaded machine these are only comparable
  within one run; the load average is recorded before and after.

Levers: ORT graph optimisation level; static int8 (depth, and the pose network for comparison);
the exact ELU rewrite; pruning the decoder's unused scales; bf16 (oneDNN, needs AVX-512/AMX);
threads (1 or 2 intra-op, spinning or not, sequential or parallel execution mode); overlap
(one call at a time on both cores against two frames in flight, one per core); and the pose +
depth handoff gap of two spinning session pools (:func:`undeepvo.bench.inference.measure_handoff`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from undeepvo.bench.inference import bf16_slowdown, measure_handoff, native_bf16
from undeepvo.bench.timing import Timing, seconds_per_call
from undeepvo.config import parse_size, resolve_config
from undeepvo.export import FinestDepth, export_module, export_onnx
from undeepvo.export_quantize import export_fast, quantize_network, synthetic_calibration_pairs
from undeepvo.inference.onnx_runtime import FastModels, import_onnxruntime
from undeepvo.models.factory import build_models


def cpu_ms(fn, calls: int) -> float:
    """Median single-call CPU time (ms) of ``fn`` on this thread, after one warm-up call."""
    fn()
    samples = []
    for _ in range(calls):
        start = time.thread_time()
        fn()
        samples.append(time.thread_time() - start)
    return 1e3 * statistics.median(samples)


def session(path, threads: int = 1, level: str = "ALL", spin: bool = True, parallel: bool = False):
    ort = import_onnxruntime()
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 2 if parallel else 1
    options.execution_mode = ort.ExecutionMode.ORT_PARALLEL if parallel else ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, {"DISABLE": "ORT_DISABLE_ALL"}.get(level, f"ORT_ENABLE_{level}"))
    if not spin:
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def feeds(s, frames):
    names = [i.name for i in s.get_inputs()]
    return dict(zip(names, frames[: len(names)]))


class AllScales(torch.nn.Module):
    """The depth network with its four training scales as outputs (what pruning removes)."""

    def __init__(self, depth_net):
        super().__init__()
        self.depth_net = depth_net

    def forward(self, image):
        return tuple(self.depth_net(image))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=("paper", "cpu"), default="paper")
    parser.add_argument("--size", default="416x128", help="WxH (default 416x128)")
    parser.add_argument("--calls", type=int, default=5, help="timed calls per CPU-time measurement (default 5)")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    W, H = parse_size(args.size)
    torch.manual_seed(0)
    config = resolve_config(args.preset, overrides=[f"data.size=[{W}, {H}]"])
    depth_net, pose_net = build_models(config)
    depth_net.eval()
    pose_net.eval()
    rng = np.random.default_rng(0)
    frames = [rng.random((1, 3, H, W), dtype=np.float32) for _ in range(2)]
    timing = Timing(warmup=2, repeats=5, min_repeat_s=0.3)
    out = {"preset": args.preset, "size": [W, H], "load_average_before": os.getloadavg(),
           "cpu_flags": sorted({f for f in Path("/proc/cpuinfo").read_text().split() if f.startswith(("avx512", "amx", "avx_vnni", "avx2"))})}

    def log(key, value):
        out[key] = value
        print(f"{key}: {json.dumps(value)}", flush=True)

    with tempfile.TemporaryDirectory(prefix="undeepvo-levers-") as tmp:
        tmp = Path(tmp)
        paths = export_onnx(depth_net, pose_net, tmp)
        frames_k, frames_k1, described = synthetic_calibration_pairs((W, H), 8)
        fast = export_fast(depth_net, pose_net, tmp / "fast", frames_k, frames_k1, calibration=described)
        fast_int8_pose = export_fast(depth_net, pose_net, tmp / "fast_pose_int8", frames_k, frames_k1, quantize_pose=True)
        depth_int8 = tmp / "fast" / fast["files"]["depth"]

        # 1. ONNX Runtime graph optimisation (fp32, one thread).
        log("graph_optimisation_cpu_ms", {
            level: {net: cpu_ms(lambda s=session(paths[net], 1, level): s.run(None, feeds(s, frames)), args.calls)
                    for net in ("pose", "depth")}
            for level in ("DISABLE", "BASIC", "EXTENDED", "ALL")
        })

        # 2. Static int8 and the ELU rewrite (one thread).
        no_rewrite = tmp / "depth_int8_plain_elu.onnx"
        import undeepvo.export_quantize as quantize

        original = quantize.rewrite_elu
        quantize.rewrite_elu = lambda model: 0
        try:
            fp32_depth = tmp / "finest.onnx"
            export_module(FinestDepth(depth_net), (torch.from_numpy(frames[0]),), fp32_depth, ["image"], ["depth"])
            quantize_network(fp32_depth, no_rewrite, [{"image": frames_k[:4]}, {"image": frames_k[4:]}])
        finally:
            quantize.rewrite_elu = original
        sessions = {
            "depth fp32": session(paths["depth"]), "depth int8 (plain Elu)": session(no_rewrite), "depth int8": session(depth_int8),
            "pose fp32 (both mirror passes)": session(paths["pose"]),
            "pose int8 (both mirror passes, as one batch)": session(tmp / "fast_pose_int8" / fast_int8_pose["files"]["pose"]),
        }
        two = [np.concatenate([f, f[..., ::-1]]) for f in frames]  # the int8 branch takes both passes as a batch of 2
        log("int8_cpu_ms", {name: cpu_ms(lambda s=s, x=(two if "int8 (both" in name else frames): s.run(None, feeds(s, x)), args.calls)
                            for name, s in sessions.items()})

        # 3. Pruning the unused scales: the export of all four scales against the finest only.
        all_scales = tmp / "all_scales.onnx"
        export_module(AllScales(depth_net), (torch.from_numpy(frames[0]),), all_scales, ["image"], [f"depth_{s}" for s in range(4)])
        log("pruning_cpu_ms", {name: cpu_ms(lambda s=session(p): s.run(None, feeds(s, frames)), args.calls)
                               for name, p in (("all 4 scales", all_scales), ("finest only (the export)", paths["depth"]))})

        # 4. bf16 through oneDNN: only with AVX-512 / AMX kernels.
        bf16 = {"native_bf16_kernels": native_bf16(), "bf16_conv_slowdown": bf16_slowdown()}
        if bf16["native_bf16_kernels"]:
            x = torch.from_numpy(frames[0])
            with torch.inference_mode():
                bf16["depth_fp32_cpu_ms"] = cpu_ms(lambda: depth_net(x), args.calls)
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    bf16["depth_bf16_cpu_ms"] = cpu_ms(lambda: depth_net(x), args.calls)
        log("bf16", bf16)

        # 5. Threads and execution mode (fp32, wall clock, both cores, pose then depth in turn).
        threads = {}
        for name, kw in (("1 thread", dict(threads=1)), ("2 threads, spinning", dict(threads=2)),
                         ("2 threads, not spinning", dict(threads=2, spin=False)),
                         ("2 threads, parallel execution mode", dict(threads=2, parallel=True))):
            pose_s, depth_s = session(paths["pose"], **kw), session(paths["depth"], **kw)
            t = seconds_per_call(lambda: (pose_s.run(None, feeds(pose_s, frames)), depth_s.run(None, feeds(depth_s, frames))), timing)
            threads[name] = {"full_hz": 1 / t}
        log("threads_fp32_full_hz", threads)

        # 6. Overlap: the fast path one call at a time (both cores per call) against a stream (a frame per core).
        models = FastModels(tmp / "fast" / fast["files"]["pose"], depth_int8, (W, H), fast["pose"]["mirror_signs"], workers=2)
        count = 8

        def stream():
            for _ in models.map_ordered(lambda pair: models.step(*pair), ((frames[0], frames[1]),) * count):
                pass

        calls = seconds_per_call(lambda: models.step(frames[0], frames[1]), timing)
        streamed = seconds_per_call(stream, timing) / count
        log("overlap", {"pose_hz (mirror passes on two cores)": 1 / seconds_per_call(lambda: models.pose(*frames), timing),
                        "one call at a time: full_hz": 1 / calls, "two frames in flight: full_hz": 1 / streamed,
                        "latency_ms (one frame on one core)": 1e3 * seconds_per_call(lambda: models.call_inline(models.step, *frames), timing)})
        models.close()

        # 7. The handoff gap of two spinning pools (the old 34.5 Hz), this preset and the cpu preset.
        log("handoff", {args.preset: measure_handoff(paths, (W, H), 2, timing)})
        if args.preset != "cpu":
            cpu_depth, cpu_pose = build_models(resolve_config("cpu", overrides=[f"data.size=[{W}, {H}]"]))
            cpu_paths = export_onnx(cpu_depth, cpu_pose, tmp / "cpu")
            out["handoff"]["cpu"] = measure_handoff(cpu_paths, (W, H), 2, timing)
            print(f"handoff (cpu preset): {json.dumps(out['handoff']['cpu'])}")
    out["load_average_after"] = os.getloadavg()
    print(f"load average {out['load_average_before']} -> {out['load_average_after']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
