"""Progress displays, all drawn with ``rich`` (one style for the whole tool): a live bar on a terminal,
a line every 10% in a log (stderr not a terminal)."""

from __future__ import annotations

import sys
import time


def _console(stream):
    from rich.console import Console

    return Console(file=stream or sys.stderr, highlight=False, soft_wrap=True)


class Progress:
    """``Progress(total, label)``; ``update(done, note)``; ``close()``. Disabled: does nothing."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None):
        self.total, self.label, self.enabled = max(1, total), label, enabled
        self.start = time.perf_counter()
        self._last_decile = -1
        self._bar = None
        if not enabled:
            return
        self.console = _console(stream)
        if self.console.is_terminal:
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(),
                                     TextColumn("{task.fields[note]}"), console=self.console, transient=False)
            self._task = self._bar.add_task(label, total=self.total, note="")
            self._bar.start()

    def update(self, done: int, note: str = "") -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=done, note=note)
            return
        frac = done / self.total
        decile = int(10 * frac)
        if decile != self._last_decile:
            self._last_decile = decile
            self.console.print(f"{self.label}: {100 * frac:3.0f}% ({done}/{self.total}) {self._eta(frac)} {note}")

    def _eta(self, frac) -> str:
        elapsed = time.perf_counter() - self.start
        if frac <= 0:
            return f"{elapsed:.1f}s"
        return f"{elapsed:.1f}s elapsed, {elapsed * (1 - frac) / frac:.1f}s left"

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


class SweepProgress:
    """A sweep's members: done, running, failed, and the ETA (from the members finished in this session)."""

    def __init__(self, total: int, skipped: int = 0, enabled: bool = True, stream=None):
        self.total, self.finished, self.failed, self.skipped = total, skipped, 0, skipped
        self.active = 0
        self.start = time.perf_counter()
        self.enabled = enabled
        self._live = None
        if not enabled:
            return
        self.console = _console(stream)
        if skipped:
            self.console.print(f"sweep: {skipped} of {total} members already complete, skipped")
        if self.console.is_terminal:
            from rich.live import Live

            self._live = Live(self._text(), console=self.console, refresh_per_second=4, transient=False)
            self._live.start()

    def _text(self):
        from rich.text import Text

        done_here = self.finished - self.skipped
        left = self.total - self.finished
        eta = ""
        if done_here > 0 and left > 0:
            eta = f", about {(time.perf_counter() - self.start) / done_here * left:.0f} s left"
        return Text(f"sweep: {self.finished}/{self.total} done, {self.active} running, {self.failed} failed, "
                    f"{time.perf_counter() - self.start:.0f} s elapsed{eta}")

    def running(self, count: int) -> None:
        self.active = count
        self._refresh()

    def done(self, ok: bool, name: str, error: str = "") -> None:
        self.finished += 1
        self.failed += not ok
        self.active = min(self.active, self.total - self.finished)
        if not self.enabled:
            return
        if not ok:
            self.console.print(f"sweep: member {name} failed: {error}")
        if self._live is None:
            self.console.print(self._text())
        self._refresh()

    def _refresh(self) -> None:
        if self._live is not None:
            self._live.update(self._text())

    def close(self) -> None:
        if self._live is not None:
            self._live.update(self._text())
            self._live.stop()
            self._live = None
