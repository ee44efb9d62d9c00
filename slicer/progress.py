"""A terminal progress bar for long work (layers), silent when quiet or not on a terminal."""

from __future__ import annotations

import os
import sys
import time

BAR = 30                        # the bar's characters, where the terminal is wide enough
MIN_BAR = 5                     # narrower than this, no bar: the counts alone


def columns(stream) -> int:
    """The width of the terminal ``stream`` is on: ``COLUMNS`` where it says (as
    ``shutil.get_terminal_size`` reads it: a user's, or a terminal that sets it), else the terminal's own
    (that of ``stream``, standard error: standard output may be a file or a pipe), else 80."""
    try:
        width = int(os.environ.get("COLUMNS", ""))
    except ValueError:
        width = 0
    if width > 0:
        return width
    try:
        return os.get_terminal_size(stream.fileno()).columns or 80
    except (AttributeError, OSError, ValueError):
        return 80


class Progress:
    def __init__(self, total: int, label: str, quiet: bool = False, stream=None):
        self.total = max(int(total), 1)
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = not quiet and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.start = time.monotonic()
        self.done = 0

    def step(self, note: str = "") -> None:
        self.done += 1
        if not self.enabled:
            return
        frac = self.done / self.total
        elapsed = time.monotonic() - self.start
        eta = elapsed / frac - elapsed if frac > 0 else 0.0
        self.stream.write("\r" + self.line(frac, note, eta, columns(self.stream)))
        self.stream.flush()

    def line(self, frac: float, note: str, eta: float, width: int) -> str:
        """The bar's line within ``width`` columns less one (a line that reaches the last column wraps on
        some terminals, and each update would then start a line of its own), padded with blanks over the
        longer line it replaces: the bar narrowed, else left out, else the line cut."""
        fit = max(width - 1, 1)
        rest = f" {self.done}/{self.total} {note} ETA {eta:4.0f}s "
        size = min(BAR, fit - len(self.label) - len(rest) - 3)
        if size >= MIN_BAR:
            text = f"{self.label} [{'#' * int(size * frac):<{size}}]{rest}"
        else:
            text = f"{self.label}{rest}"
        return text[:fit].ljust(fit)

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
