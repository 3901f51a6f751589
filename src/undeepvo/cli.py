"""The ``undeepvo`` command line: a thin layer over the library.

Each subcommand lives in ``undeepvo/commands/<name>.py`` and exposes ``add_parser(subparsers)``,
which registers its arguments and sets ``func``. Heavy imports happen inside ``func`` so that
``undeepvo --help`` stays fast.
"""

from __future__ import annotations

import os
import sys

# OpenMP's wait policy must be chosen before torch loads. Idle threads spin by default, which is
# what training and inference want: with PASSIVE (threads sleep between the many small ops of the
# loss) the cpu preset trained at 2.8 instead of 5.5 samples/s on 2 idle cores. The ray caster of
# ``synth`` is the exception: run beside other work on a small CPU, spinning threads made it
# collapse (19 -> 0.3-0.7 frames/s), so it waits passively. An explicit OMP_WAIT_POLICY wins.
if len(sys.argv) > 1 and sys.argv[1] == "synth":
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import importlib

from undeepvo import __version__  # noqa: E402
from undeepvo.errors import UndeepvoError  # noqa: E402

COMMANDS = ["synth", "train", "infer", "eval", "demo", "bench", "export"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="undeepvo",
        description="UnDeepVO: monocular VO with absolute scale and metric depth from unlabeled stereo.",
    )
    parser.add_argument("--version", action="version", version=f"undeepvo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"undeepvo.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"undeepvo.commands.{name}":
                continue  # command not built yet
            raise
        module.add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except UndeepvoError as exc:
        print(f"undeepvo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"undeepvo {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
