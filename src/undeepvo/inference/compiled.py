"""Run the compiled CPU path: the AOTInductor packages of ``undeepvo export --format aoti``.

:class:`AotiModels` loads ``pose.pt2`` and ``depth.pt2`` (a shared library and the weights each;
loading compiles nothing) and runs them behind the NumPy interface of
:class:`~undeepvo.inference.onnx_runtime.ExportedModels`, which checks the image size first: the
library itself would run a wrong size without a word. :class:`~undeepvo.inference.fast.FastEngine`
puts it behind the engine interface, so ``undeepvo infer`` and ``Odometry`` take the folder.

A package runs only with the torch version that built it (its ABI) and on a CPU with at least
the vector instruction set it was built for. :func:`check_compatible` compares both with the
manifest and says which one fails, instead of a crash inside the library; the fix is to rebuild
on the target machine (:mod:`undeepvo.export_compiled` writes the packages).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from undeepvo.errors import CheckpointError, UndeepvoError
from undeepvo.inference.onnx_runtime import MANIFEST, ExportedModels, read_manifest

MAX_BATCH = 1  # the packages' static batch size (see undeepvo.export_compiled); larger batches run in chunks
_X86_ORDER = ("NO AVX", "DEFAULT", "AVX2", "AVX512")  # torch's CPU capability names, weakest first


def cpu_capability() -> str:
    """The vector instruction set torch's CPU kernels use on this machine (e.g. ``"AVX512"``)."""
    return str(torch.backends.cpu.get_cpu_capability())


def inductor():
    """``torch._inductor`` with AOTInductor packaging, or a clear :class:`UndeepvoError`."""
    try:
        import torch._inductor as module
    except ImportError as exc:  # pragma: no cover - part of every supported torch
        raise UndeepvoError(f"the compiled path needs TorchInductor ({exc})") from None
    if not hasattr(module, "aoti_load_package"):
        raise UndeepvoError(f"torch {torch.__version__} has no AOTInductor packages (torch >= 2.6 has)")
    return module


def load_package(path):
    """The runner of the AOTInductor package at ``path``: ``runner(*tensors) -> tensor`` (the
    packages of :mod:`undeepvo.export_compiled` have one output).

    Loaded through torch's C++ loader directly, not ``torch._inductor.aoti_load_package``: that
    one imports TorchInductor's Python side (the compiler, sympy, ...) only to unpack the call
    signature, 71 MiB of resident memory of a 420 MiB inference process (paper preset,
    measured), for nothing a single-output package needs. Falls back to it where the C++ loader
    has another signature (older torch).
    """
    loader_type = getattr(getattr(torch._C, "_aoti", None), "AOTIModelPackageLoader", None)
    try:
        loader = loader_type(str(path), "model", False, 1, -1)
    except TypeError:  # no such loader, or one with another signature
        return inductor().aoti_load_package(str(path))
    return lambda *tensors: loader.boxed_run(list(tensors))[0]


def check_compatible(compiled: dict, where) -> None:
    """Refuse, naming ``where``, packages built by another torch or for a stronger instruction set.

    Args:
        compiled: the manifest's ``"compiled"`` section (``"torch"``, ``"cpu_capability"``).
    """
    built_torch = compiled.get("torch")
    if built_torch != torch.__version__:
        raise CheckpointError(f"{where}: compiled with torch {built_torch}, this is torch {torch.__version__}; AOTInductor "
                              "packages run only with the torch that built them (rebuild: undeepvo export --format aoti)")
    built, here = compiled.get("cpu_capability"), cpu_capability()
    if built == here:
        return
    if built in _X86_ORDER and here in _X86_ORDER:
        if _X86_ORDER.index(here) < _X86_ORDER.index(built):
            raise CheckpointError(f"{where}: compiled for {built} CPUs, this CPU has {here} "
                                  "(rebuild on this machine: undeepvo export --format aoti)")
        return
    raise CheckpointError(f"{where}: compiled for {built} CPUs, this one is {here} (rebuild on this machine)")


class AotiModels(ExportedModels):
    """Both AOTInductor packages of an ``undeepvo export --format aoti`` folder (CPU).

    Shapes as :class:`~undeepvo.inference.onnx_runtime.ExportedModels`: :meth:`pose`
    ``((B, 3, H, W), (B, 3, H, W)) -> (B, 6)``, :meth:`depth` ``(B, 3, H, W) -> (B, 1, H, W)``
    metres, float32 NumPy in and out. ``precision``: the packages' arithmetic (``"bf16"`` or
    ``"fp32"``, from the manifest).
    """

    backend = "aoti"

    def __init__(self, pose_path, depth_path, size, manifest: dict | None = None):
        super().__init__(size, manifest)
        compiled = self.manifest.get("compiled", {})
        self.precision = compiled.get("precision", self.precision)
        self.max_batch = int(compiled.get("max_batch", MAX_BATCH))
        self.pose_module = load_package(pose_path)
        self.depth_module = load_package(depth_path)

    @classmethod
    def from_dir(cls, export_dir) -> "AotiModels":
        manifest = read_manifest(export_dir)
        d = Path(export_dir)
        where = d / MANIFEST
        if manifest.get("backend") != "aoti":
            raise CheckpointError(f"{export_dir}: holds a {manifest.get('backend')} export, not aoti")
        check_compatible(manifest.get("compiled", {}), where)
        for name in ("pose", "depth"):
            if not (d / manifest["files"][name]).is_file():
                raise CheckpointError(f"{d / manifest['files'][name]}: missing (named by {where})")
        size = (manifest["input"]["width"], manifest["input"]["height"])
        return cls(d / manifest["files"]["pose"], d / manifest["files"]["depth"], size, manifest)

    def _chunks(self, n: int) -> list[slice]:
        return [slice(s, min(s + self.max_batch, n)) for s in range(0, n, self.max_batch)]

    # The arrays come from check_images, contiguous: the library reads every input as contiguous
    # NCHW and checks no strides (a channels-last view would be read wrongly, silently).
    @torch.inference_mode()
    def _run_pose(self, frame_k, frame_k1):
        a, b = torch.from_numpy(frame_k), torch.from_numpy(frame_k1)
        return np.concatenate([self.pose_module(a[s], b[s]).numpy() for s in self._chunks(len(a))])

    @torch.inference_mode()
    def _run_depth(self, image):
        x = torch.from_numpy(image)
        return np.concatenate([self.depth_module(x[s]).numpy() for s in self._chunks(len(x))])
