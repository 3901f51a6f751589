"""Where one training step goes: eager against the compiled loss, and the data loader.

    python benchmarks/step_profile.py [--preset cpu] [--data DATA]

Prints, for the eager and the compiled :class:`~undeepvo.training.step.TrainStep` of the preset
(random images at its size and batch, as ``undeepvo bench``), the median time of the whole step,
of both networks' forward and of the loss forward (no grad); with ``--data``, the time to draw
a batch from the cached, augmented dataset of sequences 00 and 01.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from undeepvo.bench.training import build_train_step, random_training_batch
from undeepvo.config import resolve_config
from undeepvo.data.dataset import StereoPairDataset
from undeepvo.models.undeepvo import IMAGE_KEYS


def median_seconds(fn, repeats: int = 6) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def profile(config: dict, compile: bool) -> dict:
    batch = random_training_batch(config)
    step = build_train_step(config, compile)
    step(batch)  # compiles (fast path) and warms up
    step(batch)
    images = {k: batch[k] for k in IMAGE_KEYS}
    depths, poses = step.network(batch)

    def forward():
        with torch.no_grad():
            step.network(batch)

    def loss():
        with torch.no_grad():
            step._loss(images, depths, poses, batch["K"], batch["baseline"])

    return {"step_s": median_seconds(lambda: step(batch)), "networks_forward_s": median_seconds(forward),
            "loss_forward_s": median_seconds(loss), "compile_s": step.compile_seconds if compile else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--data", help="a synthetic dataset (undeepvo synth) to time the data loader on")
    args = parser.parse_args()
    config = resolve_config(args.preset)
    size = config["train"]["batch_size"]
    results = {name: profile(config, compile) for name, compile in (("eager", False), ("compiled", True))}
    for name, r in results.items():
        print(f"{name:<9} step {r['step_s']:.3f} s ({size / r['step_s']:.2f} samples/s), networks forward "
              f"{r['networks_forward_s']:.3f} s, loss forward {r['loss_forward_s']:.3f} s, compile {r['compile_s']}")
    print(f"speed-up {results['eager']['step_s'] / results['compiled']['step_s']:.2f}x")
    if args.data:
        d = config["data"]
        dataset = StereoPairDataset(args.data, ["00", "01"], size=tuple(d["size"]), augment=True)
        picks = np.random.default_rng(0).integers(0, len(dataset), 40)
        per_sample = median_seconds(lambda: [dataset[int(i)] for i in picks], repeats=3) / len(picks)
        print(f"data: {1e3 * per_sample:.2f} ms a sample, {1e3 * size * per_sample:.1f} ms a batch")


if __name__ == "__main__":
    main()
