"""One optimisation step of UnDeepVO, eager or compiled: the trainer and the training bench share it.

The fast path compiles the whole loss and both networks with ``torch.compile`` (inductor). On a
2-core CPU the loss is hundreds of small element-wise, SSIM and sampling ops that each read and
write whole images; fused, it costs a fraction, and what is optimised does not change (the compiled
step matches eager to float32 rounding, see ``tests/test_step.py``). In the networks, oneDNN runs
the convolutions either way; compiling fuses the BatchNorm, activation and padding around them
(cpu preset, bf16, Zen 4, interleaved: 0.559 -> 0.493 s a step over the compiled loss alone).

Compilation happens at the first call: on 2 cores about 2 minutes for the loss and 3 more for the
networks with a cold inductor cache (most of it gcc), far less with the on-disk cache of an earlier
run. The loss stacks the pairs that share a computation along the batch (losses/undeepvo.py): a
quarter of the ops, and half its compile time (251 -> 122 s on a Zen 4, same step time). When
compiling fails (no C++ compiler, an unsupported backend), the step warns once and runs eagerly:
a missing compiler never stops training.
"""

from __future__ import annotations

import os
import time
import warnings
from pathlib import Path

import torch

from undeepvo.models.undeepvo import IMAGE_KEYS
from undeepvo.training.distributed import DistInfo, all_finite
from undeepvo.utils.precision import autocast_context


def adam(parameters, train_config: dict) -> torch.optim.Adam:
    """The paper's optimizer (Adam, ``train.lr``, ``train.betas``), in its fused implementation:
    one kernel over all parameters instead of several per tensor. Same update to float32 rounding
    (7e-9 apart after 30 steps), 10.0 -> 2.7 ms a step for the cpu preset's 2.9 M parameters and
    94 -> 24 ms for the paper preset's 36 M (2-core Zen 4)."""
    return torch.optim.Adam(parameters, lr=train_config["lr"], betas=tuple(train_config["betas"]), fused=True)


COMPILE_CHOICES = ("auto", True, False)
# "auto" compiles runs of at least this many steps (or budgets of at least this many minutes):
# below that, the minutes of compilation are not won back. Measured on 2 idle cores, cpu preset
# (undeepvo bench): fp32 eager 5.95, compiled 7.33 samples/s (0.126 s saved a step at batch 4)
# after 176 s of compiling (265 s inside a training run): even after ~1,400-2,100 steps, or ~24
# minutes. bf16 on an AMX CPU: eager 0.514, compiled 0.393 s a step after ~225 s: even at ~1,900.
AUTO_COMPILE_MIN_STEPS = 3000
AUTO_COMPILE_MIN_MINUTES = 30.0


def should_compile(setting, total_steps: int | None, minutes: float | None) -> bool:
    """Resolve ``train.compile`` ("auto", true or false) for a run of this length."""
    if setting not in COMPILE_CHOICES:
        raise ValueError(f"train.compile must be auto, true or false, got {setting!r}")
    if setting != "auto":
        return bool(setting)
    if minutes is not None:
        return minutes >= AUTO_COMPILE_MIN_MINUTES
    return total_steps is not None and total_steps >= AUTO_COMPILE_MIN_STEPS


COMPILE_CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"  # inductor's FX graph, AOT autograd and kernel caches live here


def compile_cache_dir(setting: str | None = None) -> Path:
    """The folder of the compile cache: ``setting`` (``train.compile_cache``) when given, else
    ``$XDG_CACHE_HOME/undeepvo/inductor`` (``~/.cache/undeepvo/inductor``). torch's own default,
    ``/tmp/torchinductor_$USER``, is lost to every reboot or /tmp cleaner, and with it the minutes of
    a cold compile."""
    if setting:
        return Path(setting).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "undeepvo" / "inductor"


def use_compile_cache(setting: str | None = None) -> Path:
    """Point inductor's on-disk caches at :func:`compile_cache_dir` before the first compile, and
    return the folder in use. A ``TORCHINDUCTOR_CACHE_DIR`` set in the environment to another folder
    than torch's default wins; torch's default is replaced, since inductor writes it into the
    environment itself as soon as anything asks for its cache folder (importing the trainer's
    modules does). The FX graph and AOT autograd caches, on by default in torch 2.13, are switched
    on explicitly: a warm start then skips inductor and gcc, and only Dynamo's tracing is left."""
    import torch._functorch.config as functorch_config
    import torch._inductor.config as inductor_config
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    given = os.environ.get(COMPILE_CACHE_ENV)
    if given is None or os.path.abspath(given) == os.path.abspath(default_cache_dir()):
        folder = compile_cache_dir(setting)
        folder.mkdir(parents=True, exist_ok=True)
        os.environ[COMPILE_CACHE_ENV] = str(folder)
    inductor_config.fx_graph_cache = True
    # Both switches are guarded: the supported torch range (2.11-2.14) does not have all of them.
    if hasattr(functorch_config, "enable_autograd_cache"):
        functorch_config.enable_autograd_cache = True
    # The networks' graph holds custom autograd Functions (models/layers.py _BatchNormRows), for
    # which AOT autograd bypasses its cache unless told they are safe to key by their graph: without
    # this every warm start traced the networks' joint graph again (torch 2.13, counted with
    # torch._dynamo.utils.counters: autograd_cache_bypass). The cost: an edit of such a Function's
    # backward alone does not change the cache key, so clear the folder after editing one.
    if hasattr(functorch_config, "autograd_cache_allow_custom_autograd_functions"):
        functorch_config.autograd_cache_allow_custom_autograd_functions = True
    return Path(os.environ[COMPILE_CACHE_ENV])


class TrainStep:
    """Forward both networks, the full UnDeepVO loss, backward, clip, optimizer step.

    Args:
        network: the module to call on a batch (the model, or its DDP wrapper).
        parameters_of: the unwrapped model, whose parameters are clipped.
        loss_fn: an :class:`~undeepvo.losses.undeepvo.UnDeepVOLoss`.
        optimizer, scaler: the optimizer and a ``torch.amp.GradScaler`` (enabled for fp16 only).
        precision: "fp32", "bf16" or "fp16" (autocast of the networks; the loss is always fp32).
        dist: process-group info (every rank must agree on skipping a non-finite step).
        grad_clip: max global gradient norm, or None.
        compile: compile the loss and ``network`` (see the module docstring).

    Call it with a batch of ``(B, 3, H, W)`` images under :data:`IMAGE_KEYS` plus ``K`` ``(B, 3, 3)``
    and ``baseline`` ``(B,)``; it returns ``(applied, total, terms, visuals, depths)``.
    """

    def __init__(self, network, parameters_of, loss_fn, optimizer, scaler, *, precision: str, dist: DistInfo,
                 grad_clip: float | None, compile: bool = False):
        self.network, self.loss_fn = network, loss_fn
        self.model = parameters_of
        self.optimizer, self.scaler = optimizer, scaler
        self.precision, self.dist, self.grad_clip = precision, dist, grad_clip
        self.compiled = bool(compile)
        self.compile_seconds: float | None = None  # duration of the first (compiling) call
        # dynamic=False: one graph per image size. A second size in one process (the bench times both
        # presets) otherwise turns on automatic dynamic shapes, which inductor failed on (torch 2.13).
        self._loss = torch.compile(loss_fn, dynamic=False) if self.compiled else loss_fn
        # The wrapper shares the module's parameters; under DDP, compiling the wrapper keeps its
        # gradient hooks (torch's DDPOptimizer splits the graph at the gradient buckets).
        self._network = torch.compile(network, dynamic=False) if self.compiled else network

    def compute_loss(self, batch: dict):
        """``(total, terms, visuals, depths)`` for ``batch``, with gradients."""
        with autocast_context(self.precision, self.dist.device.type):
            depths, poses = self._network(batch)
        # The loss's images in NCHW (a no-op for the trainer's batches, which stay NCHW even when the
        # networks are channels_last: their first convolutions take either layout). Inductor's fused
        # loss loops over channels_last 3-channel images ran 1.57x slower (cpu preset, Zen 5: 68 ->
        # 107 ms forward + backward) and the whole compiled step 216 -> 191 ms.
        images = {k: batch[k].contiguous() for k in IMAGE_KEYS}
        # Pixel masks only where the data has masked pixels (StereoPairDataset.has_masks).
        masks = {"left": batch["mask_left"], "right": batch["mask_right"]} if "mask_left" in batch else None
        total, terms, visuals = self._loss(images, depths, poses, batch["K"], batch["baseline"], masks)
        return total, terms, visuals, depths

    def _first_compiled_loss(self, batch: dict):
        """The first compiled call, which compiles; falls back to eager (warning once) if that fails."""
        start = time.perf_counter()
        try:
            result = self.compute_loss(batch)
            self.scaler.scale(result[0]).backward()  # the backward graph is compiled here too
        except Exception as exc:  # noqa: BLE001 - any compiler failure means: run eagerly
            warnings.warn(
                f"torch.compile failed ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
                "training continues eagerly (set train.compile=false to skip the attempt)",
                RuntimeWarning,
                stacklevel=3,
            )
            self.compiled = False
            self._loss, self._network = self.loss_fn, self.network
            self.optimizer.zero_grad(set_to_none=True)
            result = self.compute_loss(batch)
            self.scaler.scale(result[0]).backward()
        self.compile_seconds = time.perf_counter() - start
        return result

    def __call__(self, batch: dict):
        self.optimizer.zero_grad(set_to_none=True)
        if self.compiled and self.compile_seconds is None:
            total, terms, visuals, depths = self._first_compiled_loss(batch)
            backward_done = True
        else:
            total, terms, visuals, depths = self.compute_loss(batch)
            backward_done = False
        if not all_finite(total, self.dist):
            return False, total, terms, visuals, depths
        if not backward_done:
            self.scaler.scale(total).backward()
        self.scaler.unscale_(self.optimizer)
        params = [p for p in self.model.parameters() if p.grad is not None]
        norm = torch.nn.utils.clip_grad_norm_(params, self.grad_clip if self.grad_clip else float("inf"))
        if self.scaler.is_enabled():
            # GradScaler skips steps with inf/nan gradients itself and lowers the scale.
            self.scaler.step(self.optimizer)
            self.scaler.update()
            return True, total, terms, visuals, depths
        if not all_finite(norm, self.dist):
            self.optimizer.zero_grad(set_to_none=True)
            return False, total, terms, visuals, depths
        self.optimizer.step()
        return True, total, terms, visuals, depths
