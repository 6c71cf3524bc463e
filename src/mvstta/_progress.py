"""Progress of long work on stderr (private): a tqdm bar on a terminal, plain lines otherwise."""

from __future__ import annotations

import math
import sys
import time


class Progress:
    """``Progress(total, desc)``; ``update(done, **values)`` after each item.

    On a terminal: a tqdm bar with the rate, the elapsed and the remaining time and ``values``. Otherwise (a log
    file, a batch job) one line every ``every`` items or every ``interval`` seconds, whichever comes first, and at
    the first and the last item. ``left=`` given to `update` replaces the estimate from the mean rate
    (``math.nan``: not known yet), for work whose items differ in cost.
    """

    def __init__(self, total: int, desc: str, start: int = 0, enabled: bool = True, every: int = 25,
                 interval: float = 10.0) -> None:
        self.total, self.desc, self.start, self.enabled, self.every = total, desc, start, enabled, every
        self.interval = interval
        self.t0 = self._shown = time.perf_counter()
        self._last = start
        self._bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=start, desc=desc, file=sys.stderr, dynamic_ncols=True,
                             smoothing=0.1)

    def update(self, done: int, left: float | None = None, **values: float) -> None:
        if not self.enabled:
            return
        shown = {k: f"{v:.4g}" for k, v in values.items()}
        if left is not None:
            shown["left"] = "?" if math.isnan(left) else f"~{left:.0f}s"
        if self._bar is not None:
            self._bar.set_postfix(shown, refresh=False)
            self._bar.update(done - self._bar.n)
            if done >= self.total:
                self._bar.close()
            return
        now = time.perf_counter()
        if not (done >= self.total or done == self.start + 1 or done - self._last >= self.every
                or now - self._shown >= self.interval):
            return
        self._last, self._shown = done, now
        sys.stderr.write(self.line(done, now - self.t0, shown if left is not None else
                                   {**shown, "left": self._estimate(done, now - self.t0)}) + "\n")
        sys.stderr.flush()

    def line(self, done: int, elapsed: float, shown: dict[str, str]) -> str:
        """``desc: done/total (pct)  k=v ...  elapsed``."""
        pct = 100.0 * done / self.total if self.total else 100.0
        vals = "".join(f"  {k}={v}" for k, v in shown.items())
        return f"{self.desc}: {done}/{self.total} ({pct:.0f}%){vals}  {elapsed:.0f}s elapsed"

    def _estimate(self, done: int, elapsed: float) -> str:
        rate = (done - self.start) / elapsed if elapsed > 0 and done > self.start else 0.0
        return f"~{(self.total - done) / rate:.0f}s" if rate > 0 else "?"
