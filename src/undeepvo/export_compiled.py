"""The compiled CPU path: both networks ahead-of-time compiled by TorchInductor (AOTInductor).

``undeepvo export --format aoti`` writes

* ``depth.pt2``: ``image (B, 3, H, W) -> depth (B, 1, H, W)`` metres, the finest scale;
* ``pose.pt2``: ``(frame_k, frame_k1) -> pose (B, 6)``, the vector of ``T_k_k1``;
* ``export.json`` with a ``"compiled"`` section: the arithmetic, and the torch version and CPU
  instruction set the packages were built for.

Each file is a package of a shared library and the weights, made by ``torch.export`` and
``torch._inductor.aoti_compile_and_package`` with *freezing* (the weights are constants, so
BatchNorm folds into the convolutions and oneDNN prepacks the convolution weights once). Loading
one (:class:`~undeepvo.inference.compiled.AotiModels`) compiles nothing: it is ``dlopen`` and the
weights. The library checks neither the shape nor the strides of its inputs: it reads them as
contiguous NCHW float32 (a permuted HWC image gives wrong poses, silently), which
:class:`~undeepvo.inference.compiled.AotiModels` guarantees. The shapes are static, batch 1 (larger batches run frame by frame): on 2 cores a package
with a dynamic batch dimension ran 22 % slower for depth and 18 % for pose at batch 1 (18.3 vs
23.6 Hz and 208 vs 255 Hz, paper preset, bf16), and was no faster per frame at batch 8.

Arithmetic: ``precision="auto"`` is bf16 where the CPU computes it natively (AMX or AVX512-BF16,
:func:`undeepvo.utils.precision.native_bf16`), else fp32. bf16 here means bf16 weights and
activations with the depth heads' conversion to metres in fp32 (``DepthNet.to_depth`` casts),
as under the autocast that ``undeepvo infer --precision bf16`` uses.

``precision="int8"``: every convolution of both networks but one runs on int8 data (oneDNN, VNNI
or AMX where the CPU has them), calibrated on frames (:func:`undeepvo.models.quantized.quantize_static`;
default: a short synthetic drive, as the ONNX fast path). The pose network's fully connected
layers stay fp32: quantised, they moved the rotation outputs by 19 % RMS on a trained checkpoint,
against 0.7-1.1 % with only the convolutions int8 (the mirror average of a small yaw is a small
difference of two larger branch outputs, and each branch brings its own rounding). Its first
convolution runs in bf16 (fp32 without native bf16): see :func:`quantized_networks`.

The packages run with :class:`~undeepvo.inference.compiled.AotiModels`, only with the torch that
built them and on a CPU with at least the instruction set they were built for (checked on load).
"""

from __future__ import annotations

import copy
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from undeepvo.errors import ConfigError, UndeepvoError
from undeepvo.inference.compiled import MAX_BATCH, cpu_capability, inductor

COMPILED_PRECISIONS = ("auto", "fp32", "bf16", "int8")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "int8": torch.float32}  # int8: float32 between the int8 layers
QUANTIZATION = {
    "method": "static", "format": "QDQ, lowered by TorchInductor to oneDNN int8 convolutions", "calibration": "minmax",
    "weights": "int8, per output channel, symmetric", "activations": "uint8, per tensor (each convolution's input)",
    "layers": "every convolution of both networks but the pose network's first (bf16 where native, else fp32)",
    "float32": "fully connected layers, activations, upsampling, depth heads' output",
}


class _CastDepth(nn.Module):
    """float32 images -> the finest depth (float32 metres), computed in ``dtype``."""

    def __init__(self, depth_net: nn.Module, dtype: torch.dtype):
        super().__init__()
        self.depth_net, self.dtype = depth_net, dtype

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.depth_net(image.to(self.dtype))[0].float()


class _CastPose(nn.Module):
    """float32 frame pairs -> float32 pose vectors, computed in ``dtype``."""

    def __init__(self, pose_net: nn.Module, dtype: torch.dtype):
        super().__init__()
        self.pose_net, self.dtype = pose_net, dtype

    def forward(self, frame_k: torch.Tensor, frame_k1: torch.Tensor) -> torch.Tensor:
        return self.pose_net(frame_k.to(self.dtype), frame_k1.to(self.dtype)).float()


def resolve_compiled_precision(precision: str) -> str:
    """``"auto"`` -> ``"bf16"`` on a CPU with native bf16, else ``"fp32"``; others are checked."""
    from undeepvo.utils.precision import native_bf16

    if precision not in COMPILED_PRECISIONS:
        raise ConfigError(f"--precision {precision!r}: the compiled export takes one of {', '.join(COMPILED_PRECISIONS)}")
    if precision == "auto":
        return "bf16" if native_bf16("cpu") else "fp32"
    return precision


def quantized_networks(depth_net: nn.Module, pose_net: nn.Module, frames_k: np.ndarray, frames_k1: np.ndarray):
    """The int8 QDQ copies of both networks, calibrated on the pairs ``(N, 3, H, W)`` float32 in [0, 1]
    (depth on every frame of both arrays, pose on the pairs), in batches of 4, and ``{layer: dtype
    name}`` of the convolutions left float (for the manifest)."""
    from undeepvo.models.quantized import first_convolution, quantize_static
    from undeepvo.utils.precision import native_bf16

    a, b = torch.from_numpy(np.ascontiguousarray(frames_k)), torch.from_numpy(np.ascontiguousarray(frames_k1))
    chunks = [slice(i, i + 4) for i in range(0, len(a), 4)]
    depth = quantize_static(depth_net, [(a[s],) for s in chunks] + [(b[s],) for s in chunks])
    # The pose network's first convolution reads the frame pair itself. Resized frames carry
    # detail finer than 1/255, and the pose lives in the small differences between the two
    # frames: with that input on uint8, rotations moved by 1.06 % RMS (trained cpu-preset
    # checkpoint, held-out 09); in bf16, 0.44 %, as with it in fp32 (bf16 has 8 significant bits
    # at every magnitude, uint8 8 bits over the whole range).
    first, bf16 = first_convolution(pose_net), native_bf16("cpu")
    pose = quantize_static(pose_net, [(a[s], b[s]) for s in chunks], keep_float=(first,),
                           float_dtype=torch.bfloat16 if bf16 else torch.float32)
    return depth, pose, {f"pose_net.{first}": "bf16" if bf16 else "fp32"}


def export_compiled(depth_net: nn.Module, pose_net: nn.Module, out_dir, precision: str = "auto", log=lambda message: None,
                    calibration: tuple | None = None) -> dict:
    """Compile both networks into ``out_dir/depth.pt2`` and ``out_dir/pose.pt2``.

    The networks are deep-copied (the caller's stay fp32 and untouched). Needs a C++ compiler, as
    ``torch.compile`` does on the CPU. ``calibration``: for ``precision="int8"``, ``(frames_k,
    frames_k1, description)`` as :func:`undeepvo.export_quantize.calibration_pairs` returns them
    (None: a short synthetic drive). Returns the manifest's ``"compiled"`` section: ``{"runtime",
    "precision", "torch", "cpu_capability", "max_batch", "freezing", "compile_seconds"}``, with
    int8 also ``"quantization"`` and ``"calibration"``.
    """
    aoti = inductor()
    if not hasattr(aoti, "aoti_compile_and_package"):
        raise UndeepvoError(f"torch {torch.__version__} cannot write AOTInductor packages (torch >= 2.6 can)")
    precision = resolve_compiled_precision(precision)
    dtype = DTYPES[precision]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    W, H = tuple(depth_net.size)
    generator = torch.Generator().manual_seed(0)
    # Two distinct example tensors: given the same tensor twice, torch.export records one input
    # used twice, and the package then computes the pose of (frame_k, frame_k) whatever it is given.
    frame_k, frame_k1 = (torch.rand(MAX_BATCH, 3, H, W, generator=generator) for _ in range(2))
    extra = {}
    if precision == "int8":
        if calibration is None:
            from undeepvo.export_quantize import load_calibration

            calibration = load_calibration(None, (W, H))
        log(f"calibrating the int8 ranges on {calibration[2]['pairs']} pairs of {calibration[2]['source']}")
        depth_copy, pose_copy, float_layers = quantized_networks(depth_net, pose_net, calibration[0], calibration[1])
        from undeepvo.models.quantized import WEIGHT_MAX

        extra = {"quantization": {**QUANTIZATION, "weight_codes": f"{-WEIGHT_MAX - 1} to {WEIGHT_MAX}", "float_convolutions": float_layers},
                 "calibration": calibration[2]}
    else:
        depth_copy, pose_copy = (copy.deepcopy(net).eval().to(dtype) for net in (depth_net, pose_net))
    jobs = (
        ("depth", _CastDepth(depth_copy, dtype), (frame_k,)),
        ("pose", _CastPose(pose_copy, dtype), (frame_k, frame_k1)),
    )
    seconds = {}
    for name, module, args in jobs:
        log(f"compiling the {name} network ({precision}, {W}x{H}; a minute or more on 2 cores)")
        start = time.perf_counter()
        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                program = torch.export.export(module.eval(), args)
                aoti.aoti_compile_and_package(program, package_path=str(out_dir / f"{name}.pt2"),
                                              inductor_configs={"freezing": True})
        except Exception as exc:  # the compiler's errors are many and deep; name the step and the cause
            raise UndeepvoError(f"compiling the {name} network failed ({type(exc).__name__}: {str(exc).splitlines()[0][:300]}); "
                                "AOTInductor needs a C++ compiler (gcc or clang) on PATH") from exc
        seconds[name] = round(time.perf_counter() - start, 1)
    return {
        "runtime": "aotinductor", "precision": precision, "torch": torch.__version__, "cpu_capability": cpu_capability(),
        "max_batch": MAX_BATCH, "freezing": True, "compile_seconds": seconds, **extra,
    }


def export_compiled_checkpoint(checkpoint, out_dir, precision: str = "auto", verify: bool = True, accuracy_sequence=None,
                               log=lambda message: None, calibration=None, calibration_frames: int | None = None) -> dict:
    """``undeepvo export --format aoti``: compile the networks of ``checkpoint`` into ``out_dir``.

    ``calibration`` (a sequence folder, image folder or video) and ``calibration_frames`` choose
    the frames that calibrate ``precision="int8"`` (default: 16 pairs of a short synthetic drive).

    With ``verify``, the manifest's ``"compiled"`` section gets ``"check"``: the agreement with the
    fp32 PyTorch networks on a short synthetic drive (:func:`undeepvo.inference.fast.agreement`);
    with ``accuracy_sequence``, ``"accuracy"``: :func:`undeepvo.evaluation.fast_path.accuracy_table`
    on that held-out sequence. Returns the manifest as written.
    """
    from undeepvo.evaluation.fast_path import accuracy_table
    from undeepvo.export import MANIFEST, build_manifest, compare_with_pytorch, write_manifest
    from undeepvo.export_quantize import load_calibration, synthetic_calibration_pairs
    from undeepvo.inference.engine import InferenceEngine
    from undeepvo.inference.fast import FastEngine, agreement

    engine = InferenceEngine.from_checkpoint(checkpoint)
    source = {"checkpoint": str(checkpoint), "step": engine.checkpoint_step, "width": engine.config["model"]["width"]}
    pairs = None
    if resolve_compiled_precision(precision) == "int8":
        pairs = load_calibration(calibration, engine.size, calibration_frames)
    compiled = export_compiled(engine.depth_net, engine.pose_net, out_dir, precision, log, calibration=pairs)
    manifest = build_manifest("aoti", engine.depth_net, engine.pose_net, engine.train_camera, source=source)
    manifest["input"]["batch"] = f"{compiled['max_batch']} a call, fixed (the runtime splits larger batches); width and height fixed"
    # The library reads its inputs as contiguous NCHW and checks neither shape nor strides.
    manifest["input"]["layout"] = "NCHW, contiguous (a channels-last view, e.g. a permuted HWC image, is read wrongly)"
    manifest["compiled"] = compiled
    path = Path(out_dir) / MANIFEST
    manifest = write_manifest(path, manifest)
    if verify or accuracy_sequence is not None:
        compiled_engine = FastEngine.from_dir(out_dir)
        if verify:
            manifest["check"] = compare_with_pytorch(compiled_engine.models, engine.depth_net, engine.pose_net)
            frames_k, frames_k1, described = synthetic_calibration_pairs(engine.size, 8)
            manifest["compiled"]["check"] = {"on": described["source"], **agreement(
                engine, compiled_engine, torch.from_numpy(frames_k), torch.from_numpy(frames_k1))}
        if accuracy_sequence is not None:
            table = accuracy_table(engine, compiled_engine, accuracy_sequence)
            manifest["compiled"]["accuracy"] = {**table, "fast_name": f"the compiled export ({compiled['precision']})"}
        manifest = write_manifest(path, manifest)
    return manifest
