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
if len(sys.argv) > 1 and sys.argv[1] in ("synth", "synth-raw"):
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import importlib
import signal

from undeepvo import __version__  # noqa: E402
from undeepvo.errors import Interrupted, UndeepvoError  # noqa: E402

COMMANDS = ["synth", "synth_raw", "train", "infer", "eval", "prepare", "demo", "bench", "export"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="undeepvo",
        description="UnDeepVO: monocular VO with absolute scale and metric depth from unlabeled stereo.",
    )
    parser.add_argument("--version", action="version", version=f"undeepvo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        # No try/except: a command module missing from an installed package is a packaging error,
        # and hiding the command would only move the surprise to the user.
        importlib.import_module(f"undeepvo.commands.{name}").add_parser(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that every ``finally`` runs (temporary outputs are removed)."""


def _raise_terminated(signum, frame):
    raise Terminated


def main(argv=None) -> int:
    """Run one command; returns the exit status.

    0: done. 2: an error the user can fix, printed as one line. 130 / 143: stopped by SIGINT /
    SIGTERM (``train`` first finishes its step and writes a checkpoint, and says so).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    previous = _install_sigterm()
    try:
        result = args.func(args)
    except Interrupted as exc:  # a clean stop, not an error
        _say(f"undeepvo {args.command}: {exc}")
        return exc.exit_code
    except UndeepvoError as exc:
        _say(f"undeepvo {args.command}: error: {exc}")
        return 2
    except KeyboardInterrupt as exc:
        terminated = isinstance(exc, Terminated)
        _say(f"undeepvo {args.command}: interrupted by {'SIGTERM' if terminated else 'SIGINT'}")
        return 143 if terminated else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return int(result or 0)


def _say(line: str) -> None:
    """Write ``line`` and its newline to stderr in one call. ``print`` writes them separately when
    stderr is unbuffered (``PYTHONUNBUFFERED``), so the closing lines of the ranks of one torchrun
    job, which share the pipe, could run together; one write of a short line to a pipe is atomic."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


def _install_sigterm():
    """Turn SIGTERM into :class:`Terminated` (the default kills without a word or any cleanup).
    Returns the previous handler, or None where handlers cannot be set (not the main thread)."""
    try:
        return signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:
        return None


if __name__ == "__main__":
    sys.exit(main())
