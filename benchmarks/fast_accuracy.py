"""The fast path's accuracy table for an existing export: fp32 PyTorch vs int8 on a held-out sequence.

    python benchmarks/fast_accuracy.py --checkpoint RUN/checkpoints/last.pt --export EXPORT_DIR \\
        --sequence DATA/sequences/09 [--max-frames N] [--json FILE]

Depth Abs Rel (no scaling), the devkit's t_rel and r_rel, ATE (Sim(3)) of both, and the relative
RMS difference of the frame-to-frame poses, against the tolerances of issue 14 (Abs Rel +-0.005,
t_rel +-0.5 points, poses 1 %). ``undeepvo export --fast --accuracy SEQ`` computes the same table
while exporting and stores it in ``export.json``; this script scores an export already written.
"""

from __future__ import annotations

import argparse
import sys

from undeepvo.evaluation.report import write_json
from undeepvo.inference.engine import InferenceEngine
from undeepvo.evaluation.fast_path import accuracy_table, format_accuracy_table
from undeepvo.inference.fast import FastEngine


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="the checkpoint the export was written from")
    parser.add_argument("--export", required=True, help="an `undeepvo export --fast` folder")
    parser.add_argument("--sequence", required=True, help="held-out sequence with ground truth: DATA/sequences/NN")
    parser.add_argument("--max-frames", type=int, help="use only the first N frames")
    parser.add_argument("--json", help="also write the table as JSON")
    args = parser.parse_args(argv)
    fast = FastEngine.from_dir(args.export)
    result = accuracy_table(InferenceEngine.from_checkpoint(args.checkpoint), fast, args.sequence, args.max_frames)
    fast.close()
    print(format_accuracy_table(result))
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
