"""Progress of long stages on a terminal (files, rows, elapsed time); silent otherwise."""

from __future__ import annotations

import sys
import time


class Progress:
    """A one-line progress display on stderr, shown only when stderr is a terminal.

    Parameters
    ----------
    label : stage name shown first.
    total : number of items (files) expected.
    enabled : force on/off; default: ``sys.stderr.isatty()``.
    """

    def __init__(self, label: str, total: int, enabled: bool | None = None):
        self.label = label
        self.total = total
        self.done = 0
        self.rows = 0
        self.started = time.perf_counter()
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._last = 0.0

    def advance(self, rows: int = 0, note: str = "") -> None:
        """Count one finished item and its rows; redraw at most 10 times a second."""
        self.done += 1
        self.rows += rows
        now = time.perf_counter()
        if self.enabled and (now - self._last > 0.1 or self.done == self.total):
            self._last = now
            sys.stderr.write(f"\r{self.label}: {self.done}/{self.total} files, "
                             f"{self.rows:,} rows, {now - self.started:.1f} s {note}\x1b[K")
            sys.stderr.flush()

    def close(self) -> None:
        """End the line."""
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()
