"""Progress bars: tqdm, with the package's settings in one place.

On a terminal the bar redraws about ten times a second; in logs and CI (not a terminal) it
writes a line at most every 30 s, so logs stay short. A bar that saw no update (a command that
failed before its first item) prints nothing, so an error stays the only line on stderr.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


class Progress(tqdm):
    """``with Progress(total, "train") as bar: bar.update(1, loss=0.3)``: tqdm whose ``update``
    also takes postfix values (shown after the rate)."""

    def __init__(self, total: int | None, desc: str = "", unit: str = "it", stream=None, enabled: bool = True,
                 min_interval: float | None = None):
        stream = stream or sys.stderr
        tty = hasattr(stream, "isatty") and stream.isatty()
        # delay: no empty bar drawn at the start (tqdm then draws only from an update, or at close).
        super().__init__(total=total, desc=desc, unit=unit, file=stream, disable=not enabled, dynamic_ncols=True,
                         mininterval=min_interval if min_interval is not None else (0.1 if tty else 30.0), delay=1.0)

    def close(self) -> None:
        # tqdm skips the final line while the delay has not passed: none without work, always with some.
        self.delay = float("inf") if self.n == 0 else 0.0
        super().close()

    def update(self, n: int = 1, **postfix) -> bool | None:
        if postfix:
            self.set_postfix({k: f"{v:.4g}" if isinstance(v, float) else v for k, v in postfix.items()}, refresh=False)
        return super().update(n)
