"""Exported networks under ONNX Runtime, with NumPy only: no torch import, so a deployment (and the
benchmark's memory probe) loads nothing else. :mod:`undeepvo.export` writes the files.

Two runtimes over an ``undeepvo export`` folder:

* :class:`OnnxModels`: the fp32 ``pose.onnx`` and ``depth.onnx``, each session with its own
  intra-op thread pool (ONNX Runtime's default setup);
* :class:`FastModels`: the fast path (``undeepvo export --fast``): the int8 depth network and the
  fp32 pose network's branch, every session single-threaded, and the cores used by running
  independent work at once on worker threads.

Why no intra-op pools on the fast path: two sessions with their own pools, called one after the
other (pose, then depth, then pose...), fight over the cores. After each run a pool's threads
spin, waiting for more work, while the other session's pool needs those same cores. This is the
old gap of the cpu preset (pose 795 Hz and depth 84.6 Hz alone, but 34.5 Hz for both in turn
instead of ~76 Hz); ``undeepvo.bench`` measures it as ``onnx_handoff`` (a depth call right after
a pose call is slower than one after a pause, and only while the pools spin). Single-threaded
sessions have no pool, so there is nothing to spin, and two of them running at once keep both
cores busy without any barrier between them. :class:`OnnxModels` turns spinning off.

Shapes: images are RGB float32 in [0, 1], ``(B, 3, H, W)`` with ``(W, H)`` the export's size;
pose ``(B, 6)`` ``(tx, ty, tz, rx, ry, rz)`` of ``T_k_k1``; depth ``(B, 1, H, W)`` metres.
"""

from __future__ import annotations

import collections
import json
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from undeepvo.errors import CheckpointError, UndeepvoError

MANIFEST = "export.json"
MANIFEST_FORMAT = "undeepvo-export"
FAST_RUNTIME = "onnxruntime-int8"


def import_onnxruntime():
    """The ``onnxruntime`` module, or a clear :class:`UndeepvoError` naming the extra to install."""
    try:
        import onnxruntime
    except ImportError:
        raise UndeepvoError(
            "onnxruntime is not installed; it is an optional dependency: pip install 'undeepvo[export]'"
        ) from None
    return onnxruntime


def session_options(threads: int | None = None, spin: bool = True):
    """ORT CPU session options: full graph optimisation, ``threads`` intra-op threads (None: ORT's
    default, all cores), one inter-op thread, and with ``spin=False`` pool threads that sleep
    instead of spinning between parallel sections."""
    ort = import_onnxruntime()
    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
    if not spin:
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return options


def cpu_session(path, threads: int | None = None, spin: bool = True):
    """An ``onnxruntime.InferenceSession`` of ``path`` on the CPU (see :func:`session_options`)."""
    ort = import_onnxruntime()
    return ort.InferenceSession(str(path), session_options(threads, spin), providers=["CPUExecutionProvider"])


def read_manifest(export_dir) -> dict:
    """Read and check ``export_dir/export.json``."""
    path = Path(export_dir) / MANIFEST
    if not path.is_file():
        raise CheckpointError(f"{path}: export manifest not found (not an `undeepvo export` folder?)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})") from None
    if manifest.get("format") != MANIFEST_FORMAT:
        raise CheckpointError(f"{path}: not an undeepvo export manifest (no '{MANIFEST_FORMAT}' marker)")
    return manifest


def has_fast_path(export_dir) -> bool:
    """Whether ``export_dir`` is an export folder holding the fast path (``undeepvo export --fast``)."""
    try:
        return "fast" in read_manifest(export_dir)
    except CheckpointError:
        return False


class ExportedModels:
    """Run exported networks on NumPy arrays, refusing wrong sizes with a clear error.

    Shapes: :meth:`pose` ``((B, 3, H, W), (B, 3, H, W)) -> (B, 6)``; :meth:`depth`
    ``(B, 3, H, W) -> (B, 1, H, W)`` metres; float32 in and out, ``(W, H) == size``.
    ``precision``: the networks' arithmetic; ``workers``: how many frames :meth:`map_ordered`
    computes at once (here one at a time).
    """

    backend = ""
    precision = "fp32"
    workers = 1

    def map_ordered(self, fn, items):
        """Yield ``fn(item)`` for each of ``items`` in order."""
        return map(fn, items)

    def close(self) -> None:
        """Release what the runtime holds (nothing here)."""

    def __init__(self, size, manifest: dict | None = None):
        self.size = (int(size[0]), int(size[1]))
        self.manifest = manifest or {}

    def check_images(self, x, name: str) -> np.ndarray:
        """``x`` as a contiguous float32 ``(B, 3, H, W)`` array; :class:`UndeepvoError` otherwise."""
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float32))
        W, H = self.size
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[2:] != (H, W):
            raise UndeepvoError(
                f"exported {self.backend} model expects {name} of shape (B, 3, {H}, {W}) "
                f"(W x H = {W}x{H}, the training size), got {tuple(x.shape)}"
            )
        return x

    def pose(self, frame_k, frame_k1) -> np.ndarray:
        a, b = self.check_images(frame_k, "frame_k"), self.check_images(frame_k1, "frame_k1")
        if a.shape[0] != b.shape[0]:
            raise UndeepvoError(f"pose needs as many frames k as k+1, got {a.shape[0]} and {b.shape[0]}")
        return self._run_pose(a, b)

    def depth(self, image) -> np.ndarray:
        return self._run_depth(self.check_images(image, "image"))

    def _run_pose(self, frame_k: np.ndarray, frame_k1: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _run_depth(self, image: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class OnnxModels(ExportedModels):
    """Both fp32 ONNX networks under ONNX Runtime (CPU), one session (and intra-op pool) each.

    Args:
        pose_path, depth_path: the ``.onnx`` files. size: ``(W, H)`` they were exported at.
        threads: ORT intra-op threads (None: ORT's default, all cores).
        spin: let pool threads spin between parallel sections (ORT's default). Off by default:
            the two sessions are used in turn, and then each pool's spinning takes the cores
            from the other (see the module docstring).
    """

    backend = "onnx"

    def __init__(self, pose_path, depth_path, size, threads: int | None = None, manifest: dict | None = None, spin: bool = False):
        super().__init__(size, manifest)
        self.pose_session = cpu_session(pose_path, threads, spin)
        self.depth_session = cpu_session(depth_path, threads, spin)

    @classmethod
    def from_dir(cls, export_dir, threads: int | None = None, spin: bool = False) -> "OnnxModels":
        manifest = read_manifest(export_dir)
        if manifest["backend"] != "onnx":
            raise CheckpointError(f"{export_dir}: holds a {manifest['backend']} export, not onnx")
        d = Path(export_dir)
        size = (manifest["input"]["width"], manifest["input"]["height"])
        return cls(d / manifest["files"]["pose"], d / manifest["files"]["depth"], size, threads, manifest, spin)

    def _run_pose(self, frame_k, frame_k1):
        return self.pose_session.run(["pose"], {"frame_k": frame_k, "frame_k1": frame_k1})[0]

    def _run_depth(self, image):
        return self.depth_session.run(["depth"], {"image": image})[0]


def mirror_average(direct: np.ndarray, mirrored: np.ndarray, signs) -> np.ndarray:
    """The mirror-equivariant pose ``(direct + signs * mirrored) / 2`` of two ``(B, 6)`` branch
    outputs: ``direct`` for the pairs, ``mirrored`` for the left-right flipped pairs."""
    return (0.5 * (direct + mirrored * np.asarray(signs, dtype=np.float32))).astype(np.float32)


def _chunks(n: int, parts: int) -> list[slice]:
    """``parts`` (or fewer) contiguous, nearly equal slices covering ``range(n)``."""
    parts = max(1, min(parts, n))
    edges = np.linspace(0, n, parts + 1).round().astype(int)
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


class FastModels(ExportedModels):
    """The fast path of ``undeepvo export --fast`` (int8 depth, fp32 pose branch) on ``workers`` CPU threads.

    Every session runs single-threaded on the thread that calls it (see the module docstring);
    independent work runs at once on ``workers`` threads:

    * the pose network's two passes (the pairs and the mirrored pairs, when the model is
      mirror-equivariant: the file holds one branch, combined by :func:`mirror_average`);
    * the chunks of a batch, for both networks;
    * whole frames of a stream, with :meth:`map_ordered` (what :meth:`Odometry.stream` uses).

    A single image's depth, with nothing to overlap it with, runs on a second depth session with
    ``workers`` intra-op threads that do not spin (created on first use).

    Args:
        pose_path, depth_path: the fast path's files. size: ``(W, H)``. mirror_signs: the 6 signs of a
            mirrored pose, or None for a plain pose network. workers: threads (default 2).
    """

    backend = "onnx-int8"
    precision = "int8"

    def __init__(self, pose_path, depth_path, size, mirror_signs=None, workers: int = 2, manifest: dict | None = None):
        super().__init__(size, manifest)
        if workers < 1:
            raise UndeepvoError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.mirror_signs = None if mirror_signs is None else np.asarray(mirror_signs, dtype=np.float32)
        self.pose_session = cpu_session(pose_path, threads=1)
        self.depth_session = cpu_session(depth_path, threads=1)
        self._depth_path = depth_path
        self._depth_parallel = None
        self._parallel_lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="undeepvo-fast")
        self._local = threading.local()

    @classmethod
    def from_dir(cls, export_dir, workers: int | None = None) -> "FastModels":
        manifest = read_manifest(export_dir)
        fast = manifest.get("fast")
        if not fast:
            raise CheckpointError(f"{Path(export_dir) / MANIFEST}: no fast path in this export (write one with `undeepvo export --fast`)")
        if fast.get("runtime") != FAST_RUNTIME:
            raise CheckpointError(f"{Path(export_dir) / MANIFEST}: unknown fast runtime {fast.get('runtime')!r}")
        d = Path(export_dir)
        size = (manifest["input"]["width"], manifest["input"]["height"])
        return cls(d / fast["files"]["pose"], d / fast["files"]["depth"], size, fast["pose"].get("mirror_signs"),
                   fast.get("workers", 2) if workers is None else workers, manifest)

    # -- scheduling ------------------------------------------------------------------------------

    @property
    def _inline(self) -> bool:
        """True inside a :meth:`map_ordered` worker: the work of one call then stays on its thread."""
        return getattr(self._local, "inline", False)

    def call_inline(self, fn, *args):
        """``fn(*args)`` with this object's calls inside it single-threaded on this thread (as in
        a :meth:`map_ordered` worker): what one frame costs one core."""
        outer = self._inline
        self._local.inline = True
        try:
            return fn(*args)
        finally:
            self._local.inline = outer

    def _run_all(self, jobs: list) -> list:
        """Run the zero-argument callables ``jobs`` at once (the last on this thread); their results in order."""
        if self._inline or self.workers == 1 or len(jobs) == 1:
            return [job() for job in jobs]
        futures = [self._pool.submit(job) for job in jobs[:-1]]
        last = jobs[-1]()
        return [f.result() for f in futures] + [last]

    def map_ordered(self, fn, items):
        """Yield ``fn(item)`` for each of ``items``, in order, with up to ``workers`` calls running
        at once on the worker threads (inside a call, this object's methods run single-threaded).
        ``items`` is read ahead by at most ``workers`` items."""
        if self._inline:  # already on a worker: waiting for the pool from here could deadlock it
            yield from (fn(item) for item in items)
            return
        pending = collections.deque()
        for item in items:
            pending.append(self._pool.submit(self.call_inline, fn, item))
            if len(pending) >= self.workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()

    def close(self) -> None:
        """Stop the worker threads (idle ones also end with the interpreter)."""
        self._pool.shutdown(wait=True)

    # -- networks --------------------------------------------------------------------------------

    def _branch(self, frame_k: np.ndarray, frame_k1: np.ndarray) -> np.ndarray:
        return self.pose_session.run(["pose"], {"frame_k": frame_k, "frame_k1": frame_k1})[0]

    def _pose_chunk(self, frame_k: np.ndarray, frame_k1: np.ndarray) -> np.ndarray:
        """Pose of a chunk of pairs on this thread: both passes in one batch of ``2 n``."""
        if self.mirror_signs is None:
            return self._branch(frame_k, frame_k1)
        n = len(frame_k)
        both = self._branch(np.concatenate([frame_k, frame_k[..., ::-1]]), np.concatenate([frame_k1, frame_k1[..., ::-1]]))
        return mirror_average(both[:n], both[n:], self.mirror_signs)

    def _run_pose(self, frame_k, frame_k1):
        if len(frame_k) == 1 and self.mirror_signs is not None and not self._inline and self.workers > 1:
            # One pair: its two passes are the only independent work, one per thread.
            flipped_k, flipped_k1 = (np.ascontiguousarray(x[..., ::-1]) for x in (frame_k, frame_k1))
            direct, mirrored = self._run_all([lambda: self._branch(frame_k, frame_k1), lambda: self._branch(flipped_k, flipped_k1)])
            return mirror_average(direct, mirrored, self.mirror_signs)
        parts = _chunks(len(frame_k), 1 if self._inline else self.workers)
        return np.concatenate(self._run_all([lambda s=s: self._pose_chunk(frame_k[s], frame_k1[s]) for s in parts]))

    def _run_depth(self, image):
        if len(image) == 1 and not self._inline and self.workers > 1:
            return self._parallel_depth_session().run(["depth"], {"image": image})[0]
        parts = _chunks(len(image), 1 if self._inline else self.workers)
        return np.concatenate(self._run_all([lambda s=s: self.depth_session.run(["depth"], {"image": image[s]})[0] for s in parts]))

    def _parallel_depth_session(self):
        with self._parallel_lock:
            if self._depth_parallel is None:
                self._depth_parallel = cpu_session(self._depth_path, threads=self.workers, spin=False)
            return self._depth_parallel

    def step(self, previous: np.ndarray | None, frame: np.ndarray, with_depth: bool = True):
        """One frame of a stream on this thread: ``(pose (1, 6) of (previous, frame) or None,
        depth (1, 1, H, W) or None)``; with :meth:`map_ordered`, frames overlap each other."""
        pose = None if previous is None else self.pose(previous, frame)
        return pose, (self.depth(frame) if with_depth else None)
