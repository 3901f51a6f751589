"""Speed of the synthetic world: stereo frames (both views + depth + moving mask) per second.

Prints, at 416x128 by default:

* render only (``render_views`` of a stereo pair at the frame's time) with one torch thread, per
  sequence and on average, and its CPU time per frame (the number that depends least on what
  else runs on the machine). The default sequences 00, 01, 02 are one city, one suburban and one
  highway drive for seed 0 (the profile cycles with the sequence number);
* ``cast_rays`` of a 64-beam x 2048-step lidar scan (131 072 rays) from the first camera pose;
* end to end (``synthesize``: world, rendering, PNG writing), with 1 and 2 render workers
  (each worker uses one torch thread);
* with ``--intra-op``, also render only with 2 torch threads. On a machine shared with other
  busy processes, OpenMP's busy-waiting makes this up to ~50x *slower* unless the environment
  sets ``OMP_WAIT_POLICY=PASSIVE`` before Python starts.

No asserts: on a shared machine the wall-clock numbers are noisy; the CPU time per frame and
the machine's load average are printed alongside to help read them.

    python benchmarks/bench_synth.py [--frames 40] [--size 416x128] [--sequences 00 01 02] [--intra-op]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from undeepvo.commands.synth import parse_size
from undeepvo.synth import FRAME_RATE_HZ, build_world, cast_rays, render_views, stereo_poses, synth_camera, synthesize


def bench_render(sequence: str, frames: int, size, threads: int) -> tuple[float, float]:
    """``(frames per second, CPU ms per frame)`` of rendering stereo pairs along a route."""
    world, route = build_world(0, sequence, frames)
    camera = synth_camera(*size)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        render_views(world, stereo_poses(route.T_world_cam0[0], 0.06, 0.54), camera)  # warm caches
        wall, cpu = time.perf_counter(), time.process_time()
        for k in range(frames):
            render_views(world, stereo_poses(route.T_world_cam0[k], 0.06, 0.54), camera, time=k / FRAME_RATE_HZ)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        torch.set_num_threads(previous)
    return frames / wall, cpu / frames * 1e3


def bench_lidar(sequence: str, beams: int = 64, steps: int = 2048) -> tuple[float, float]:
    """``(rays per second, CPU ms per scan)`` of ``cast_rays`` for one full lidar turn."""
    world, route = build_world(0, sequence, 2)
    elevation = np.deg2rad(np.linspace(2.0, -24.8, beams))
    azimuth = np.linspace(0.0, 2 * np.pi, steps, endpoint=False)
    e, a = np.meshgrid(elevation, azimuth, indexing="ij")
    directions = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    origin = route.T_world_cam0[0, :3, 3] + np.array([0.0, 0.0, 0.08])
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cast_rays(world, origin, directions[:1000])  # warm caches
        wall, cpu = time.perf_counter(), time.process_time()
        cast_rays(world, origin, directions)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        torch.set_num_threads(previous)
    return len(directions) / wall, cpu * 1e3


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
    parser.add_argument("--sequences", nargs="+", default=["00", "01", "02"], help="sequences to render (seed 0)")
    parser.add_argument("--intra-op", action="store_true", help="also time 2 torch threads in one render")
    args = parser.parse_args()
    size = parse_size(args.size)
    print(f"synthetic world at {size[0]}x{size[1]}, {args.frames} stereo frames per run, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}")
    for threads in (1, 2) if args.intra_op else (1,):
        results = [bench_render(s, args.frames, size, threads) for s in args.sequences]
        for s, (fps, cpu_ms) in zip(args.sequences, results):
            print(f"  render only, sequence {s}, {threads} torch thread(s): {fps:6.1f} stereo frames/s  "
                  f"({cpu_ms:5.1f} ms CPU per frame)")
        cpu_ms = float(np.mean([c for _, c in results]))
        print(f"  render only, mean of {len(results)}: {1e3 / cpu_ms:6.1f} stereo frames/s of CPU time "
              f"({cpu_ms:5.1f} ms CPU per frame)")
    rays_per_s, scan_ms = bench_lidar(args.sequences[0])
    print(f"  cast_rays, 64 x 2048 lidar scan: {rays_per_s / 1e3:6.0f} k rays/s  ({scan_ms:5.0f} ms CPU per scan)")
    for workers in (1, 2):
        fps, cpu_ms = bench_synthesize(args.frames, size, workers)
        print(f"  synthesize (incl. world and PNGs), {workers} worker(s): {fps:6.1f} stereo frames/s  "
              f"({cpu_ms:5.1f} ms CPU per frame)")
    print(f"load average now {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
