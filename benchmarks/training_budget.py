"""Where a training run's time goes, and what a validation costs it (issue 38, part 3).

    python benchmarks/training_budget.py --data DATA [--preset cpu] [--steps 8] [--set KEY=VALUE ...]

Builds the trainer of ``--preset`` on ``DATA`` (a synthetic world with validation sequences), eager
(``train.compile=false``, so the numbers come in seconds, not after minutes of compiling; pass
``--set train.compile=true`` for the compiled step), and prints: the median training step split
into data (drawing a batch), forward + loss, backward, and optimiser (clip + Adam); the first
validation (it reads and resizes the frames and GT depth, cached for later ones), split into its
parts; a second validation; and the median step after them, with the networks' memory layout
before and after (a validation must not change how training runs). Run folders go to a
temporary folder.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch


def _step_parts(trainer, batches, count: int) -> dict:
    """Median seconds of each part of ``count`` training steps (the first, a warm-up, is dropped).

    The parts are those of :class:`~undeepvo.training.step.TrainStep`, timed one by one (the
    finiteness checks are left out: they cost microseconds)."""
    step = trainer.step_fn
    parts = {"data": [], "forward": [], "backward": [], "optimizer": [], "step": []}
    for _ in range(count + 1):
        t0 = time.perf_counter()
        batch = trainer._to_device(next(batches))
        t1 = time.perf_counter()
        step.optimizer.zero_grad(set_to_none=True)
        total = step.compute_loss(batch)[0]
        t2 = time.perf_counter()
        step.scaler.scale(total).backward()
        t3 = time.perf_counter()
        step.scaler.unscale_(step.optimizer)
        torch.nn.utils.clip_grad_norm_([p for p in step.model.parameters() if p.grad is not None], step.grad_clip or float("inf"))
        step.optimizer.step()
        t4 = time.perf_counter()
        for name, seconds in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
            parts[name].append(seconds)
    return {name: statistics.median(times[1:]) for name, times in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--steps", type=int, default=8, help="timed steps before and after validating")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()

    from undeepvo.config import resolve_config
    from undeepvo.training import validate
    from undeepvo.training.trainer import Trainer

    parts = {"frames": 0.0, "depth": 0.0, "pose": 0.0, "metrics": 0.0}

    def timed(name, fn):
        def wrapper(*a, **k):
            start = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                parts[name] += time.perf_counter() - start
        return wrapper

    validate._load_frames = timed("frames", validate._load_frames)
    validate._load_gt_depths = timed("frames", validate._load_gt_depths)
    validate.evaluate_depth_predictions = timed("metrics", validate.evaluate_depth_predictions)
    validate.trajectory_metrics = timed("metrics", validate.trajectory_metrics)
    engine_cls = validate.InferenceEngine
    engine_cls.sequence_depths = timed("depth", engine_cls.sequence_depths)
    engine_cls.sequence_relative_poses = timed("pose", engine_cls.sequence_relative_poses)

    config = resolve_config(args.preset, overrides=[f"data.root={json.dumps(str(args.data.resolve()))}",
                                                    "train.compile=false", *args.set])
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(config, Path(tmp) / "run", device="cpu", progress=False)
        batches = iter(trainer._batches())
        weight = next(p for p in trainer.model.depth_net.parameters() if p.ndim == 4)
        layout = lambda: "channels_last" if weight.is_contiguous(memory_format=torch.channels_last) and weight.stride()[1] == 1 else "NCHW"
        print(f"{args.preset} preset, {config['data']['size'][0]}x{config['data']['size'][1]}, batch "
              f"{config['train']['batch_size']}, {trainer.precision}, threads {torch.get_num_threads()}, "
              f"val {trainer.val_sequences}, val_frames {config['train']['val_frames']}, "
              f"val_pose_frames {config['train']['val_pose_frames']}")
        layout_before = layout()
        before = _step_parts(trainer, batches, args.steps)
        results = {}
        for name in ("first", "second"):
            for key in parts:
                parts[key] = 0.0
            start = time.perf_counter()
            metrics = trainer.validate()
            results[name] = {"seconds": time.perf_counter() - start, **parts}
        after = _step_parts(trainer, batches, args.steps)
        for name, parts_s in (("before validating", before), ("after validating", after)):
            print(f"step {name}: {parts_s['step']:.3f} s = data {parts_s['data']:.3f}, forward + loss "
                  f"{parts_s['forward']:.3f}, backward {parts_s['backward']:.3f}, optimizer {parts_s['optimizer']:.4f} "
                  f"(weights {layout_before if name == 'before validating' else layout()})")
        after = after["step"]
        for name, r in results.items():
            print(f"{name} validation: {r['seconds']:.1f} s = frames+GT {r['frames']:.1f}, depth {r['depth']:.1f}, "
                  f"pose {r['pose']:.1f}, metrics {r['metrics']:.1f} (rest {r['seconds'] - sum(r[k] for k in parts):.1f})")
        print(f"frames scored: {metrics['frames']}; abs_rel {metrics.get('abs_rel', float('nan')):.4f}, "
              f"t_rel {metrics.get('t_rel', float('nan')):.2f}")
        every = config["train"]["val_every"]
        share = results["second"]["seconds"] / (results["second"]["seconds"] + every * after) if every else 0.0
        print(f"at val_every {every}: a validation is {100 * share:.1f} % of wall time "
              f"(second validation / (it + {every} steps after))")


if __name__ == "__main__":
    main()
