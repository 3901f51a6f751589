"""Deployable exports of the two networks: ONNX (for ONNX Runtime) and TorchScript (and, in
:mod:`undeepvo.export_compiled`, AOTInductor packages).

An export folder holds

* ``pose.onnx`` / ``pose.pt``: ``(frame_k (B, 3, H, W), frame_k1 (B, 3, H, W)) -> pose (B, 6)``,
  the vector ``(tx, ty, tz, rx, ry, rz)`` of ``T_k_k1`` in metres and radians, ``R = Rz Ry Rx``;
* ``depth.onnx`` / ``depth.pt``: ``image (B, 3, H, W) -> depth (B, 1, H, W)`` in metres, the finest
  scale only (the coarser training scales are dropped by :class:`FinestDepth`);
* ``export.json``: the manifest (input size, training intrinsics, conventions, units);
* after ``undeepvo export --fast`` (ONNX only), the fast path: ``pose_int8.onnx`` and ``depth_int8.onnx``
  (:mod:`undeepvo.export_quantize`), described in the manifest's ``"fast"`` section, run by
  :class:`~undeepvo.inference.onnx_runtime.FastModels`;
* with ``--format aoti`` instead of ONNX: ``pose.pt2`` and ``depth.pt2``, both networks compiled
  ahead of time for this CPU and torch (:mod:`undeepvo.export_compiled`, the manifest's
  ``"compiled"`` section), run by :class:`~undeepvo.inference.compiled.AotiModels`.

Images are RGB float32 in [0, 1], NCHW. The batch dimension is dynamic; ``H`` and ``W`` are fixed
to the size the networks were trained at, because the pose network's fully connected layers and
the learned metric scale both depend on it.

Focal-length normalisation (see :mod:`undeepvo.inference.engine`): the networks output metres for
the training camera. For another camera whose focal length at the network resolution is
``fx_net``, multiply depth and translation by ``fx_net / train_fx``.

Both formats refuse other input sizes with a message naming the expected and the given size:
:class:`OnnxModels` and :class:`TorchScriptModels` check before running (raising
:class:`~undeepvo.errors.UndeepvoError`), and a TorchScript file loaded on its own with
``torch.jit.load`` checks inside the graph (a ``torch.jit.Error`` carrying ``ValueError: ...``).
The ONNX graph's fixed H/W makes ONNX Runtime itself refuse other sizes, less readably.

The ONNX runtimes live in :mod:`undeepvo.inference.onnx_runtime` (no torch import) and are
re-exported here.
"""

from __future__ import annotations

import contextlib
import json
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from undeepvo import __version__
from undeepvo.errors import CheckpointError, ConfigError
from undeepvo.geometry.camera import Camera
from undeepvo.inference.onnx_runtime import (  # noqa: F401  (re-exported: the runtimes of the files written here)
    MANIFEST,
    MANIFEST_FORMAT,
    ExportedModels,
    FastModels,
    OnnxModels,
    import_onnxruntime,
    read_manifest,
)

FORMATS = ("onnx", "torchscript")
SUFFIX = {"onnx": ".onnx", "torchscript": ".pt", "aoti": ".pt2"}  # aoti: written by undeepvo.export_compiled
MANIFEST_VERSION = 1
POSE_CONVENTION = "(tx,ty,tz,rx,ry,rz), T_k_k1, R = Rz Ry Rx"
FOCAL_NOTE = (
    "depth and translation are metric for the training camera (train_camera); for another camera "
    "whose focal length at the network resolution is fx_net, multiply depth and translation by fx_net / train_fx"
)


# -- wrappers that fix what is exported ---------------------------------------------------------


class FinestDepth(nn.Module):
    """``image (B, 3, H, W) -> depth (B, 1, H, W)`` metres: the finest scale of a DepthNet."""

    def __init__(self, depth_net: nn.Module):
        super().__init__()
        self.depth_net = depth_net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.depth_net(image)[0]


class SizeCheckedDepth(nn.Module):
    """Scriptable guard around a traced depth network: refuses images of another size.

    Tracing bakes the spatial sizes of the interpolations into the graph, so a wrong size would
    otherwise fail somewhere inside with a shape mismatch; this check names both sizes instead.
    """

    def __init__(self, inner: nn.Module, width: int, height: int):
        super().__init__()
        self.inner = inner
        self.width = width
        self.height = height

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() != 4 or image.size(1) != 3 or image.size(2) != self.height or image.size(3) != self.width:
            raise ValueError(
                f"depth network expects (B, 3, {self.height}, {self.width}) images "
                f"(W x H = {self.width}x{self.height}), got {list(image.shape)}"
            )
        return self.inner(image)


class SizeCheckedPose(nn.Module):
    """Scriptable guard around a traced pose network: refuses frames of another size."""

    def __init__(self, inner: nn.Module, width: int, height: int):
        super().__init__()
        self.inner = inner
        self.width = width
        self.height = height

    def forward(self, frame_k: torch.Tensor, frame_k1: torch.Tensor) -> torch.Tensor:
        for frame in (frame_k, frame_k1):
            if frame.dim() != 4 or frame.size(1) != 3 or frame.size(2) != self.height or frame.size(3) != self.width:
                raise ValueError(
                    f"pose network expects (B, 3, {self.height}, {self.width}) frames "
                    f"(W x H = {self.width}x{self.height}), got {list(frame.shape)}"
                )
        if frame_k.size(0) != frame_k1.size(0):
            raise ValueError(f"pose network needs as many frames k as k+1, got {frame_k.size(0)} and {frame_k1.size(0)}")
        return self.inner(frame_k, frame_k1)


def _example_inputs(size, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Two random images ``(batch, 3, H, W)`` in [0, 1] for tracing."""
    W, H = size
    generator = torch.Generator().manual_seed(0)
    return torch.rand(batch, 3, H, W, generator=generator), torch.rand(batch, 3, H, W, generator=generator)


@contextlib.contextmanager
def _quiet_export():
    """Silence the warnings that exporting always gives, so real ones stay visible:

    * TracerWarnings from ``check_input``: its size checks become constants in the traced graph,
      on purpose (H and W are fixed; the scripted guards and :class:`ExportedModels` re-check);
    * DeprecationWarnings of TorchScript and of the TorchScript-based ONNX exporter (torch >= 2.9):
      both still work in the supported torch range, and TorchScript is the format libtorch (C++)
      loads without Python;
    * the constant-folding note on the mirror flip of the pose input (see below).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        # The mirror-equivariant pose network's left-right flip (a Slice with step -1) of an input
        # cannot be folded into a constant; it is computed at run time, as it must be.
        warnings.filterwarnings("ignore", message="Constant folding - Only steps=1", category=UserWarning)
        yield


# -- export -------------------------------------------------------------------------------------


def export_onnx(depth_net: nn.Module, pose_net: nn.Module, out_dir, opset: int | None = None) -> dict[str, Path]:
    """Write ``out_dir/pose.onnx`` and ``out_dir/depth.onnx`` with a dynamic batch dimension.

    Uses the TorchScript-based exporter (``dynamo=False``): it needs only the ``onnx`` package,
    while the dynamo exporter also needs ``onnxscript``; for these plain conv nets both give the
    same graph. ``opset=None`` takes torch's default.

    Returns ``{"pose": path, "depth": path}``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    size = tuple(depth_net.size)
    frame_k, frame_k1 = _example_inputs(size)
    paths = {"pose": out_dir / "pose.onnx", "depth": out_dir / "depth.onnx"}
    jobs = (
        (pose_net, (frame_k, frame_k1), paths["pose"], ["frame_k", "frame_k1"], ["pose"]),
        (FinestDepth(depth_net), (frame_k,), paths["depth"], ["image"], ["depth"]),
    )
    for module, args, path, inputs, outputs in jobs:
        export_module(module, args, path, inputs, outputs, opset)
    return paths


def export_module(module: nn.Module, args: tuple, path, inputs: list[str], outputs: list[str], opset: int | None = None) -> Path:
    """Write ``module`` (in eval mode, traced on ``args``) to the ONNX file ``path`` with the given
    input and output names, each with a dynamic batch dimension 0 (see :func:`export_onnx`)."""
    path = Path(path)
    try:
        with _quiet_export():
            torch.onnx.export(
                module.eval(), args, str(path), dynamo=False, opset_version=opset,
                input_names=inputs, output_names=outputs, dynamic_axes={name: {0: "batch"} for name in inputs + outputs},
            )
    except RuntimeError as exc:
        if "opset" not in str(exc).lower():
            raise
        # An opset this torch cannot write (e.g. "Unsupported onnx_opset_version: 25").
        raise ConfigError(f"ONNX export of {path.name} failed: {str(exc).splitlines()[0][:300]}") from None
    return path


def supported_opsets() -> range:
    """ONNX opsets the TorchScript-based exporter of the installed torch can write."""
    try:
        from torch.onnx import _constants  # private, but the only place torch states the range

        return range(_constants.ONNX_MIN_OPSET, _constants.ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET + 1)
    except (ImportError, AttributeError):
        return range(7, 21)  # what torch 2.13 states


def export_torchscript(depth_net: nn.Module, pose_net: nn.Module, out_dir) -> dict[str, Path]:
    """Write ``out_dir/pose.pt`` and ``out_dir/depth.pt`` (load with ``torch.jit.load``).

    The networks are traced (their Python-side size checks and ModuleDict lookups are not
    scriptable) and then wrapped in scripted size guards, so a wrong input size still fails
    with a message naming both sizes. Returns ``{"pose": path, "depth": path}``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    W, H = tuple(depth_net.size)
    frame_k, frame_k1 = _example_inputs((W, H))
    with _quiet_export():
        pose_traced = torch.jit.trace(pose_net.eval(), (frame_k, frame_k1))
        depth_traced = torch.jit.trace(FinestDepth(depth_net).eval(), (frame_k,))
    paths = {"pose": out_dir / "pose.pt", "depth": out_dir / "depth.pt"}
    with _quiet_export():
        torch.jit.script(SizeCheckedPose(pose_traced, W, H)).save(str(paths["pose"]))
        torch.jit.script(SizeCheckedDepth(depth_traced, W, H)).save(str(paths["depth"]))
    return paths


def build_manifest(fmt: str, depth_net, pose_net, train_camera: Camera | None, opset: int | None = None, source: dict | None = None) -> dict:
    """The ``export.json`` contents: everything a user of the files needs besides the files."""
    W, H = tuple(depth_net.size)
    cam = None
    if train_camera is not None:
        cam = {k: getattr(train_camera, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}
    return {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "package_version": __version__,
        "backend": fmt,
        "opset": opset,
        "files": {"pose": f"pose{SUFFIX[fmt]}", "depth": f"depth{SUFFIX[fmt]}"},
        "input": {
            "width": W, "height": H, "layout": "NCHW", "dtype": "float32",
            "values": "RGB in [0, 1] (the networks normalise internally)",
            "batch": "dynamic; width and height fixed to the training size",
        },
        "train_camera": cam,
        "pose": {
            "inputs": ["frame_k", "frame_k1"], "output": "pose", "shape": "(B, 6)",
            "convention": POSE_CONVENTION, "units": "metres, radians",
        },
        "depth": {
            "inputs": ["image"], "output": "depth", "shape": "(B, 1, H, W)", "units": "metres",
            "range": [float(depth_net.min_depth), float(depth_net.max_depth)], "scale": "finest only",
        },
        "focal_normalisation": FOCAL_NOTE,
        "source": source or {},
    }


def export_networks(depth_net, pose_net, out_dir, fmt: str, train_camera: Camera | None = None, opset: int | None = None, source: dict | None = None) -> Path:
    """Export both networks in ``fmt`` (``"onnx"`` or ``"torchscript"``) and write the manifest.

    Returns the path of ``out_dir/export.json``.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r} (choose from {', '.join(FORMATS)})")
    if opset is not None and fmt != "onnx":
        raise ConfigError("--opset applies to the onnx format only")
    if opset is not None and opset not in supported_opsets():
        known = supported_opsets()
        raise ConfigError(f"--opset {opset} is not supported by this torch's ONNX exporter (use {known.start}..{known.stop - 1})")
    if tuple(depth_net.size) != tuple(pose_net.size):
        raise ConfigError(f"depth and pose networks were built for different sizes: {depth_net.size} vs {pose_net.size}")
    out_dir = Path(out_dir)
    if fmt == "onnx":
        paths = export_onnx(depth_net, pose_net, out_dir, opset)
        opset = _onnx_opset(paths["pose"])
    else:
        export_torchscript(depth_net, pose_net, out_dir)
    manifest = build_manifest(fmt, depth_net, pose_net, train_camera, opset, source)
    path = out_dir / MANIFEST
    write_manifest(path, manifest)
    return path


def write_manifest(path, manifest: dict) -> dict:
    """Write ``manifest`` to ``path`` as JSON (NaN, e.g. a t_rel of a drive under 100 m, as null);
    returns it as read back."""
    from undeepvo.evaluation.report import write_json

    write_json(path, manifest)
    return json.loads(Path(path).read_text())


def export_checkpoint(checkpoint, out_dir, fmt: str, opset: int | None = None, verify: bool = True) -> dict:
    """Load an undeepvo checkpoint, :func:`export_networks` it and, with ``verify``, run the
    written files against PyTorch (:func:`compare_with_pytorch`), storing the differences in the
    manifest under ``"check"``. Returns the manifest as written to ``out_dir/export.json``.

    The fast path is added on top by :func:`undeepvo.export_quantize.export_fast_checkpoint`.
    """
    from undeepvo.inference.engine import InferenceEngine

    return export_engine(InferenceEngine.from_checkpoint(checkpoint), checkpoint, out_dir, fmt, opset, verify)


def export_engine(engine, checkpoint, out_dir, fmt: str, opset: int | None = None, verify: bool = True) -> dict:
    """:func:`export_checkpoint` of an already loaded engine (``checkpoint``: where it came from)."""
    source = {"checkpoint": str(checkpoint), "step": engine.checkpoint_step, "width": engine.config["model"]["width"]}
    path = export_networks(engine.depth_net, engine.pose_net, out_dir, fmt, engine.train_camera, opset, source)
    manifest = json.loads(path.read_text())
    if verify:
        manifest["check"] = compare_with_pytorch(load_exported(out_dir), engine.depth_net, engine.pose_net)
        manifest = write_manifest(path, manifest)
    return manifest


def _onnx_opset(path: Path) -> int | None:
    """The default-domain opset written into an ONNX file (the one torch chose if none was asked)."""
    try:
        import onnx
    except ImportError:
        return None
    model = onnx.load(str(path), load_external_data=False)
    return next((int(o.version) for o in model.opset_import if o.domain in ("", "ai.onnx")), None)


# -- loading and running exports ----------------------------------------------------------------


class TorchScriptModels(ExportedModels):
    """Both TorchScript networks, run under ``torch.inference_mode`` on the CPU."""

    backend = "torchscript"

    def __init__(self, pose_path, depth_path, size, manifest: dict | None = None):
        super().__init__(size, manifest)
        with _quiet_export():
            self.pose_module = torch.jit.load(str(pose_path), map_location="cpu").eval()
            self.depth_module = torch.jit.load(str(depth_path), map_location="cpu").eval()

    @classmethod
    def from_dir(cls, export_dir) -> "TorchScriptModels":
        manifest = read_manifest(export_dir)
        if manifest["backend"] != "torchscript":
            raise CheckpointError(f"{export_dir}: holds a {manifest['backend']} export, not torchscript")
        d = Path(export_dir)
        size = (manifest["input"]["width"], manifest["input"]["height"])
        return cls(d / manifest["files"]["pose"], d / manifest["files"]["depth"], size, manifest)

    @torch.inference_mode()
    def _run_pose(self, frame_k, frame_k1):
        return self.pose_module(torch.from_numpy(frame_k), torch.from_numpy(frame_k1)).numpy()

    @torch.inference_mode()
    def _run_depth(self, image):
        return self.depth_module(torch.from_numpy(image)).numpy()


def load_exported(export_dir, threads: int | None = None) -> ExportedModels:
    """Open an export folder with the runtime its manifest names."""
    manifest = read_manifest(export_dir)
    if manifest.get("backend") == "onnx":
        return OnnxModels.from_dir(export_dir, threads)
    if manifest.get("backend") == "torchscript":
        return TorchScriptModels.from_dir(export_dir)
    if manifest.get("backend") == "aoti":
        from undeepvo.inference.compiled import AotiModels

        return AotiModels.from_dir(export_dir)
    raise CheckpointError(f"{Path(export_dir) / MANIFEST}: unknown backend {manifest.get('backend')!r}")


@torch.inference_mode()
def compare_with_pytorch(models: ExportedModels, depth_net, pose_net, batch: int = 2, seed: int = 0) -> dict:
    """Max absolute differences between an export and the PyTorch networks on random images.

    Returns ``{"pose_max_abs_diff": float, "depth_max_abs_diff": float}`` (pose vector units and
    metres), both networks evaluated in fp32 on ``batch`` random ``(3, H, W)`` images.
    """
    W, H = models.size
    generator = torch.Generator().manual_seed(seed)
    frame_k = torch.rand(batch, 3, H, W, generator=generator)
    frame_k1 = torch.rand(batch, 3, H, W, generator=generator)
    pose_ref = pose_net.eval()(frame_k, frame_k1)
    depth_ref = depth_net.eval()(frame_k)[0]
    pose_out = torch.from_numpy(np.asarray(models.pose(frame_k.numpy(), frame_k1.numpy())))
    depth_out = torch.from_numpy(np.asarray(models.depth(frame_k.numpy())))
    return {
        "pose_max_abs_diff": float((pose_out - pose_ref).abs().max()),
        "depth_max_abs_diff": float((depth_out - depth_ref).abs().max()),
    }
