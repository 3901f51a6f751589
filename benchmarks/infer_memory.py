"""Peak resident memory and time per stage of ``undeepvo infer`` against sequence length (issue 38, part 2).

    python benchmarks/infer_memory.py --checkpoint CKPT --frames-from DIR [--lengths 200 2000 4541]
        [--work /tmp/infer_memory] [--json OUT.json] [-- EXTRA INFER OPTIONS]

``--frames-from`` is a folder of images (e.g. a synthetic sequence's ``image_2``). For each length a
folder of that many frames is made under ``--work`` from hard links to those images, played forwards
then backwards so that the motion stays continuous, and ``undeepvo infer FOLDER --intrinsics ...``
runs on it with its default options in a fresh child process. The child's peak RSS comes from
``os.wait4`` (the kernel's ``ru_maxrss`` of that child alone; MB here are MiB); the child also samples its RSS every
``--sample-s`` seconds, so the table shows where memory still grows (the last quarter's slope).

Time per stage is summed inside the child by wrapping the functions of each stage (no edit of the
library): ``load`` (the checkpoint), ``read`` (decoding and resizing, in the prefetch thread),
``pose`` (pose network), ``depth`` (depth network), ``refine`` (Gauss-Newton refinement),
``write`` (depth ``.npy`` + ``.png``, in two writer threads), ``finish`` (poses, TUM, plot). The
threaded stages overlap the networks, so the stages add up to more than the wall time.

Never run it inside the repository: the frame folders can be large (hard links cost no space).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

STAGES = ("load", "read", "pose", "depth", "refine", "write", "finish")


def make_frame_folder(frames_from: Path, out: Path, length: int) -> Path:
    """``out`` holding ``length`` hard links (copies across file systems) to the images of
    ``frames_from``, in a forwards-then-backwards order (a continuous motion)."""
    from undeepvo.data.kitti import list_images

    sources = list_images(frames_from)
    if len(sources) < 2:
        raise SystemExit(f"{frames_from}: needs at least two images")
    cycle = sources + sources[-2:0:-1]  # a b c d c b | a b c ...
    out.mkdir(parents=True, exist_ok=True)
    for i in range(length):
        target = out / f"{i:06d}{cycle[i % len(cycle)].suffix}"
        if not target.exists():
            try:
                os.link(cycle[i % len(cycle)], target)
            except OSError:
                import shutil

                shutil.copyfile(cycle[i % len(cycle)], target)
    return out


def _timed(totals: dict, stage: str, fn):
    lock = threading.Lock()

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            with lock:
                totals[stage] += time.perf_counter() - start

    return wrapper


def child(argv: list[str], report: Path, sample_s: float) -> int:
    """Run ``undeepvo infer argv`` in this process with the stage timers and the RSS sampler."""
    from undeepvo.cli import main
    from undeepvo.inference import engine as engine_mod
    from undeepvo.inference import odometry, refine

    totals = dict.fromkeys(STAGES, 0.0)
    odometry._load_engine = _timed(totals, "load", odometry._load_engine)
    odometry.images_to_tensor = _timed(totals, "read", odometry.images_to_tensor)  # resize of each chunk
    odometry._write_depth_frame = _timed(totals, "write", odometry._write_depth_frame)
    refine.refine_pose = _timed(totals, "refine", refine.refine_pose)
    for cls in {engine_mod.InferenceEngine}:
        cls.pose_vectors = _timed(totals, "pose", cls.pose_vectors)
        cls.depth = _timed(totals, "depth", cls.depth)
    for name in ("write_poses", "write_tum"):
        setattr(odometry, name, _timed(totals, "finish", getattr(odometry, name)))
    from undeepvo.inference import plots

    plots.plot_top_view = _timed(totals, "finish", plots.plot_top_view)
    from undeepvo.inference import io

    original_frames = io.ImageSource.frames

    def frames(self, limit=None):  # decoding, timed per frame (the generator runs in the prefetch thread)
        iterator = original_frames(self, limit)
        while True:
            start = time.perf_counter()
            try:
                item = next(iterator)
            except StopIteration:
                return
            finally:
                totals["read"] += time.perf_counter() - start
            yield item

    io.ImageSource.frames = frames

    samples: list[tuple[float, int]] = []
    page = os.sysconf("SC_PAGE_SIZE")
    done = threading.Event()
    start = time.perf_counter()

    def sample():
        while not done.wait(sample_s):
            with open("/proc/self/statm") as f:
                samples.append((time.perf_counter() - start, int(f.read().split()[1]) * page))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    code = main(["infer", *argv])
    done.set()
    wall = time.perf_counter() - start
    report.write_text(json.dumps({"code": code, "wall_s": wall, "stages_s": totals, "rss_samples": samples}))
    return code


def measure(checkpoint: Path, folder: Path, out: Path, intrinsics: str, extra: list[str], sample_s: float) -> dict:
    """One ``undeepvo infer`` of ``folder`` in a child process: its peak RSS, wall time and stages."""
    report = out.with_suffix(".child.json")
    argv = [str(folder), "--checkpoint", str(checkpoint), "--out", str(out), "--intrinsics", intrinsics,
            "--no-progress", *extra]
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, __file__, "--child", str(report), "--sample-s", str(sample_s), "--", *argv])
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"infer failed on {folder} (exit {proc.returncode})")
    data = json.loads(report.read_text())
    samples = data.pop("rss_samples")
    growth = None
    frames = len(list(folder.iterdir()))
    if len(samples) >= 8:
        # MB per 1,000 frames between the highest RSS of the second quarter and of the last one:
        # within a run RSS swings by ~100 MB (batches, refinement), so slopes of single samples mislead.
        q = len(samples) // 4
        (t0, r0), (t1, r1) = max(samples[q:2 * q], key=lambda s: s[1]), max(samples[3 * q:], key=lambda s: s[1])
        frames_between = (t1 - t0) * frames / data["wall_s"]
        growth = (r1 - r0) / 2**20 / (frames_between / 1000) if frames_between > 0 else None
    return {"frames": frames, "peak_rss_mb": usage.ru_maxrss / 1024, "wall_s": time.perf_counter() - start,
            "growth_mb_per_1000_frames": growth, "rss_mb_at": [(round(t, 1), round(r / 2**20, 1)) for t, r in samples[:: max(1, len(samples) // 12)]],
            **data}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path)
    parser.add_argument("--frames-from", type=Path, help="folder of images to build the long inputs from")
    parser.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy of those images (default: a calib.txt "
                        "two levels up, row P2)")
    parser.add_argument("--lengths", type=int, nargs="+", default=[200, 2000, 4541])
    parser.add_argument("--work", type=Path, default=Path("/tmp/infer_memory"))
    parser.add_argument("--json", type=Path)
    parser.add_argument("--sample-s", type=float, default=0.5)
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("extra", nargs="*", help="more infer options, after --")
    args = parser.parse_args()
    if args.child:
        raise SystemExit(child(args.extra, args.child, args.sample_s))
    if args.checkpoint is None or args.frames_from is None:
        parser.error("--checkpoint and --frames-from are required")
    intrinsics = args.intrinsics
    if intrinsics is None:
        from undeepvo.data.kitti import image_size, list_images, read_calib

        width, height = image_size(list_images(args.frames_from)[0])
        c = read_calib(args.frames_from.parent / "calib.txt").camera(2, width, height)
        intrinsics = f"{c.fx},{c.fy},{c.cx},{c.cy}"
    rows = []
    for length in args.lengths:
        folder = make_frame_folder(args.frames_from, args.work / f"frames_{length}", length)
        out = args.work / f"out_{length}"
        rows.append(measure(args.checkpoint, folder, out, intrinsics, args.extra, args.sample_s))
        print(json.dumps(rows[-1]), flush=True)
    print(f"\n{'frames':>7} {'peak RSS MB':>11} {'growth MB/1k':>12} {'wall s':>7} " + " ".join(f"{s:>7}" for s in STAGES))
    for row in rows:
        growth = f"{row['growth_mb_per_1000_frames']:.2f}" if row["growth_mb_per_1000_frames"] is not None else "-"
        print(f"{row['frames']:>7} {row['peak_rss_mb']:>11.1f} {growth:>12} {row['wall_s']:>7.1f} "
              + " ".join(f"{row['stages_s'][s]:>7.1f}" for s in STAGES))
    base = rows[0]["peak_rss_mb"]
    for row in rows[1:]:
        print(f"peak at {row['frames']} / peak at {rows[0]['frames']}: {row['peak_rss_mb'] / base:.3f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
