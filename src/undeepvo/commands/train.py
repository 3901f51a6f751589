"""``undeepvo train``: self-supervised training on stereo sequences (DDP under torchrun).

An existing run in ``--out`` is continued with ``--resume`` or replaced with ``--overwrite``, never
silently; SIGINT and SIGTERM stop after the current step with a checkpoint (exit 130 and 143).
"""

from __future__ import annotations

import json

DEFAULT_PRESET = "paper"


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train depth and pose networks on stereo sequences (torchrun for multi-GPU)",
        description="Train UnDeepVO on a KITTI-layout dataset (odometry sequences or raw drives). Multi-GPU: torchrun --nproc_per_node G -m undeepvo train ... "
        "Ctrl-C (SIGINT) or SIGTERM stops after the current step and writes a checkpoint; --resume continues it.",
    )
    p.add_argument("--data", help="dataset root: KITTI odometry layout (sequences/, e.g. from `undeepvo synth`) or a "
                   "KITTI raw root (DATE/ folders with their calib files and drives; all drives, or those of "
                   "data.drives or data.split); with --resume: where the run's dataset is now, if it moved")
    p.add_argument("--preset", choices=["paper", "cpu"], help=f"base configuration (default: {DEFAULT_PRESET})")
    p.add_argument("--out", required=True, help="run folder (checkpoints/last.pt, config.json, tensorboard/)")
    p.add_argument("--config", help="JSON file of config overrides")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override one config key, e.g. train.batch_size=4")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, help="total optimisation steps")
    budget.add_argument("--minutes", type=float, help="wall-clock budget; the LR schedule is planned to fit it")
    runs = p.add_mutually_exclusive_group()
    runs.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoints/last.pt (its stored config)")
    runs.add_argument("--overwrite", action="store_true", help="replace the run already in --out (its checkpoint, "
                      "config and TensorBoard logs are deleted)")
    p.add_argument("--finetune", metavar="CKPT", help="start from this checkpoint's networks and config (a fresh optimizer "
                   "and schedule; --set/--config apply on top), e.g. the paper's last stage: "
                   "--finetune RUN/checkpoints/last.pt --set loss.full_resolution=true --set train.lr=1e-4")
    p.add_argument("--device", choices=["cpu", "cuda"], help="default: cuda when available")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from undeepvo.config import resolve_config
    from undeepvo.errors import ConfigError
    from undeepvo.training.trainer import finetune_config, train
    from undeepvo.utils.paths import absolute

    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {args.steps}")
    if args.minutes is not None and not 0 < args.minutes < float("inf"):
        raise ConfigError(f"--minutes must be a finite number > 0, got {args.minutes}")
    if args.resume:
        ignored = [flag for flag, given in (("--preset", args.preset), ("--set", args.overrides), ("--config", args.config),
                                            ("--finetune", args.finetune)) if given]
        if ignored:
            raise ConfigError(
                f"--resume continues the run with its stored config, so {'/'.join(ignored)} would be ignored; "
                "drop them, or start a new run (another --out, or --overwrite)"
            )
        config, data_root = None, args.data
    elif args.finetune:
        if args.preset:
            raise ConfigError("--finetune takes the checkpoint's config, so --preset would be ignored; drop it")
        config, data_root = finetune_config(args.finetune, args.config, args.overrides, args.data), None
    else:
        if not args.data:
            raise ConfigError("--data is required (the dataset root)")
        # Stored absolute, so that --resume works from any working directory.
        overrides = [*args.overrides, f"data.root={json.dumps(str(absolute(args.data)))}"]
        config, data_root = resolve_config(args.preset or DEFAULT_PRESET, args.config, overrides), None
    summary = train(config, args.out, resume=args.resume, steps=args.steps, minutes=args.minutes, device=args.device,
                    progress=not args.no_progress, overwrite=args.overwrite, data_root=data_root)
    print(json.dumps(summary, indent=2))
    return 0
