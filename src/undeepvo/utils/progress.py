"""A dependency-free progress bar with rate and ETA.

On a terminal it redraws one line; otherwise (logs, CI) it prints a line at most every
``min_interval`` seconds, so logs stay short.
"""

from __future__ import annotations

import sys
import time


def format_seconds(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """``with Progress(total, "train") as bar: bar.update(1, loss=0.3)``."""

    def __init__(self, total: int | None, desc: str = "", unit: str = "it", stream=None, enabled: bool = True, min_interval: float | None = None):
        self.total = total
        self.desc = desc
        self.unit = unit
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.min_interval = min_interval if min_interval is not None else (0.1 if self.tty else 30.0)
        self.n = 0
        self.start = time.perf_counter()
        self._last_print = 0.0
        self.postfix = ""

    def update(self, n: int = 1, **postfix) -> None:
        self.n += n
        if postfix:
            self.postfix = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in postfix.items())
        now = time.perf_counter()
        if self.enabled and (now - self._last_print >= self.min_interval or self.n == self.total):
            self._last_print = now
            self._drawn_n = self.n
            self._draw(now)

    def _draw(self, now: float, final: bool = False) -> None:
        elapsed = now - self.start
        rate = self.n / elapsed if elapsed > 0 else 0.0
        if self.total:
            frac = min(1.0, self.n / self.total)
            bar = "#" * int(frac * 20)
            eta = (self.total - self.n) / rate if rate > 0 else 0.0
            text = f"{self.desc} [{bar:<20}] {self.n}/{self.total} {rate:.2f} {self.unit}/s elapsed {format_seconds(elapsed)} ETA {format_seconds(eta)}"
        else:
            text = f"{self.desc} {self.n} {self.unit} {rate:.2f} {self.unit}/s elapsed {format_seconds(elapsed)}"
        if self.postfix:
            text += f" | {self.postfix}"
        if self.tty:
            self.stream.write("\r" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            if getattr(self, "_drawn_n", None) != self.n or self.tty:
                self._draw(time.perf_counter(), final=True)
            self.enabled = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
