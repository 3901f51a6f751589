"""The training loop: one plain PyTorch loop for a single CPU process and for multi-GPU DDP.

Exact resume: every random choice of a sample comes from ``(seed, epoch, index)`` (see
:class:`~undeepvo.data.dataset.StereoPairDataset`), the sample order from PyTorch's
DistributedSampler (``seed + epoch``), and everything else that changes during training (weights,
Adam moments, scheduler, grad scaler, step, epoch, position inside the epoch, bad-step counter,
torch RNG states) is in the checkpoint. A run resumed from a checkpoint therefore computes the
same steps as one that was never interrupted.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
import warnings
from pathlib import Path

import torch
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import DataLoader

from undeepvo.config import validate_config
from undeepvo.errors import ConfigError, DataError, TrainingDiverged
from undeepvo.losses.undeepvo import TERMS, UnDeepVOLoss
from undeepvo.models.undeepvo import IMAGE_KEYS, UnDeepVO
from undeepvo.training.checkpoint import load_checkpoint, load_state_checked, save_checkpoint
from undeepvo.training.distributed import DistInfo, all_finite, barrier, cleanup, init_distributed
from undeepvo.training.sampler import ResumableDistributedSampler
from undeepvo.utils.progress import Progress


# Measured steps after which a time-budgeted run (re)plans its total number of steps.
REPLAN_AT = (6, 20, 100, 300)


def step_lr_factor(step: int, total_steps: int, every: float = 0.2) -> float:
    """The paper's schedule: the learning rate halves every ``every * total_steps`` iterations."""
    period = max(1, int(round(total_steps * every)))
    return 0.5 ** (step // period)


def resolve_sequences(root: Path, config: dict) -> tuple[list[str], list[str]]:
    """Training and validation sequence names, from the config or the synth manifest."""
    data = config["data"]
    train, val = data["train_sequences"], data["val_sequences"]
    manifest = root / "synth.json"
    if (train is None or val is None) and manifest.is_file():
        info = json.loads(manifest.read_text())
        train = train if train is not None else info.get("train_sequences")
        val = val if val is not None else info.get("test_sequences")
    seq_dir = root / "sequences"
    if not seq_dir.is_dir():
        raise DataError(f"{seq_dir}: folder not found (is --data the root of a KITTI odometry layout?)")
    available = sorted(p.name for p in seq_dir.iterdir() if p.is_dir())
    val = list(val) if val is not None else []
    train = list(train) if train is not None else [s for s in available if s not in val]
    for name in train + val:
        if name not in available:
            raise DataError(f"{seq_dir / name}: sequence folder not found (have: {', '.join(available)})")
    if not train:
        raise DataError(f"{seq_dir}: no training sequences")
    return train, val


def reference_camera(cameras):
    """The camera stored as ``train_camera`` for focal-length normalisation at inference.

    Sequences may differ slightly (KITTI 00-02, 03 and 04-10 have fx 718.9, 721.5 and 707.1 px);
    the losses use each sample's own K, and inference normalises by the median camera.
    """
    import numpy as np

    from undeepvo.geometry.camera import Camera

    median = lambda attr: float(np.median([getattr(c, attr) for c in cameras]))  # noqa: E731
    first = cameras[0]
    return Camera(median("fx"), median("fy"), median("cx"), median("cy"), first.width, first.height)


class Trainer:
    """Owns the model, optimizer, data and run folder of one training run.

    Args:
        config: resolved config (see :mod:`undeepvo.config`); ``config["data"]["root"]`` must be set.
        out_dir: run folder; ``checkpoints/last.pt``, ``config.json`` and TensorBoard logs go here.
        resume: continue from ``out_dir/checkpoints/last.pt`` (its config wins).
        device: "cpu", "cuda" or None (auto).
        progress: show a progress bar on rank 0.
    """

    def __init__(self, config: dict, out_dir, resume: bool = False, device: str | None = None, progress: bool = True):
        self.out_dir = Path(out_dir)
        self.ckpt_path = self.out_dir / "checkpoints" / "last.pt"
        self.dist: DistInfo = init_distributed(device)
        self.payload = None
        if resume:
            if not self.ckpt_path.is_file():
                raise ConfigError(f"--resume: {self.ckpt_path} not found (nothing to resume)")
            self.payload = load_checkpoint(self.ckpt_path)
            config = self.payload["config"]
        validate_config(config)
        self.config = config
        self.tcfg = config["train"]
        self.show_progress = progress and self.dist.is_main
        if self.tcfg["threads"]:
            torch.set_num_threads(int(self.tcfg["threads"]))
        if self.tcfg["precision"] == "fp16" and self.dist.device.type != "cuda":
            raise ConfigError("train.precision=fp16 needs a CUDA GPU; use bf16 or fp32 on the CPU")
        self.step, self.epoch, self.epoch_step, self.bad_steps = 0, 0, 0, 0
        self.total_steps: int | None = None
        self.last_val: dict = {}
        torch.manual_seed(self.tcfg["seed"])
        self._build_data()
        self._build_model()
        if self.payload is not None:
            self._restore(self.payload)
        self.writer = None

    # -- construction ----------------------------------------------------------------------

    def _build_data(self) -> None:
        from undeepvo.data.dataset import StereoPairDataset  # heavy-ish, and only needed here

        data = self.config["data"]
        if not data["root"]:
            raise ConfigError("data.root is not set (give --data DIR)")
        self.root = Path(data["root"])
        self.train_sequences, self.val_sequences = resolve_sequences(self.root, self.config)
        self.dataset = StereoPairDataset(
            self.root,
            self.train_sequences,
            size=tuple(data["size"]),
            augment=data["augment"],
            photometric_prob=data["photometric_prob"],
            rotation_aug=data["rotation_aug"],
            turn_fraction=data["turn_fraction"],
            reverse_prob=data["reverse_prob"],
            flip_prob=data["flip_prob"],
            cache=data["cache"],
            seed=self.tcfg["seed"],
            cameras=tuple(data["cameras"]),
        )
        self.sampler = ResumableDistributedSampler(
            self.dataset, num_replicas=self.dist.world_size, rank=self.dist.rank, seed=self.tcfg["seed"]
        )
        self.loader = DataLoader(
            self.dataset,
            batch_size=self.tcfg["batch_size"],
            sampler=self.sampler,
            num_workers=data["num_workers"],
            drop_last=True,
            pin_memory=self.dist.device.type == "cuda",
            persistent_workers=False,
        )
        self.steps_per_epoch = len(self.sampler) // self.tcfg["batch_size"]
        if self.steps_per_epoch == 0:
            raise DataError(
                f"{self.root}: {len(self.dataset)} training pairs are fewer than one batch per process "
                f"(batch {self.tcfg['batch_size']} x {self.dist.world_size} processes)"
            )
        self.train_camera = reference_camera(self.dataset.cameras)

    def _build_model(self) -> None:
        dev = self.dist.device
        self.model = UnDeepVO(self.config).to(dev)
        if self.tcfg["channels_last"]:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.loss_fn = UnDeepVOLoss(self.config["loss"])
        if self.dist.distributed:
            if dev.type == "cuda":
                # One set of BatchNorm statistics over the global batch (NCCL only; on CPU, gloo
                # ranks keep their own statistics and DDP broadcasts rank 0's every forward).
                self.model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.model)
            unused = self.config["loss"]["num_scales"] < 4
            self.ddp = DDP(self.model, device_ids=[dev.index] if dev.type == "cuda" else None, find_unused_parameters=unused)
        else:
            self.ddp = self.model
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.tcfg["lr"], betas=tuple(self.tcfg["betas"]))
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer,
            lambda step: step_lr_factor(step, self.total_steps, self.tcfg["lr_halvings_every"]) if self.total_steps else 1.0,
        )
        self.scaler = torch.amp.GradScaler(dev.type, enabled=self.tcfg["precision"] == "fp16")

    def _restore(self, payload: dict) -> None:
        load_state_checked(self.model.depth_net, payload["models"]["depth"], self.ckpt_path, "depth network")
        load_state_checked(self.model.pose_net, payload["models"]["pose"], self.ckpt_path, "pose network")
        self.optimizer.load_state_dict(payload["optimizer"])
        self.scheduler.load_state_dict(payload["scheduler"])
        self.scaler.load_state_dict(payload["scaler"])
        self.step, self.epoch, self.epoch_step = payload["step"], payload["epoch"], payload["epoch_step"]
        self.bad_steps = payload["bad_steps"]
        self.total_steps = payload["total_steps"]
        self.last_val = payload.get("val", {})
        rng = payload["rng"]
        torch.set_rng_state(rng["torch"])
        if torch.cuda.is_available() and rng.get("cuda"):
            torch.cuda.set_rng_state_all(rng["cuda"])

    # -- checkpoints -----------------------------------------------------------------------

    def state(self) -> dict:
        cam = self.train_camera
        return {
            "config": self.config,
            "models": {"depth": self.model.depth_net.state_dict(), "pose": self.model.pose_net.state_dict()},
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "epoch_step": self.epoch_step,
            "total_steps": self.total_steps,
            "bad_steps": self.bad_steps,
            "train_camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width, "height": cam.height},
            "val": self.last_val,
            "rng": {
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            },
        }

    def save(self) -> None:
        if self.dist.is_main:
            save_checkpoint(self.ckpt_path, self.state())

    # -- one step --------------------------------------------------------------------------

    def _autocast(self):
        precision = self.tcfg["precision"]
        if precision == "fp32":
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if precision == "bf16" else torch.float16
        return torch.autocast(device_type=self.dist.device.type, dtype=dtype)

    def _to_device(self, batch: dict) -> dict:
        out = {}
        for key, value in batch.items():
            value = value.to(self.dist.device, non_blocking=True)
            if key in IMAGE_KEYS and self.tcfg["channels_last"]:
                value = value.contiguous(memory_format=torch.channels_last)
            out[key] = value
        return out

    def compute_loss(self, batch: dict):
        """Forward both networks and the full loss. Returns ``(total, terms, visuals, depths)``."""
        with self._autocast():
            depths, poses = self.ddp(batch)
        images = {k: batch[k] for k in IMAGE_KEYS}
        total, terms, visuals = self.loss_fn(images, depths, poses, batch["K"], batch["baseline"])
        return total, terms, visuals, depths

    def train_step(self, batch: dict) -> tuple[bool, torch.Tensor, dict, dict, dict]:
        """One optimisation step; returns ``(applied, loss, terms, visuals, depths)``.

        The step is skipped on every rank when the loss or the gradients are not finite on any.
        """
        self.optimizer.zero_grad(set_to_none=True)
        total, terms, visuals, depths = self.compute_loss(batch)
        if not all_finite(total, self.dist):
            return False, total, terms, visuals, depths
        self.scaler.scale(total).backward()
        self.scaler.unscale_(self.optimizer)
        clip = self.tcfg["grad_clip"]
        params = [p for p in self.model.parameters() if p.grad is not None]
        norm = torch.nn.utils.clip_grad_norm_(params, clip if clip else float("inf"))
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

    # -- the loop --------------------------------------------------------------------------

    def _plan_from_budget(self, minutes: float, seconds_per_step: float) -> int:
        """Total steps that fit in the rest of a ``minutes`` budget at the measured speed."""
        budget = minutes * 60.0 - (time.perf_counter() - self._start_time)
        return self.step + max(1, int(budget / seconds_per_step))

    def run(self, steps: int | None = None, minutes: float | None = None) -> dict:
        """Train until ``steps`` total steps, or for ``minutes`` of wall clock, or ``train.epochs``.

        Returns a summary dict (steps, epochs, seconds, samples/s, last validation).
        """
        steps = steps if steps is not None else self.tcfg["steps"]
        minutes = minutes if minutes is not None else self.tcfg["minutes"]
        self._start_time = time.perf_counter()
        if self.dist.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "config.json").write_text(json.dumps(self.config, indent=2) + "\n")
            self.writer = _open_writer(self.out_dir / "tensorboard")
        if steps is not None:
            self.total_steps = int(steps)  # also extends (or shortens) a resumed run's schedule
        elif self.total_steps is None and minutes is None:
            self.total_steps = int(self.tcfg["epochs"]) * self.steps_per_epoch
        # Otherwise: a resumed run keeps its planned total; a fresh run with a time budget plans
        # its total from the measured speed of its first steps (the LR schedule needs a length).
        deadline = self._start_time + minutes * 60.0 if minutes is not None else None
        planning = self.total_steps is None and minutes is not None
        bar = Progress(self.total_steps, "train", unit="step", enabled=self.show_progress)
        bar.n = self.step
        samples, measured_steps = 0, 0
        t_measure, n_measure = None, 0  # start of the current speed window (time, measured steps)
        try:
            while self.total_steps is None or self.step < self.total_steps:
                self.dataset.set_epoch(self.epoch)
                self.sampler.set_epoch(self.epoch)
                self.sampler.set_start_index(self.epoch_step * self.tcfg["batch_size"])
                for batch in self.loader:
                    t0 = time.perf_counter()
                    batch = self._to_device(batch)
                    applied, total, terms, visuals, depths = self.train_step(batch)
                    self.epoch_step += 1
                    if applied:
                        self.step += 1
                        self.bad_steps = 0
                        self.scheduler.step()
                    else:
                        self._bad_step(total)
                        continue
                    samples += self.tcfg["batch_size"] * self.dist.world_size
                    measured_steps += 1
                    if measured_steps == 2:
                        t_measure, n_measure = time.perf_counter(), 2  # skip the first (warm-up) steps
                    if planning and measured_steps in REPLAN_AT:
                        # The LR schedule needs a length from the first steps, but those are the
                        # slowest (allocator and thread warm-up): planned from steps 3-6 only, a
                        # 58-minute budget ended after 42. Re-plan from the speed since the last
                        # plan while the LR is still at its first value, so the schedule stays
                        # the paper's.
                        now = time.perf_counter()
                        per_step = (now - t_measure) / (measured_steps - n_measure)
                        t_measure, n_measure = now, measured_steps
                        planned = self._plan_from_budget(minutes, per_step)
                        if self.total_steps is None or self.step < planned * self.tcfg["lr_halvings_every"]:
                            self.total_steps = planned
                            bar.total = self.total_steps
                    bar.update(1, loss=float(total.detach()), lr=self.optimizer.param_groups[0]["lr"])
                    self._log(total, terms, visuals, depths, batch, time.perf_counter() - t0)
                    if self.step % self.tcfg["checkpoint_every"] == 0:
                        self.save()
                    if self.val_sequences and self.tcfg["val_every"] and self.step % self.tcfg["val_every"] == 0:
                        self.validate()
                    out_of_time = deadline is not None and time.perf_counter() >= deadline
                    if (self.total_steps is not None and self.step >= self.total_steps) or out_of_time:
                        break
                else:
                    self.epoch += 1
                    self.epoch_step = 0
                    continue
                if deadline is not None and time.perf_counter() >= deadline:
                    break
            if self.val_sequences and (not self.last_val or self.last_val.get("step") != self.step):
                self.validate()
            self.save()
        finally:
            bar.close()
            if self.writer is not None:
                self.writer.close()
            barrier(self.dist)
        seconds = time.perf_counter() - self._start_time
        summary = {
            "step": self.step,
            "total_steps": self.total_steps,
            "epoch": self.epoch,
            "seconds": seconds,
            "samples_per_s": samples / seconds if seconds > 0 else 0.0,
            "val": self.last_val,
            "checkpoint": str(self.ckpt_path),
        }
        if self.dist.is_main:
            (self.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        return summary

    def _bad_step(self, total: torch.Tensor) -> None:
        self.bad_steps += 1
        if self.dist.is_main:
            warnings.warn(
                f"step {self.step + 1}: non-finite loss or gradient ({float(total.detach()):.4g}); step skipped "
                f"({self.bad_steps}/{self.tcfg['max_bad_steps']} in a row)",
                RuntimeWarning,
                stacklevel=2,
            )
        if self.bad_steps >= self.tcfg["max_bad_steps"]:
            kept = f"the last good checkpoint is kept at {self.ckpt_path}" if self.ckpt_path.is_file() else "no checkpoint was written yet"
            raise TrainingDiverged(
                f"{self.bad_steps} consecutive non-finite steps at step {self.step + 1}; training stopped "
                f"({kept}). Try a lower train.lr, train.precision=fp32, or check the data."
            )

    # -- logging and validation ------------------------------------------------------------

    def _log(self, total, terms, visuals, depths, batch, step_seconds: float) -> None:
        if self.writer is None:
            return
        if self.step % self.tcfg["log_every"] == 0:
            self.writer.add_scalar("loss/total", float(total.detach()), self.step)
            for name in TERMS:
                self.writer.add_scalar(f"loss/{name}", float(terms[name]), self.step)
            self.writer.add_scalar("lr", self.optimizer.param_groups[0]["lr"], self.step)
            self.writer.add_scalar("samples_per_s", self.tcfg["batch_size"] * self.dist.world_size / step_seconds, self.step)
        if self.tcfg["image_every"] and self.step % self.tcfg["image_every"] == 0:
            from undeepvo.utils.visualize import colorize_depth

            self.writer.add_image("image/left_k", batch["left_k"][0].float().cpu(), self.step)
            self.writer.add_image("depth/left_k", colorize_depth(depths["left_k"][0][0, 0].detach().float().cpu()), self.step)
            for name, image in visuals.items():
                self.writer.add_image(f"warped/{name}", image[0].clamp(0, 1).cpu(), self.step)

    def validate(self) -> dict:
        """Depth and pose error on the held-out sequences (GT used for reporting only)."""
        if not self.dist.is_main:
            barrier(self.dist)
            return {}
        from undeepvo.training.validate import validate_sequences

        self.model.eval()
        try:
            metrics = validate_sequences(
                self.model.depth_net, self.model.pose_net, self.root, self.val_sequences, self.train_camera,
                tuple(self.config["data"]["cameras"]), self.dist.device, self.tcfg["val_frames"],
            )
        finally:
            self.model.train()
        metrics["step"] = self.step
        self.last_val = metrics
        if self.writer is not None:
            for key, value in metrics.items():
                if isinstance(value, (int, float)) and key != "step":
                    self.writer.add_scalar(f"val/{key}", value, self.step)
        barrier(self.dist)
        return metrics


def _open_writer(path: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(path))


def train(config: dict, out_dir, resume: bool = False, steps=None, minutes=None, device=None, progress=True) -> dict:
    """Build a :class:`Trainer`, run it, and leave the process group."""
    trainer = Trainer(config, out_dir, resume=resume, device=device, progress=progress)
    try:
        return trainer.run(steps=steps, minutes=minutes)
    finally:
        cleanup(trainer.dist)
