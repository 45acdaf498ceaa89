"""Progress for long work: a tqdm bar on a terminal, a periodic one-line status otherwise (logs, CI)."""

from __future__ import annotations

import sys
import time

from tqdm import tqdm


class Progress:
    def __init__(
        self, total: int, desc: str, unit: str = "it", quiet: bool = False, every_s: float = 10.0
    ) -> None:
        self.total, self.desc, self.unit, self.quiet = total, desc, unit, quiet
        self.tty = sys.stderr.isatty()
        self.done = 0
        self._start = time.monotonic()
        self._last_line = self._start
        self.every_s = every_s
        self.bar = (
            tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True)
            if (self.tty and not quiet)
            else None
        )

    def update(self, done: int) -> None:
        """Set the absolute amount done."""
        if self.bar is not None:
            self.bar.update(done - self.done)
        self.done = done
        now = time.monotonic()
        if self.bar is None and not self.quiet and now - self._last_line >= self.every_s:
            self._last_line = now
            print(self.line(), file=sys.stderr, flush=True)

    def line(self) -> str:
        elapsed = max(time.monotonic() - self._start, 1e-9)
        rate = self.done / elapsed
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        return f"{self.desc}: {self.done}/{self.total} {self.unit} ({rate:.0f} {self.unit}/s, ETA {eta:.0f}s)"

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif not self.quiet and self.done:
            print(self.line(), file=sys.stderr, flush=True)
