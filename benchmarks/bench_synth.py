"""Speed of the synthetic world: stereo frames (both views + depth) per second.

Prints, at 416x128 by default:

* render only (``render_views`` of a stereo pair) with one torch thread, and its CPU time per
  frame (the number that depends least on what else runs on the machine);
* end to end (``synthesize``: world, rendering, PNG writing), with 1 and 2 render workers
  (each worker uses one torch thread);
* with ``--intra-op``, also render only with 2 torch threads. On a machine shared with other
  busy processes, OpenMP's busy-waiting makes this up to ~50x *slower* unless the environment
  sets ``OMP_WAIT_POLICY=PASSIVE`` before Python starts.

No asserts: on a shared machine the wall-clock numbers are noisy; the CPU time per frame and
the machine's load average are printed alongside to help read them.

    python benchmarks/bench_synth.py [--frames 40] [--size 416x128] [--intra-op]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from undeepvo.commands.synth import parse_size
from undeepvo.synth import build_world, render_views, stereo_poses, synth_camera, synthesize


def bench_render(frames: int, size, threads: int) -> tuple[float, float]:
    """``(frames per second, CPU ms per frame)`` of rendering stereo pairs along a route."""
    world, route = build_world(0, "00", frames)
    camera = synth_camera(*size)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        render_views(world, stereo_poses(route.T_world_cam0[0], 0.06, 0.54), camera)  # warm caches
        wall, cpu = time.perf_counter(), time.process_time()
        for k in range(frames):
            render_views(world, stereo_poses(route.T_world_cam0[k], 0.06, 0.54), camera)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        torch.set_num_threads(previous)
    return frames / wall, cpu / frames * 1e3


def bench_synthesize(frames: int, size, workers: int) -> tuple[float, float]:
    """``(frames per second, CPU ms per frame)`` of ``synthesize`` for one sequence."""
    with tempfile.TemporaryDirectory() as out:
        cpu = time.process_time()
        summary = synthesize(out, sequences=["00"], frames=frames, size=size, progress=False, workers=workers)
        cpu = time.process_time() - cpu
    return summary["frames_per_second"], cpu / frames * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--size", default="416x128")
    parser.add_argument("--intra-op", action="store_true", help="also time 2 torch threads in one render")
    args = parser.parse_args()
    size = parse_size(args.size)
    print(f"synthetic world at {size[0]}x{size[1]}, {args.frames} stereo frames per run, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}")
    for threads in (1, 2) if args.intra_op else (1,):
        fps, cpu_ms = bench_render(args.frames, size, threads)
        print(f"  render only, {threads} torch thread(s): {fps:6.1f} stereo frames/s  ({cpu_ms:5.1f} ms CPU per frame)")
    for workers in (1, 2):
        fps, cpu_ms = bench_synthesize(args.frames, size, workers)
        print(f"  synthesize (incl. world and PNGs), {workers} worker(s): {fps:6.1f} stereo frames/s  "
              f"({cpu_ms:5.1f} ms CPU per frame)")
    print(f"load average now {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
