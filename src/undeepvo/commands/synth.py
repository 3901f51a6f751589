"""``undeepvo synth``: write the synthetic stereo world as a KITTI-layout dataset."""

from __future__ import annotations

import argparse

from undeepvo.config import parse_size

def add_parser(subparsers) -> argparse.ArgumentParser:
    from undeepvo.synth import DEFAULT_FRAMES, DEFAULT_TEST_SEQUENCES, DEFAULT_TRAIN_SEQUENCES  # no torch

    defaults = " ".join(DEFAULT_TRAIN_SEQUENCES + DEFAULT_TEST_SEQUENCES)
    parser = subparsers.add_parser(
        "synth",
        help="write the synthetic stereo world (KITTI odometry layout, exact depth and poses)",
        description="Render synthetic rectified stereo sequences with exact depth and poses into the KITTI "
        "odometry layout (sequences/NN/image_2, image_3, depth_2, calib.txt, times.txt; poses/NN.txt) "
        "plus a synth.json manifest, written last.",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="dataset root to write")
    parser.add_argument("--sequences", nargs="+", metavar="NN", default=None,
                        help=f"sequence names (default: {defaults}; 09 and 10 are the test split)")
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES,
                        help=f"frames per sequence, at 10 Hz (default {DEFAULT_FRAMES})")
    parser.add_argument("--size", default="416x128", metavar="WxH", help="image size (default 416x128)")
    parser.add_argument("--seed", type=int, default=0, help="world seed, >= 0 (default 0)")
    parser.add_argument("--exposure-jitter", type=float, default=0.0, metavar="X",
                        help="amplitude of a smooth per-frame exposure change, e.g. 0.1 (default 0: off)")
    parser.add_argument("--workers", type=int, default=None, help="render threads (default: up to 2)")
    parser.add_argument("--force", action="store_true",
                        help="write into --out even if it is a non-empty folder that `undeepvo synth` did not make")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    from undeepvo.synth.writer import synthesize

    size = parse_size(args.size, "--size")
    summary = synthesize(
        args.out,
        sequences=args.sequences,
        frames=args.frames,
        size=size,
        seed=args.seed,
        exposure_jitter=args.exposure_jitter,
        progress=True,
        workers=args.workers,
        force=args.force,
    )
    n_seq = len(summary["sequences"])
    print(
        f"wrote {n_seq} sequence{'s' if n_seq != 1 else ''} ({' '.join(summary['sequences'])}) x {args.frames} frames "
        f"at {size[0]}x{size[1]} to {summary['out']}"
    )
    speed = f"{summary['frames_per_second']:.1f} stereo frames/s ({summary['seconds']:.1f} s)"
    print(f"{speed}; manifest {summary['manifest']}")
    return 0
