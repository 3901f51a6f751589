"""Stop training cleanly on SIGINT (Ctrl-C) and SIGTERM (``timeout``, schedulers, preemption).

A signal does not stop training where it lands: :class:`StopSignals` only records it. The trainer
asks :meth:`StopSignals.agreed` once per step, finishes that step, writes an atomic checkpoint and
raises :class:`~undeepvo.errors.Interrupted`, so ``--resume`` continues exactly.

Under torchrun every rank must stop after the same step, or rank 0 would checkpoint one step and
the others wait forever in the next all-reduce. The signal reaches the ranks at different moments
(a terminal sends SIGINT to every process, torchrun's agent forwards its own SIGINT/SIGTERM to each
worker), so :meth:`StopSignals.agreed` all-reduces one small flag per step (MAX over ranks): one
rank's signal stops all of them after the same step.

A repeated signal more than :data:`REPEAT_GRACE_S` after the first stops at once (the usual
"press Ctrl-C again to quit"), without a new checkpoint. Repeats within that grace are the same
request delivered twice (the terminal and torchrun's agent both send one) and are ignored.
"""

from __future__ import annotations

import signal
import time

import torch
import torch.distributed as dist

from undeepvo.errors import Interrupted
from undeepvo.training.distributed import DistInfo

HANDLED = (signal.SIGINT, signal.SIGTERM)
REPEAT_GRACE_S = 1.0


def exit_code(signum: int) -> int:
    """The shell's convention: 128 + the signal number (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + int(signum)


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


class StopSignals:
    """Record SIGINT/SIGTERM while the ``with`` block runs; the previous handlers come back after.

    Only the main thread can install handlers; elsewhere (a library user training in a worker
    thread) the block installs nothing and never asks to stop.

    Example::

        with StopSignals() as signals:
            for batch in loader:
                if signals.agreed(dist_info):  # the previous step is finished
                    save(); break
                step(batch)

    (or :meth:`install` and :meth:`restore` where a ``with`` block does not fit).
    """

    def __init__(self, signals=HANDLED):
        self.signals = tuple(signals)
        self.received: int | None = None  # the first signal's number
        self._first_time = 0.0
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        now = time.monotonic()
        if self.received is None:
            self.received, self._first_time = signum, now
            return
        if now - self._first_time > REPEAT_GRACE_S:
            # Asked again: stop now. KeyboardInterrupt unwinds through every ``finally``
            # (an unfinished checkpoint's temp file is removed; the last complete one stays).
            raise KeyboardInterrupt

    def install(self) -> "StopSignals":
        """Record the signals from now on (the previous handlers are kept for :meth:`restore`)."""
        try:
            for signum in self.signals:
                self._previous[signum] = signal.signal(signum, self._handle)
        except ValueError:  # not the main thread: leave signals alone
            self.restore()
        return self

    def restore(self) -> None:
        """Put the previous handlers back."""
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def __enter__(self) -> "StopSignals":
        return self.install()

    def __exit__(self, *exc) -> None:
        self.restore()

    def agreed(self, info: DistInfo) -> int | None:
        """The signal that stops every rank after this step, or None to go on.

        Single process: the recorded signal. Distributed: a MAX all-reduce of one int32 per step
        (every rank must call this at the same point of each step).
        """
        if not info.distributed:
            return self.received
        flag = torch.tensor([self.received or 0], dtype=torch.int32, device=info.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        value = int(flag.item())
        if value and self.received is None:
            self.received = value  # another rank's signal; this rank stops with it
        return value or None


def interrupted(signum: int, step: int, total_steps: int | None, checkpoint, out_dir, info: DistInfo) -> Interrupted:
    """The one-line error that ends an interrupted run: which signal, after which step, where the
    checkpoint is and how to continue. Its ``exit_code`` is 130 for SIGINT and 143 for SIGTERM."""
    of = f" of {total_steps}" if total_steps else ""
    ranks = f" (all {info.world_size} ranks)" if info.distributed else ""
    return Interrupted(
        f"interrupted by {signal_name(signum)}: stopped after step {step}{of}{ranks}; checkpoint {checkpoint} "
        f"written; continue with: undeepvo train --out {out_dir} --resume",
        exit_code(signum),
    )
