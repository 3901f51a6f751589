"""``undeepvo demo``: the whole system from nothing, on 2 CPU cores, into one report folder."""

from __future__ import annotations


def _size(text: str):
    from undeepvo.errors import UndeepvoError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UndeepvoError(f"--size expects WxH, e.g. 416x128, got {text!r}") from None
    return (w, h)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="synthesize a world, train, run monocular VO + depth, evaluate, write a report",
        description="The main job end to end (about 15 minutes on 2 CPU cores by default).",
    )
    p.add_argument("--out", default="demo_out", help="report folder (default: demo_out)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, help="training steps (default 1000: ~13 min in all on 2 idle cores)")
    p.add_argument("--long", action="store_true", help="a longer, better run: 4x the steps and more data")
    p.add_argument("--quick", action="store_true", help="a tiny smoke run (about a minute; numbers are meaningless)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="config override for training")
    p.add_argument("--no-video", action="store_true",
                   help="no video of the held-out sequence (default: one, when the [video] extra is installed)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


# What the demo writes into --out; a folder holding anything else is not an earlier demo's.
DEMO_ENTRIES = ("data", "run", "infer", "eval", "summary.json", "report.md", "report.html")


def run(args) -> int:
    from undeepvo.demo import DemoOptions, run_demo
    from undeepvo.utils.paths import check_output_folder, only_entries

    check_output_folder(args.out, "--out", ours=only_entries(*DEMO_ENTRIES), what="an earlier `undeepvo demo` folder")

    import importlib.util

    video = not args.no_video and importlib.util.find_spec("imageio_ffmpeg") is not None
    if not args.no_video and not video:
        print('note: no video of the held-out sequence: pip install "undeepvo[video]" (make demo installs it)')
    opts = DemoOptions(out=args.out, seed=args.seed, overrides=list(args.overrides), progress=not args.no_progress,
                       video=video)
    if args.long:
        opts.steps, opts.train_frames = opts.steps * 4, opts.train_frames * 2
        opts.train_sequences = ("00", "01", "02", "03", "04", "05", "06", "07", "08")
    if args.quick:
        opts.size, opts.train_frames, opts.test_frames, opts.steps = (208, 64), 12, 20, 4
        opts.train_sequences = ("00",)
        opts.overrides = ["data.size=[128, 40]", "train.val_frames=8", *opts.overrides]
    if args.steps is not None:
        opts.steps = args.steps
    run_demo(opts)
    return 0
