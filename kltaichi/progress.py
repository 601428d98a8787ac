"""A dependency-free progress bar on stderr: redrawn in place on a terminal, a few lines in a log."""

from __future__ import annotations

import sys
import time


class Progress:
    """``Progress(total, label)``; ``update(done, note)``; ``close()``. Disabled: does nothing."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None):
        self.total, self.label, self.enabled = max(1, total), label, enabled
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = time.perf_counter()
        self._last_draw = 0.0
        self._last_decile = -1

    def update(self, done: int, note: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        frac = done / self.total
        if self.tty:
            if now - self._last_draw < 0.1 and done < self.total:
                return
            self._last_draw = now
            width = 30
            filled = int(width * frac)
            self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{self.total} "
                              f"{self._eta(now, frac)} {note}\033[K")
            self.stream.flush()
        else:
            decile = int(10 * frac)
            if decile != self._last_decile:
                self._last_decile = decile
                self.stream.write(f"{self.label}: {100 * frac:3.0f}% ({done}/{self.total}) "
                                  f"{self._eta(now, frac)} {note}\n")
                self.stream.flush()

    def _eta(self, now, frac) -> str:
        elapsed = now - self.start
        if frac <= 0:
            return f"{elapsed:.1f}s"
        return f"{elapsed:.1f}s elapsed, {elapsed * (1 - frac) / frac:.1f}s left"

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
