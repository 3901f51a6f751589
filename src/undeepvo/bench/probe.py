"""Peak memory of an inference-only process: this file runs as ``python probe.py SPEC_JSON``.

It is started as a script (not ``-m``), so that no package ``__init__`` runs: the process imports
what a real deployment would and nothing else (for ONNX Runtime, only onnxruntime and NumPy; for
PyTorch, torch and the networks). It prints ``{"peak_kib": ..., "source": ..., "torch_loaded": ...}``.

The peak is the kernel's high-water mark of this process's own memory map (VmHWM). The
``ru_maxrss`` of ``getrusage(RUSAGE_SELF)`` is NOT usable: Linux carries it over fork + exec, so a
child of a large process reports at least the parent's RSS (measured: a 10 MB child of a 425 MB
parent reads 425 MB). ``ru_maxrss`` is only the fallback where /proc does not exist.

Spec keys: ``backend`` ("none": a bare interpreter, "torch", "onnxruntime", "aoti" or "fast"), ``threads``,
``size`` ``[W, H]``, ``iterations``; for torch ``checkpoint`` or ``config``, ``precision``,
``channels_last``; for onnxruntime and aoti (the compiled packages of ``undeepvo export --format
aoti``) the ``pose`` and ``depth`` model files; for fast (the int8
fast path, :class:`undeepvo.inference.onnx_runtime.FastModels`, which imports neither torch nor
the package's torch modules) also ``mirror_signs``, ``workers`` and ``mode`` ("calls": pose and
depth one call at a time; "stream": frames in flight, as ``Odometry.stream``).
"""

from __future__ import annotations

import json
import sys


def peak_kib() -> tuple[float, str]:
    """``(peak resident memory in KiB, where it was read)`` of this process."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]), "VmHWM"
    except OSError:
        pass
    import resource

    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return (maxrss / 1024 if sys.platform == "darwin" else maxrss), "ru_maxrss"


def run_torch(spec: dict) -> None:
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
    from undeepvo.utils.precision import autocast_context

    with torch.inference_mode(), autocast_context(spec["precision"], "cpu"):
        for _ in range(spec["iterations"]):
            pose_net(frame_k, frame_k1)
            depth_net(frame_k1)


def run_onnxruntime(spec: dict) -> None:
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


def run_fast(spec: dict) -> None:
    import numpy as np

    from undeepvo.inference.onnx_runtime import FastModels

    models = FastModels(spec["pose"], spec["depth"], spec["size"], spec["mirror_signs"], workers=spec["workers"])
    W, H = spec["size"]
    rng = np.random.default_rng(0)
    frames = [rng.random((1, 3, H, W), dtype=np.float32) for _ in range(2)]
    pairs = [(frames[i % 2], frames[(i + 1) % 2]) for i in range(spec["iterations"] * models.workers)]
    if spec["mode"] == "stream":
        for _ in models.map_ordered(lambda pair: models.step(*pair), pairs):
            pass
    else:
        for pair in pairs:
            models.step(*pair)
    models.close()


def run_aoti(spec: dict) -> None:
    import numpy as np
    import torch

    from undeepvo.inference.compiled import AotiModels

    torch.set_num_threads(spec["threads"])
    models = AotiModels(spec["pose"], spec["depth"], spec["size"])  # as infer and Odometry load them
    W, H = spec["size"]
    rng = np.random.default_rng(0)
    frame_k = rng.random((1, 3, H, W), dtype=np.float32)
    frame_k1 = rng.random((1, 3, H, W), dtype=np.float32)
    for _ in range(spec["iterations"]):
        models.pose(frame_k, frame_k1)
        models.depth(frame_k1)


BACKENDS = {"none": lambda spec: None, "torch": run_torch, "onnxruntime": run_onnxruntime, "fast": run_fast, "aoti": run_aoti}


def main(argv: list[str]) -> int:
    spec = json.loads(argv[0])
    BACKENDS[spec["backend"]](spec)
    peak, source = peak_kib()
    print(json.dumps({"peak_kib": peak, "source": source, "torch_loaded": "torch" in sys.modules}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
