"""``undeepvo bench``: inference and training speed, cost and memory on this machine.

Prints a table and, with ``--json FILE``, writes every number (see :mod:`undeepvo.bench`).
Without ``--checkpoint`` the networks have random weights: speed does not depend on them.
"""

from __future__ import annotations

import sys


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench", help="measure inference Hz, GFLOP/s, peak memory and training speed",
        description=(
            "Benchmark the pose and depth networks (fp32, bf16, channels_last, ONNX Runtime; batch 1 and "
            "batched), their FLOPs against this machine's matmul peak, the peak RSS of an inference-only "
            "process, and training samples/s at the cpu preset."
        ),
    )
    parser.add_argument("--checkpoint", help="benchmark this trained model (default: random weights of --preset)")
    parser.add_argument("--preset", choices=("paper", "cpu"), default="paper", help="model without --checkpoint (default: paper)")
    parser.add_argument("--size", metavar="WxH", help="input size (default 416x128; a checkpoint's own size)")
    parser.add_argument("--batch", type=int, default=8, help="batch size of the batched case (default 8)")
    parser.add_argument("--threads", type=int, help="torch and ONNX Runtime intra-op threads (default: torch's)")
    parser.add_argument("--json", metavar="FILE", help="write all results as JSON")
    parser.add_argument("--quick", action="store_true", help="minimal iterations (smoke test; rough numbers)")
    parser.add_argument("--no-compare", action="store_true", help="skip the other preset's width at the same size")
    parser.add_argument("--no-train", action="store_true", help="skip the training-speed measurement")
    parser.add_argument("--train-size", metavar="WxH", help="training input size (default: the cpu preset's, 256x80)")
    parser.set_defaults(func=run)


def run(args) -> int:
    from undeepvo import __version__
    from undeepvo.bench import format_bench_table, run_bench
    from undeepvo.config import parse_size
    from undeepvo.evaluation.report import write_json
    from undeepvo.utils.paths import check_output_file, written_json

    # Before minutes of benchmarking: an unusable checkpoint or --json is one line, not a late error.
    if args.checkpoint:
        from undeepvo.models.checkpoint import load_checkpoint

        load_checkpoint(args.checkpoint)
    if args.json:
        check_output_file(args.json, "--json", inputs={"--checkpoint": args.checkpoint}, ours=written_json, what="a JSON file")

    result = run_bench(
        preset=args.preset,
        checkpoint=args.checkpoint,
        size=parse_size(args.size, "--size") if args.size else None,
        threads=args.threads,
        quick=args.quick,
        batch=args.batch,
        compare=not args.no_compare,
        train=not args.no_train,
        train_size=parse_size(args.train_size, "--train-size") if args.train_size else None,
        log=lambda message: print(message, file=sys.stderr, flush=True),
    )
    print(format_bench_table(result))
    if args.json:
        write_json(args.json, {**result, "undeepvo_version": __version__})
        print(f"wrote {args.json}")
    return 0
