"""Frame-to-frame motion statistics of a pose folder against a reference (issue 9's table).

Prints a Markdown table (per-frame |yaw| percentiles, share of gentle turning, left/right
balance, step lengths, stopped frames, |pitch|, braking) of the poses in ``--poses`` next to
those of ``--reference`` (e.g. KITTI's ground truth), with a column saying whether each of
issue 9's acceptance criteria holds for ``--poses``. The exit status is 0 when all hold, 1 if not.

    python benchmarks/motion_stats.py --poses DATA/poses --reference ../shared/data/kitti/poses \\
        [--sequences 00 01 02 03 04 05 06 07 08] [--reference-sequences 00 ... 10]

Instead of a pose folder, ``--synth SEED`` computes the synthetic world's routes directly (no
rendering; the same poses ``undeepvo synth --seed SEED --frames N`` writes):

    python benchmarks/motion_stats.py --synth 0 --frames 400 --reference ../shared/data/kitti/poses
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from undeepvo.data.kitti import read_poses
from undeepvo.errors import DataError
from undeepvo.evaluation.motion import check_criteria, format_motion_table, motion_statistics

DEFAULT_TRAIN = [f"{i:02d}" for i in range(9)]


def load_folder(folder: Path, sequences) -> dict:
    """``{name: (N, 4, 4) poses}`` of ``folder/NN.txt`` (all ``*.txt`` when ``sequences`` is None)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: no such pose folder")
    names = sequences or sorted(p.stem for p in folder.glob("*.txt"))
    if not names:
        raise DataError(f"{folder}: no pose files (*.txt)")
    missing = [n for n in names if not (folder / f"{n}.txt").is_file()]
    if missing:
        raise DataError(f"{folder}: missing pose files for sequences {' '.join(missing)}")
    return {n: read_poses(folder / f"{n}.txt") for n in names}


def synthetic_poses(seed: int, frames: int, sequences) -> dict:
    """``{name: poses}`` of the synthetic world's routes (:func:`undeepvo.synth.build_route`)."""
    from undeepvo.synth import build_route

    return {n: build_route(seed, n, frames).kitti_poses() for n in sequences}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--poses", type=Path, help="folder of KITTI pose files (NN.txt) to judge")
    source.add_argument("--synth", type=int, metavar="SEED", help="judge the synthetic routes of this seed")
    parser.add_argument("--frames", type=int, default=400, help="frames per synthetic sequence (with --synth)")
    parser.add_argument("--sequences", nargs="+", default=None,
                        help="sequences to pool (default: all in --poses; 00..08 with --synth)")
    parser.add_argument("--reference", type=Path, required=True, help="reference pose folder, e.g. KITTI's")
    parser.add_argument("--reference-sequences", nargs="+", default=None, help="default: all in --reference")
    parser.add_argument("--name", default=None, help="column header for the judged poses")
    args = parser.parse_args(argv)
    try:
        if args.synth is not None:
            judged = synthetic_poses(args.synth, args.frames, args.sequences or DEFAULT_TRAIN)
            name = args.name or f"synthetic, seed {args.synth}"
        else:
            judged = load_folder(args.poses, args.sequences)
            name = args.name or str(args.poses)
        reference = load_folder(args.reference, args.reference_sequences)
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stats = motion_statistics(list(judged.values()))
    ref = motion_statistics(list(reference.values()))
    print(f"{name}: sequences {' '.join(judged)}; reference {args.reference}: sequences {' '.join(reference)}\n")
    print(format_motion_table(stats, ref, (name, "reference")))
    return 0 if all(check_criteria(stats, ref).values()) else 1


if __name__ == "__main__":
    sys.exit(main())
