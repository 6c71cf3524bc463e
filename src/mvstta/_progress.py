"""A dependency-free progress line for long work (private)."""

from __future__ import annotations

import sys
import time


class Progress:
    """``Progress(total, desc)``; ``update(done, **values)`` redraws ``desc: done/total  k=v ...  elapsed, ~left``.

    Writes to stderr; when stderr is not a terminal it prints a line every ``every`` updates instead.
    """

    def __init__(self, total: int, desc: str, start: int = 0, enabled: bool = True, every: int = 25) -> None:
        self.total, self.desc, self.start, self.enabled, self.every = total, desc, start, enabled, every
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()
        self._last = None

    def update(self, done: int, **values: float) -> None:
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.t0
        rate = (done - self.start) / elapsed if elapsed > 0 and done > self.start else 0.0
        left = (self.total - done) / rate if rate > 0 else float("nan")
        vals = "  ".join(f"{k}={v:.4g}" for k, v in values.items())
        line = f"{self.desc}: {done}/{self.total}  {vals}  {elapsed:.0f}s elapsed, ~{left:.0f}s left"
        if self.tty:
            sys.stderr.write("\r" + line[:200].ljust(100))
            if done >= self.total:
                sys.stderr.write("\n")
        elif done % self.every == 0 or done >= self.total or done == self.start + 1:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()
