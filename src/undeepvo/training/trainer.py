"""The training loop: one plain PyTorch loop for a single CPU process and for multi-GPU DDP.

Exact resume: every random choice of a sample comes from ``(seed, epoch, index)`` (see
:class:`~undeepvo.data.dataset.StereoPairDataset`), the sample order from PyTorch's
DistributedSampler (``seed + epoch``), and everything else that changes during training (weights,
Adam moments, scheduler, grad scaler, step, epoch, position inside the epoch, bad-step counter,
torch RNG states) is in the checkpoint. A run resumed from a checkpoint therefore computes the
same steps as one that was never interrupted.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import torch
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import DataLoader

from undeepvo.config import complete_config, resolve_config, validate_config
from undeepvo.data.kitti_raw import drive_name, find_drives, is_raw_root, open_drives
from undeepvo.errors import ConfigError, DataError, TrainingDiverged
from undeepvo.losses.undeepvo import TERMS, UnDeepVOLoss
from undeepvo.models.undeepvo import UnDeepVO
from undeepvo.models.checkpoint import (
    load_checkpoint,
    load_model_state,
    load_resized_model_state,
    model_payload,
    save_checkpoint,
)
from undeepvo.training.distributed import DistInfo, barrier, cleanup, init_distributed
from undeepvo.training.interrupt import StopSignals, interrupted
from undeepvo.training.run_folder import check_run_folder, clear_run_folder, with_absolute_paths
from undeepvo.training.sampler import ResumableDistributedSampler
from undeepvo.training.step import TrainStep, adam, should_compile, use_compile_cache
from undeepvo.utils.precision import resolve_precision
from undeepvo.utils.progress import Progress


# Measured steps after which a time-budgeted run (re)plans its total number of steps; after the
# last of them it replans every REPLAN_EVERY steps, from the speed of the last REPLAN_WINDOW.
REPLAN_AT = (6, 20, 100, 300)
REPLAN_EVERY = 200
REPLAN_WINDOW = 600


def step_lr_factor(step: int, total_steps: int, every: float = 0.2) -> float:
    """The paper's schedule: the learning rate halves every ``every * total_steps`` iterations."""
    return 0.5 ** (step // halving_period(total_steps, every))


def halving_period(total_steps: int, every: float = 0.2) -> int:
    """Steps between two LR halvings of a ``total_steps`` schedule."""
    return max(1, int(round(total_steps * every)))


def count_halvings(step: int, total_steps: int, done: int, every: float = 0.2) -> int:
    """LR halvings after ``step`` of a schedule whose planned length may change (time budgets).

    For a fixed ``total_steps`` this is :func:`step_lr_factor`'s count, ``step // period``. When
    a replan shortens the schedule, the halvings it has now passed happen at once; when one
    lengthens it, the ``done`` halvings stay done (the LR never goes back up) and the later ones
    move out.
    """
    return max(done, step // halving_period(total_steps, every))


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


def resolve_drives(root: Path, config: dict) -> tuple[list, list[str]]:
    """Training drives (opened) and validation drive names of a KITTI raw root.

    ``data.drives`` names the training drives (default: every drive with both cameras except the
    validation ones); ``data.val_sequences`` the validation drives, scored against their oxts.
    """
    data = config["data"]
    cameras = tuple(data["cameras"])
    val = [drive_name(d) for d in data["val_sequences"] or []]
    names = [drive_name(d) for d in data["drives"]] if data.get("drives") else [
        d for d in find_drives(root, cameras) if d not in val]
    for name in val:
        if not (root / name).is_dir():
            raise DataError(f"{root / name}: validation drive folder not found (data.val_sequences)")
    return open_drives(root, names, cameras), val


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


class BudgetPlan:
    """Plans a run's total steps so that it ends at a wall-clock budget.

    The LR schedule needs a length from the first steps, but those are the slowest (allocator and
    thread warm-up, compilation): planned from steps 3-6 only, a 58-minute budget ended after 42.
    And the speed drifts later on (a shared host's 0.47 s/step became 0.55 after 3,000 steps): a
    plan frozen at step 300 overshot by 12 %, and the run stopped at 89 % of its schedule, with
    half the planned steps at the last LR. So the plan is remade at each step of
    :data:`REPLAN_AT` (from the speed since the last plan), then every :data:`REPLAN_EVERY` steps
    (from the speed of the last :data:`REPLAN_WINDOW`), up to the end. Elapsed time, compilation
    included, is taken off the budget. A new total moves only the halvings still to come
    (:class:`Trainer` counts the ones done), so the LR never goes back up.
    """

    def __init__(self, minutes: float, start_time: float):
        self.seconds = minutes * 60.0
        self.start_time = start_time
        self.measured = 0  # applied steps seen by observe()
        self.marks: list[tuple[float, int]] = []  # (time, measured steps) at step 2 and each plan

    def over(self) -> bool:
        return time.perf_counter() >= self.start_time + self.seconds

    def observe(self, step: int, total_steps: int | None) -> int | None:
        """After each applied step: the (re)planned total, or ``total_steps`` unchanged."""
        self.measured += 1
        if self.measured == 2:
            self.marks.append((time.perf_counter(), 2))  # the first step (warm-up, compiling) is not a speed
        late = self.measured > REPLAN_AT[-1] and (self.measured - REPLAN_AT[-1]) % REPLAN_EVERY == 0
        if self.measured not in REPLAN_AT and not late:
            return total_steps
        now = time.perf_counter()
        # Early plans use the speed since the last plan; late ones the oldest mark in the window.
        since = self.marks[-1] if not late else next(m for m in self.marks if self.measured - m[1] <= REPLAN_WINDOW)
        per_step = (now - since[0]) / (self.measured - since[1])
        self.marks.append((now, self.measured))
        remaining = self.seconds - (now - self.start_time)
        return step + max(1, int(remaining / per_step))


class Trainer:
    """Owns the model, optimizer, data and run folder of one training run.

    Args:
        config: resolved config (see :mod:`undeepvo.config`); ``config["data"]["root"]`` must be set.
        out_dir: run folder; ``checkpoints/last.pt``, ``config.json`` and TensorBoard logs go here.
        resume: continue from ``out_dir/checkpoints/last.pt`` (its config wins).
        device: "cpu", "cuda" or None (auto).
        progress: show a progress bar on rank 0.
        overwrite: replace an earlier run in ``out_dir`` (without it or ``resume``, one is refused;
            see :mod:`undeepvo.training.run_folder`).
        data_root: on resume, where the run's dataset is now (None: where it was).

    SIGINT and SIGTERM stop :meth:`run` after the current step with a checkpoint (see
    :mod:`undeepvo.training.interrupt`).
    """

    def __init__(self, config: dict, out_dir, resume: bool = False, device: str | None = None, progress: bool = True,
                 overwrite: bool = False, data_root=None):
        self.out_dir = Path(out_dir)
        self.ckpt_path = self.out_dir / "checkpoints" / "last.pt"
        # Before any rank builds anything (rank 0 writes only after DDP's first collective).
        inputs = {"--data": config["data"]["root"]} if not resume else None
        if inputs is not None and config["train"].get("init_from"):
            inputs["--finetune"] = config["train"]["init_from"]  # --overwrite must not delete it
        check_run_folder(self.out_dir, resume=resume, overwrite=overwrite, inputs=inputs)
        self.overwrite = overwrite
        self.dist: DistInfo = init_distributed(device)
        self.payload = None
        if resume:
            self.payload = load_checkpoint(self.ckpt_path)
            config = complete_config(self.payload["config"])
        config = with_absolute_paths(config, data_root, resumed=resume)
        validate_config(config)
        self.config = config
        self.tcfg = config["train"]
        self.show_progress = progress and self.dist.is_main
        if self.tcfg["threads"]:
            torch.set_num_threads(int(self.tcfg["threads"]))
        # "auto" resolves on this machine; summary.json records what it became.
        self.precision = resolve_precision(self.tcfg["precision"], self.dist.device.type)
        self.step, self.epoch, self.epoch_step, self.bad_steps = 0, 0, 0, 0
        self.total_steps: int | None = None
        self.lr_halvings = 0  # LR halvings done so far (the LR is lr * 0.5**lr_halvings)
        self.last_val: dict = {}
        self._val_cache: dict = {}  # resized validation frames, kept between validations
        torch.manual_seed(self.tcfg["seed"])
        self._build_data()
        self._build_model()
        if self.payload is not None:
            self._restore(self.payload)
        elif self.tcfg["init_from"]:
            self._initialise_from(Path(self.tcfg["init_from"]))
        self.writer = None

    # -- construction ----------------------------------------------------------------------

    def _build_data(self) -> None:
        from undeepvo.data.dataset import StereoPairDataset  # heavy-ish, and only needed here

        data = self.config["data"]
        if not data["root"]:
            raise ConfigError("data.root is not set (give --data DIR)")
        self.root = Path(data["root"])
        cameras = tuple(data["cameras"])
        if data.get("split"):  # configs of runs from before data.split have no such key
            from undeepvo.data.kitti_raw import split_sequences

            self.train_sequences = split_sequences(self.root, data["split"], "train", cameras)
            self.val_sequences = list(data["val_sequences"] or [])
        elif is_raw_root(self.root):
            self.train_sequences, self.val_sequences = resolve_drives(self.root, self.config)
        else:
            if data.get("drives"):
                raise ConfigError(f"data.drives names KITTI raw drives, but {self.root} is not a raw root "
                                  "(DATE/calib_cam_to_cam.txt and DATE/DATE_drive_NNNN_sync/ folders)")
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
            cameras=cameras,
            static_threshold=data["static_threshold"],
            static_keep=data["static_keep"],
            mask_bottom=data["mask_bottom"],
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
            # The networks' weights only: the batch stays NCHW for the loss (training/step.py), and
            # the first convolution of each network hands on channels_last activations.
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
        self.optimizer = adam(self.model.parameters(), self.tcfg)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer,
            lambda step: 0.5**self.lr_halvings,  # counted in _count_step: a replanned total moves later halvings only
        )
        self.scaler = torch.amp.GradScaler(dev.type, enabled=self.precision == "fp16")
        self._build_step(compile=False)  # run() compiles once it knows the run's length

    def _restore(self, payload: dict) -> None:
        load_model_state(payload, self.model.depth_net, self.model.pose_net, self.ckpt_path)
        self.optimizer.load_state_dict(payload["optimizer"])
        self.scheduler.load_state_dict(payload["scheduler"])
        self.scaler.load_state_dict(payload["scaler"])
        self.step, self.epoch, self.epoch_step = payload["step"], payload["epoch"], payload["epoch_step"]
        self.bad_steps = payload["bad_steps"]
        self.total_steps = payload["total_steps"]
        # Checkpoints before the count was stored had fixed schedules: step_lr_factor's count.
        fixed = count_halvings(self.step, self.total_steps, 0, self.tcfg["lr_halvings_every"]) if self.total_steps else 0
        self.lr_halvings = payload.get("lr_halvings", fixed)
        self.last_val = payload.get("val", {})
        rng = payload["rng"]
        torch.set_rng_state(rng["torch"])
        if torch.cuda.is_available() and rng.get("cuda"):
            torch.cuda.set_rng_state_all(rng["cuda"])

    def _initialise_from(self, path: Path) -> None:
        """Start from the weights of another run (fine-tuning): networks only, a fresh optimizer.

        At another input size than the checkpoint's, the depth network (fully convolutional) and
        the pose network's convolutions carry over; the pose network's first fully connected
        layers, whose input is the size of its last feature map, start afresh, and a warning says so.
        """
        payload = load_checkpoint(path)
        restarted = load_resized_model_state(payload, self.model.depth_net, self.model.pose_net, path)
        if restarted and self.dist.is_main:
            stored, size = complete_config(payload["config"])["data"]["size"], self.config["data"]["size"]
            warnings.warn(
                f"train.init_from {path} was trained at {stored[0]}x{stored[1]}, this run at {size[0]}x{size[1]} "
                f"(data.size): the depth network and the pose network's convolutions are loaded, the pose network's "
                f"{', '.join(restarted)} (built for the input size) start afresh. Set data.size={json.dumps(list(stored))} "
                "to keep them.",
                RuntimeWarning,
                stacklevel=2,
            )

    # -- checkpoints -----------------------------------------------------------------------

    def state(self) -> dict:
        """The training checkpoint: the model payload plus everything the loop needs to resume exactly."""
        return {
            **model_payload(self.config, self.model.depth_net, self.model.pose_net, self.train_camera, self.step),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": self.epoch,
            "epoch_step": self.epoch_step,
            "total_steps": self.total_steps,
            "lr_halvings": self.lr_halvings,
            "bad_steps": self.bad_steps,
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

    def _to_device(self, batch: dict) -> dict:
        return {key: value.to(self.dist.device, non_blocking=True) for key, value in batch.items()}

    def _build_step(self, compile: bool) -> None:
        self.step_fn = TrainStep(
            self.ddp, self.model, self.loss_fn, self.optimizer, self.scaler, precision=self.precision,
            dist=self.dist, grad_clip=self.tcfg["grad_clip"], compile=compile,
        )

    def compute_loss(self, batch: dict):
        """Forward both networks and the full loss. Returns ``(total, terms, visuals, depths)``."""
        return self.step_fn.compute_loss(batch)

    def train_step(self, batch: dict) -> tuple[bool, torch.Tensor, dict, dict, dict]:
        """One optimisation step; returns ``(applied, loss, terms, visuals, depths)``.

        The step is skipped on every rank when the loss or the gradients are not finite on any.
        """
        return self.step_fn(batch)

    # -- the loop --------------------------------------------------------------------------

    def run(self, steps: int | None = None, minutes: float | None = None) -> dict:
        """Train until ``steps`` total steps, or for ``minutes`` of wall clock, or ``train.epochs``.

        Returns a summary dict (steps, epochs, seconds, samples/s, compile time, last validation).
        """
        steps = steps if steps is not None else self.tcfg["steps"]
        minutes = minutes if minutes is not None else self.tcfg["minutes"]
        self._start_time = time.perf_counter()
        self._open_run_folder()
        self._plan_length(steps, minutes)
        self.compile_cache = None
        if should_compile(self.tcfg["compile"], self.total_steps, minutes):
            self.compile_cache = use_compile_cache(self.tcfg.get("compile_cache"))
            self._build_step(compile=True)
        self.first_step_seconds: float | None = None
        budget = BudgetPlan(minutes, self._start_time) if minutes is not None else None
        replan = budget is not None and self.total_steps is None
        bar = Progress(self.total_steps, "train", unit="step", enabled=self.show_progress)
        bar.n = self.step
        samples, stop = 0, None
        signals = StopSignals().install()  # a signal is acted on between steps only
        try:
            for batch in self._batches():
                stop = signals.agreed(self.dist)  # every rank stops after the same step
                if stop:
                    break
                t0 = time.perf_counter()
                batch = self._to_device(batch)
                applied, total, terms, visuals, depths = self.train_step(batch)
                self.epoch_step += 1
                if not self._count_step(applied, total):
                    continue
                samples += self.tcfg["batch_size"] * self.dist.world_size
                if self.first_step_seconds is None:
                    self._report_first_step(bar)
                if replan:
                    self.total_steps = budget.observe(self.step, self.total_steps)
                    bar.total = self.total_steps
                bar.update(1, loss=float(total.detach()), lr=self.optimizer.param_groups[0]["lr"])
                self._log(total, terms, visuals, depths, batch, time.perf_counter() - t0)
                self._checkpoint_and_validate()
                if (self.total_steps is not None and self.step >= self.total_steps) or (budget and budget.over()):
                    break
            if not stop and self.val_sequences and (not self.last_val or self.last_val.get("step") != self.step):
                self.validate()
            self.save()
        finally:
            signals.restore()
            bar.close()
            if self.writer is not None:
                self.writer.close()
            barrier(self.dist)
        if stop:
            raise interrupted(stop, self.step, self.total_steps, self.ckpt_path, self.out_dir, self.dist)
        return self._summary(samples)

    def _report_first_step(self, bar) -> None:
        """Record, and show above the progress bar, how long the run took to its first step
        (compilation, when compiled, is most of it; summary.json keeps it as first_step_seconds)."""
        self.first_step_seconds = time.perf_counter() - self._start_time
        if self.show_progress:
            how = (f"compiled in {self.step_fn.compile_seconds:.0f} s, cache {self.compile_cache}" if self.step_fn.compiled
                   else "eager" if self.compile_cache is None else "compiling failed: eager")
            bar.write(f"first training step after {self.first_step_seconds:.1f} s ({how})")

    def _open_run_folder(self) -> None:
        """Rank 0: clear an overwritten run, write ``config.json``, open TensorBoard."""
        if not self.dist.is_main:
            return
        if self.overwrite and self.payload is None:
            clear_run_folder(self.out_dir)  # --overwrite: no file of the old run survives
            self.overwrite = False
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / "config.json").write_text(json.dumps(self.config, indent=2) + "\n")
        self.writer = _open_writer(self.out_dir / "tensorboard")

    def _plan_length(self, steps: int | None, minutes: float | None) -> None:
        """Set the schedule's length: ``steps``, else ``train.epochs``; a time budget plans it later."""
        if steps is not None:
            # Also extends (or shortens) a resumed run's schedule, laid anew over the new length.
            self.total_steps = int(steps)
            self.lr_halvings = count_halvings(self.step, self.total_steps, 0, self.tcfg["lr_halvings_every"])
        elif self.total_steps is None and minutes is None:
            self.total_steps = int(self.tcfg["epochs"]) * self.steps_per_epoch
        # Otherwise: a resumed run keeps its planned total; a fresh run with a time budget plans
        # its total from the measured speed of its first steps (the LR schedule needs a length).

    def _batches(self):
        """Batches from the current position on, epoch after epoch (exact resume mid-epoch).

        The caller counts ``epoch_step``; the epoch advances only when one was used up, so a run
        that stops at the last batch of an epoch resumes at the next one.
        """
        while True:
            self.dataset.set_epoch(self.epoch)
            self.sampler.set_epoch(self.epoch)
            self.sampler.set_start_index(self.epoch_step * self.tcfg["batch_size"])
            yield from self.loader
            self.epoch += 1
            self.epoch_step = 0

    def _count_step(self, applied: bool, total: torch.Tensor) -> bool:
        """Advance the step and the LR schedule after an applied step; count a skipped one."""
        if not applied:
            self._bad_step(total)
            return False
        self.step += 1
        self.bad_steps = 0
        if self.total_steps:
            self.lr_halvings = count_halvings(self.step, self.total_steps, self.lr_halvings, self.tcfg["lr_halvings_every"])
        self.scheduler.step()
        return True

    def _checkpoint_and_validate(self) -> None:
        if self.step % self.tcfg["checkpoint_every"] == 0:
            self.save()
        if self.val_sequences and self.tcfg["val_every"] and self.step % self.tcfg["val_every"] == 0:
            self.validate()

    def _summary(self, samples: int) -> dict:
        seconds = time.perf_counter() - self._start_time
        summary = {
            "step": self.step,
            "total_steps": self.total_steps,
            "epoch": self.epoch,
            "seconds": seconds,
            "samples_per_s": samples / seconds if seconds > 0 else 0.0,
            "precision": self.precision,
            "compiled": self.step_fn.compiled,
            "compile_seconds": self.step_fn.compile_seconds,
            "first_step_seconds": self.first_step_seconds,
            "compile_cache": str(self.compile_cache) if self.compile_cache is not None else None,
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
                pose_frames=self.tcfg["val_pose_frames"], cache=self._val_cache,
                channels_last=bool(self.tcfg["channels_last"]),  # keep the training layout (see validate_sequences)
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


# What names a run's training and validation data: it belongs to the run's dataset, not to its networks.
DATA_SELECTION = ("train_sequences", "val_sequences", "split", "drives")


def finetune_config(checkpoint, config_file=None, overrides=(), data_root=None) -> dict:
    """The config of a fine-tuning run (the paper's last stage): ``checkpoint``'s stored config with
    ``config_file`` and ``overrides`` on top, and ``train.init_from`` set to the checkpoint, whose
    networks then start the run (with a fresh optimizer and schedule). ``data_root``: the dataset,
    if not the checkpoint's own; on another dataset the checkpoint's choice of sequences, split and
    drives (:data:`DATA_SELECTION`) is dropped, since its names mean nothing there (e.g. a synthetic
    run's "00".."03" on a KITTI raw root)."""
    base = complete_config(load_checkpoint(checkpoint)["config"])
    stored_root = base["data"]["root"]
    if data_root is not None and (stored_root is None or Path(stored_root).resolve() != Path(data_root).resolve()):
        base["data"].update(dict.fromkeys(DATA_SELECTION))
    extra = [f"train.init_from={json.dumps(str(Path(checkpoint).resolve()))}"]
    if data_root is not None:
        extra.append(f"data.root={json.dumps(str(Path(data_root).resolve()))}")
    return resolve_config(None, config_file, [*overrides, *extra], base=base)


def train(config: dict, out_dir, resume: bool = False, steps=None, minutes=None, device=None, progress=True,
          overwrite: bool = False, data_root=None) -> dict:
    """Build a :class:`Trainer`, run it, and leave the process group (arguments: see :class:`Trainer`)."""
    trainer = Trainer(config, out_dir, resume=resume, device=device, progress=progress, overwrite=overwrite,
                      data_root=data_root)
    try:
        return trainer.run(steps=steps, minutes=minutes)
    finally:
        cleanup(trainer.dist)
