"""Peak RSS of inference-only processes (see :mod:`undeepvo.bench.probe`)."""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from undeepvo.errors import UndeepvoError

PROBE = Path(__file__).with_name("probe.py")


def run_probe(spec: dict, timeout_s: float = 300.0) -> dict | None:
    """What a fresh probe process running ``spec`` reports: ``{"peak_kib", "source", "torch_loaded"}``;
    None where the platform offers neither /proc nor ``resource`` (Windows)."""
    done = subprocess.run(
        [sys.executable, str(PROBE), json.dumps(spec)], capture_output=True, text=True, timeout=timeout_s,
    )
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()[-1:] or ["no output"]
        if "No module named 'resource'" in tail[0]:
            return None
        raise UndeepvoError(f"memory probe process failed (exit {done.returncode}): {tail[0][:300]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def peak_rss_mb(spec: dict, timeout_s: float = 300.0) -> float | None:
    """Peak resident memory (MiB) of a fresh probe process running ``spec`` (see :func:`run_probe`)."""
    report = run_probe(spec, timeout_s)
    return None if report is None else report["peak_kib"] / 1024


def best_settings_rss(variants, onnx_paths, *, config: dict, checkpoint, size, threads: int, iterations: int) -> dict:
    """Peak RSS (MiB) of inference-only processes for the fastest eager PyTorch variant at batch 1
    and, when exported, for the compiled (AOTInductor) packages, ONNX Runtime (fp32) and the int8
    fast path (called one at a time, and as a stream): ``{variant name: MiB}``."""
    from undeepvo.bench.inference import AOTI_PRECISIONS, FAST_VARIANT, INT8_VARIANT, ONNX_VARIANT

    best_torch = max((v for v in variants if v["batch"] == 1 and v["backend"] == "torch"), key=lambda v: v["full_hz"])
    torch_spec = {
        "backend": "torch", "threads": threads, "checkpoint": str(checkpoint) if checkpoint else None, "config": config,
        "size": list(size), "precision": best_torch["precision"], "channels_last": best_torch["channels_last"],
        "iterations": iterations,
    }
    specs = {best_torch["variant"]: torch_spec}
    if onnx_paths is not None:
        specs[ONNX_VARIANT] = {"backend": "onnxruntime", "threads": threads, "pose": str(onnx_paths["pose"]),
                               "depth": str(onnx_paths["depth"]), "size": list(size), "iterations": iterations}
    for variant in AOTI_PRECISIONS:
        aoti = (onnx_paths or {}).get(variant)
        if aoti is not None:
            specs[variant] = {"backend": "aoti", "threads": threads, **aoti, "size": list(size), "iterations": iterations}
    fast = (onnx_paths or {}).get("fast")
    if fast is not None:
        for variant, mode in ((INT8_VARIANT, "calls"), (FAST_VARIANT, "stream")):
            specs[variant] = {"backend": "fast", "mode": mode, **fast, "size": list(size), "iterations": iterations}
    # Two probes at a time: each reads its own high-water mark, and most of a probe is imports.
    with ThreadPoolExecutor(max_workers=2) as pool:
        peaks = dict(zip(specs, pool.map(peak_rss_mb, specs.values())))
    return peaks
