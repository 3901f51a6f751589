"""The fast path's files: static int8 quantisation of the depth network, calibrated on frames.

:func:`export_fast` writes, beside the fp32 export of :mod:`undeepvo.export`,

* ``depth_int8.onnx``: ``image (B, 3, H, W) -> depth (B, 1, H, W)`` metres, the finest scale, int8;
* ``pose_branch.onnx``: ``(frame_k, frame_k1) -> pose (B, 6)`` in fp32 (``pose_branch_int8.onnx``
  with ``quantize_pose``). For a mirror-equivariant pose network this is **one branch**, the
  plain network ``f``; the runtime forms ``(f(a, b) + S f(flip a, flip b)) / 2``
  (:func:`undeepvo.inference.onnx_runtime.mirror_average`, ``S`` in the manifest), so that the
  two passes can run on two cores at once.

Why the pose network stays fp32: it is 5 % of the arithmetic (0.67 of 12.8 GFLOP a frame at
416x128) and int8 made it only ~20 % faster, while its outputs moved several times the 1 %
tolerance: the mirror average of a pose with little yaw is a small difference of two larger
branch outputs, and each branch brings its own quantisation error (measured: 65 % relative RMS
rotation difference on a trained checkpoint, 1.4 % translation).

What is quantised in the depth network (ONNX Runtime's QDQ format, static, min/max calibration):

* convolutions: weights int8 per output channel, 7-bit (``reduce_range``: the AVX2 int8 kernels
  add pairs of u8 x s8 products in int16, which saturates with full 8-bit weights);
  activations uint8, per tensor;
* the decoder's concatenations and nearest / bilinear upsamplings (on uint8 data).

What stays float: the depth heads (one output channel each: ``depth = min * (max/min) **
sigmoid(logit)`` would turn one uint8 step of the logit into several percent of depth; they are
0.2 % of the arithmetic); the ELUs, computed between a dequantise and a quantise and rewritten
exactly as ``max(x, exp(min(x, 0)) - 1)``, which ONNX Runtime evaluates about twice as fast as
its ``Elu`` (:func:`rewrite_elu`); the input normalisation.

The coarser depth scales cannot be pruned: each feeds the next finer decoder level. What only
training needs, their conversion to metres, is already absent from the export
(:class:`undeepvo.export.FinestDepth`).

Calibration frames: consecutive pairs of a sequence (:func:`calibration_pairs`), by default a
short drive of the synthetic world rendered at the network size (:func:`synthetic_calibration_pairs`).
"""

from __future__ import annotations

import copy
import tempfile
from pathlib import Path

import numpy as np

from undeepvo.errors import ConfigError, DataError, UndeepvoError

QUANTIZED_OPS = ("Conv", "Gemm", "MatMul", "Concat", "Resize")
FLOAT_OUTPUT_CHANNELS = 3  # layers with at most this many outputs stay float (depth and pose heads)
DEFAULT_CALIBRATION_PAIRS = 16
CALIBRATION_BATCH = 4  # frames per calibration run (the ranges are min/max over all of them)
SYNTHETIC_CALIBRATION = {"sequence": "00", "seed": 0}  # a training drive of the synthetic world
QUANTIZATION = {
    "networks": "depth (pose: fp32 unless quantize_pose)", "method": "static", "format": "QDQ", "calibration": "minmax", "weights": "int8, per output channel, 7-bit (reduce_range)",
    "activations": "uint8, per tensor", "ops": list(QUANTIZED_OPS),
}


def _import_quantization():
    try:
        import onnx
        from onnxruntime import quantization
    except ImportError:
        raise UndeepvoError("the fast path needs onnx and onnxruntime: pip install 'undeepvo[export]'") from None
    return onnx, quantization


# -- graph rewrites ------------------------------------------------------------------------------


def rewrite_elu(model) -> int:
    """Replace every ``Elu`` (alpha 1) of the ONNX ``model`` in place by the exact equivalent
    ``Max(x, Exp(Min(x, 0)) - 1)``; returns how many were replaced.

    Exact because ``exp(x) - 1 >= x`` with equality only at 0: for ``x > 0`` the max is ``x``
    (``exp(0) - 1 = 0``), otherwise ``exp(x) - 1``. ONNX Runtime's ``Exp`` is vectorised and its
    ``Elu`` is not: measured 2.2 vs 3.8 ms for 1.7 M values on one core.
    """
    onnx, _ = _import_quantization()
    from onnx import helper, numpy_helper

    graph = model.graph
    zero, one = "undeepvo_elu_zero", "undeepvo_elu_one"
    nodes, replaced = [], 0
    for node in graph.node:
        if node.op_type != "Elu":
            nodes.append(node)
            continue
        alpha = next((a.f for a in node.attribute if a.name == "alpha"), 1.0)
        if abs(alpha - 1.0) > 1e-7:
            nodes.append(node)  # the rewrite holds for alpha 1 only
            continue
        x, y, p = node.input[0], node.output[0], f"{node.name or node.output[0]}_elu"
        nodes += [
            helper.make_node("Min", [x, zero], [p + "_neg"], name=p + "_min"),
            helper.make_node("Exp", [p + "_neg"], [p + "_exp"], name=p + "_exp"),
            helper.make_node("Sub", [p + "_exp", one], [p + "_expm1"], name=p + "_sub"),
            helper.make_node("Max", [x, p + "_expm1"], [y], name=p + "_max"),
        ]
        replaced += 1
    if replaced:
        graph.initializer.extend([numpy_helper.from_array(np.array(0.0, np.float32), zero),
                                  numpy_helper.from_array(np.array(1.0, np.float32), one)])
        del graph.node[:]
        graph.node.extend(nodes)
    return replaced


def float_layers(model) -> list[str]:
    """Names of the ``Conv`` / ``Gemm`` nodes of ``model`` with at most :data:`FLOAT_OUTPUT_CHANNELS`
    outputs: the heads, kept in float (see the module docstring)."""
    weights = {init.name: list(init.dims) for init in model.graph.initializer}
    names = []
    for node in model.graph.node:
        if node.op_type not in ("Conv", "Gemm") or len(node.input) < 2 or node.input[1] not in weights:
            continue
        dims = weights[node.input[1]]
        trans_b = next((a.i for a in node.attribute if a.name == "transB"), 0)
        outputs = dims[0] if node.op_type == "Conv" or trans_b else dims[-1]
        if outputs <= FLOAT_OUTPUT_CHANNELS:
            names.append(node.name)
    return names


# -- quantisation --------------------------------------------------------------------------------


class _Feeds:
    """An ``onnxruntime.quantization.CalibrationDataReader`` over a list of input dicts."""

    def __init__(self, feeds: list[dict]):
        self._feeds = list(feeds)
        self._next = 0

    def get_next(self):
        if self._next >= len(self._feeds):
            return None
        self._next += 1
        return self._feeds[self._next - 1]

    def rewind(self):
        self._next = 0


def quantize_network(fp32_path, int8_path, feeds: list[dict]) -> dict:
    """Static int8 quantisation of the ONNX file ``fp32_path`` into ``int8_path`` (see the module
    docstring for what is quantised), calibrated by running ``feeds`` (input name -> array dicts).

    Returns ``{"elu_rewritten", "float_layers", "quantized_nodes", "nodes"}`` for the manifest.
    """
    onnx, quantization = _import_quantization()
    if not feeds:
        raise ConfigError("int8 calibration needs at least one input")
    int8_path = Path(int8_path)
    with tempfile.TemporaryDirectory(prefix="undeepvo-quant-", dir=int8_path.parent) as tmp:
        model = onnx.load(str(fp32_path))
        elus = rewrite_elu(model)
        rewritten = Path(tmp) / "rewritten.onnx"
        onnx.save(model, str(rewritten))
        prepared = Path(tmp) / "prepared.onnx"
        # Shape inference and constant folding, as ONNX Runtime asks before static quantisation.
        quantization.quant_pre_process(str(rewritten), str(prepared), skip_symbolic_shape=True)
        keep_float = float_layers(onnx.load(str(prepared)))
        quantization.quantize_static(
            str(prepared), str(int8_path), _Feeds(feeds), quant_format=quantization.QuantFormat.QDQ,
            op_types_to_quantize=list(QUANTIZED_OPS), per_channel=True, reduce_range=True,
            activation_type=quantization.QuantType.QUInt8, weight_type=quantization.QuantType.QInt8,
            # MinMax keeps only each tensor's min and max per calibration run (ReduceMin/Max outputs).
            nodes_to_exclude=keep_float, calibrate_method=quantization.CalibrationMethod.MinMax,
        )
    quantized = onnx.load(str(int8_path), load_external_data=False)
    return {
        "elu_rewritten": elus,
        "float_layers": keep_float,
        "quantized_nodes": sum(1 for n in quantized.graph.node if n.op_type == "QuantizeLinear"),
        "nodes": len(quantized.graph.node),
    }


# -- calibration frames --------------------------------------------------------------------------


def calibration_pairs(source, size, count: int = DEFAULT_CALIBRATION_PAIRS, camera_index: int = 2) -> tuple[np.ndarray, np.ndarray, dict]:
    """``count`` consecutive frame pairs spread evenly over ``source`` (a KITTI sequence folder,
    an image folder or a video), at the network ``size = (W, H)``.

    Returns ``(frames_k, frames_k1, description)``: two ``(count, 3, H, W)`` float32 arrays in
    [0, 1] and a dict naming the source and the frames used.
    """
    from undeepvo.inference.engine import images_to_tensor
    from undeepvo.inference.io import open_source

    if count < 1:
        raise ConfigError(f"--calibration-frames must be >= 1, got {count}")
    seq = open_source(source, camera_index)
    if len(seq) < 2:
        raise DataError(f"{seq.path}: {len(seq)} frame(s); calibration needs at least two consecutive images")
    starts = sorted(set(np.linspace(0, len(seq) - 2, min(count, len(seq) - 1)).round().astype(int).tolist()))
    wanted = set(starts) | {s + 1 for s in starts}
    images = {}
    for i, (stem, image) in enumerate(seq.frames(max(wanted) + 1)):
        if i in wanted:
            images[i] = image
    frames_k = images_to_tensor([images[s] for s in starts], size).numpy()
    frames_k1 = images_to_tensor([images[s + 1] for s in starts], size).numpy()
    return frames_k, frames_k1, {"source": str(seq.path), "kind": seq.kind, "pairs": len(starts), "first_frames": starts}


def synthetic_calibration_pairs(size, count: int = DEFAULT_CALIBRATION_PAIRS, seed: int = SYNTHETIC_CALIBRATION["seed"]) -> tuple[np.ndarray, np.ndarray, dict]:
    """:func:`calibration_pairs` of a short drive of the synthetic world (a training sequence,
    ``2 count`` frames at 10 Hz), rendered at ``size`` into a temporary folder (seconds)."""
    from undeepvo.synth import synthesize

    name = SYNTHETIC_CALIBRATION["sequence"]
    with tempfile.TemporaryDirectory(prefix="undeepvo-calibration-") as tmp:
        synthesize(tmp, sequences=[name], frames=max(2, 2 * count), size=tuple(size), seed=seed, progress=False)
        frames_k, frames_k1, description = calibration_pairs(Path(tmp) / "sequences" / name, size, count)
    description.update(source=f"synthetic world, sequence {name}, seed {seed}, {max(2, 2 * count)} frames at {size[0]}x{size[1]}", kind="synthetic")
    return frames_k, frames_k1, description


def load_calibration(source, size, count: int | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """The calibration pairs of both int8 paths: ``count`` pairs (None: :data:`DEFAULT_CALIBRATION_PAIRS`)
    of ``source`` (:func:`calibration_pairs`), or of a short synthetic drive when ``source`` is None
    (:func:`synthetic_calibration_pairs`)."""
    count = count or DEFAULT_CALIBRATION_PAIRS
    if source is None:
        return synthetic_calibration_pairs(size, count)
    return calibration_pairs(source, size, count)


def _batches(arrays: dict, batch: int) -> list[dict]:
    n = len(next(iter(arrays.values())))
    return [{k: np.ascontiguousarray(v[i : i + batch]) for k, v in arrays.items()} for i in range(0, n, batch)]


# -- the fast export ----------------------------------------------------------------------------


def export_fast(depth_net, pose_net, out_dir, frames_k: np.ndarray, frames_k1: np.ndarray, *, opset: int | None = None,
                calibration: dict | None = None, quantize_pose: bool = False) -> dict:
    """Write the fast path's ``depth_int8.onnx`` and ``pose_branch.onnx`` (``pose_branch_int8.onnx``
    with ``quantize_pose``) into ``out_dir`` (see the module docstring), calibrated on the pairs
    ``frames_k``, ``frames_k1`` ``(N, 3, H, W)`` float32 in [0, 1].

    Returns the manifest's ``"fast"`` section: runtime, files, the pose combination, what was
    quantised and the calibration set (``calibration`` describes where the frames came from).
    """
    from undeepvo.export import FinestDepth, export_module
    from undeepvo.models.pose_net import MIRROR_SIGNS

    W, H = tuple(depth_net.size)
    for name, frames in (("frames_k", frames_k), ("frames_k1", frames_k1)):
        if frames.ndim != 4 or frames.shape[1:] != (3, H, W) or len(frames) != len(frames_k):
            raise ConfigError(f"calibration {name} must be (N, 3, {H}, {W}) like frames_k, got {tuple(frames.shape)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mirror = bool(getattr(pose_net, "mirror_equivariant", False))
    branch = copy.copy(pose_net)  # shares the weights; only the flag differs
    branch.mirror_equivariant = False
    pose_feeds = {"frame_k": frames_k, "frame_k1": frames_k1}
    if mirror:  # the branch sees the pairs and the mirrored pairs
        pose_feeds = {k: np.concatenate([v, v[..., ::-1]]) for k, v in pose_feeds.items()}
    files = {"pose": "pose_branch_int8.onnx" if quantize_pose else "pose_branch.onnx", "depth": "depth_int8.onnx"}
    report = {"pose": {"precision": "int8" if quantize_pose else "fp32"}, "depth": {"precision": "int8"}}
    with tempfile.TemporaryDirectory(prefix="undeepvo-fast-", dir=out_dir) as tmp:
        jobs = (
            ("pose", branch, ["frame_k", "frame_k1"], ["pose"], pose_feeds, quantize_pose),
            ("depth", FinestDepth(depth_net), ["image"], ["depth"], {"image": frames_k}, True),
        )
        for key, module, inputs, outputs, feeds, quantize in jobs:
            fp32 = Path(tmp) / f"{key}.onnx" if quantize else out_dir / files[key]
            example = tuple(_tensor(feeds[name][:1]) for name in inputs)
            export_module(module, example, fp32, inputs, outputs, opset)
            if quantize:
                report[key].update(quantize_network(fp32, out_dir / files[key], _batches(feeds, CALIBRATION_BATCH)))
    return {
        "runtime": "onnxruntime-int8",
        "files": files,
        "workers": 2,
        "pose": {
            "mirror_signs": list(MIRROR_SIGNS) if mirror else None,
            "combination": ("pose = (f(frame_k, frame_k1) + mirror_signs * f(flip(frame_k), flip(frame_k1))) / 2, "
                            "flip = left-right (last axis); f = the file" if mirror else "pose = the file's output"),
            **report["pose"],
        },
        "depth": report["depth"],
        "quantization": dict(QUANTIZATION),
        "calibration": {**(calibration or {}), "pairs": int(len(frames_k))},
    }


def _tensor(array: np.ndarray):
    """A CPU torch tensor of ``array`` (torch is imported here, not at module level)."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(array))


def export_fast_checkpoint(checkpoint, out_dir, opset: int | None = None, verify: bool = True, calibration=None,
                           calibration_frames: int | None = None, accuracy_sequence=None) -> dict:
    """The ONNX export of ``checkpoint`` (:func:`undeepvo.export.export_checkpoint`) plus its fast
    path (:func:`export_fast_path`): ``calibration`` is the sequence folder, image folder or video
    whose frames calibrate the int8 ranges (None: a short synthetic drive), ``accuracy_sequence`` a
    held-out sequence with ground truth to score the fast path against fp32 on. Returns the manifest."""
    from undeepvo.export import export_engine
    from undeepvo.inference.engine import InferenceEngine

    engine = InferenceEngine.from_checkpoint(checkpoint)  # loaded once, for both exports
    export_engine(engine, checkpoint, out_dir, "onnx", opset, verify)
    return export_fast_path(engine, out_dir, opset, calibration, calibration_frames, verify, accuracy_sequence)


def export_fast_path(engine, out_dir, opset: int | None = None, calibration=None, calibration_frames: int | None = None,
                     verify: bool = True, accuracy_sequence=None) -> dict:
    """Add the int8 fast path (:func:`export_fast`) of ``engine``'s
    networks to the ONNX export in ``out_dir`` and its ``"fast"`` section to the manifest.

    The section also holds, with ``verify``, ``"check"``: the agreement with the fp32 PyTorch
    networks on the calibration pairs (:func:`undeepvo.inference.fast.agreement`), and with an
    ``accuracy_sequence``, ``"accuracy"``: :func:`undeepvo.evaluation.fast_path.accuracy_table`.
    Returns the manifest as written.
    """
    from undeepvo.evaluation.fast_path import accuracy_table
    from undeepvo.export import MANIFEST, read_manifest, write_manifest
    from undeepvo.inference.fast import FastEngine, agreement

    frames_k, frames_k1, described = load_calibration(calibration, engine.size, calibration_frames)
    path = Path(out_dir) / MANIFEST
    manifest = read_manifest(out_dir)
    manifest["fast"] = export_fast(engine.depth_net, engine.pose_net, out_dir, frames_k, frames_k1, opset=opset, calibration=described)
    manifest = write_manifest(path, manifest)
    if verify or accuracy_sequence is not None:
        fast_engine = FastEngine.from_dir(out_dir)
        try:
            if verify:
                manifest["fast"]["check"] = {
                    "on": "the calibration pairs",
                    **agreement(engine, fast_engine, _tensor(frames_k), _tensor(frames_k1)),
                }
            if accuracy_sequence is not None:
                manifest["fast"]["accuracy"] = accuracy_table(engine, fast_engine, accuracy_sequence)
        finally:
            fast_engine.close()
        manifest = write_manifest(path, manifest)
    return manifest
