"""``undeepvo train``: self-supervised training on stereo sequences (DDP under torchrun)."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train depth and pose networks on stereo sequences (torchrun for multi-GPU)",
        description="Train UnDeepVO on a KITTI-layout dataset. Multi-GPU: torchrun --nproc_per_node G -m undeepvo train ...",
    )
    p.add_argument("--data", help="dataset root (KITTI odometry layout, e.g. from `undeepvo synth`)")
    p.add_argument("--preset", default="paper", choices=["paper", "cpu"], help="base configuration (default: paper)")
    p.add_argument("--out", required=True, help="run folder (checkpoints/last.pt, config.json, tensorboard/)")
    p.add_argument("--config", help="JSON file of config overrides")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override one config key, e.g. train.batch_size=4")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, help="total optimisation steps")
    budget.add_argument("--minutes", type=float, help="wall-clock budget; the LR schedule is planned to fit it")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoints/last.pt")
    p.add_argument("--device", choices=["cpu", "cuda"], help="default: cuda when available")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from undeepvo.config import resolve_config
    from undeepvo.errors import ConfigError
    from undeepvo.training.trainer import train

    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {args.steps}")
    if args.minutes is not None and args.minutes <= 0:
        raise ConfigError(f"--minutes must be > 0, got {args.minutes}")
    overrides = list(args.overrides)
    if args.data:
        overrides.append(f"data.root={json.dumps(str(args.data))}")
    if args.resume:
        config = None  # the checkpoint's config wins; --set on resume is refused to avoid surprises
        if args.overrides or args.config:
            raise ConfigError("--resume continues the run with its stored config; --set/--config are not allowed with it")
    else:
        if not args.data:
            raise ConfigError("--data is required (the dataset root)")
        config = resolve_config(args.preset, args.config, overrides)
    summary = train(config, args.out, resume=args.resume, steps=args.steps, minutes=args.minutes, device=args.device, progress=not args.no_progress)
    print(json.dumps({k: v for k, v in summary.items()}, indent=2))
    return 0
