"""Time left in a print, from the line the printer has taken.

The file's own estimate (``slicer.estimate``, replayed on it once when the job starts:
``slicer.remaining.timeline_by_line``) says how many seconds of printing lie before each line, so
the time left is the estimate's from the last confirmed line, not the share of commands left: a
foam layer is thousands of short moves a minute, a solid layer or the slow first layer a few long
ones, and a count of commands runs fast through the one and stalls on the other. The estimate is
then held to the printer's own pace: once a minute of the estimate has printed since the first layer
began (heating, homing and levelling before it take time the estimate does not know), the time left
is scaled by the seconds the printer took over the seconds the estimate gave, within 0.5..2. Until
then it is scaled by the slicer's own total over ours, where the file states one. A pause restarts
the measurement; the time the printer says it is busy with one command (``busy: processing``, a
heating wait's ``W:`` reports: an ``M109`` or a filament change mid-print, homing, levelling), which
the estimate counts as nothing, is left out of its pace.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .gcodeinfo import GcodeInfo

MAX_POINTS = 50_000            # lines of the file whose elapsed time is kept, at most
MIN_MEASURED_S = 60.0          # estimated seconds printed before the printer's pace is trusted
PACE_LIMITS = (0.5, 2.0)


class Eta:
    """``left(now, line)``: seconds left when the printer has taken file line ``line``."""

    def __init__(self, total_s: float, lines: np.ndarray, elapsed: np.ndarray, *, settled_line: int = 0,
                 stated_s: float | None = None):
        self.total = float(total_s)
        self.lines = np.asarray(lines, dtype=float)
        self.elapsed = np.asarray(elapsed, dtype=float)
        self.settled_line = settled_line
        lo, hi = PACE_LIMITS
        self.prior = min(hi, max(lo, stated_s / self.total)) if stated_s and self.total > 0 else 1.0
        self._ref: tuple[float, float, float] | None = None   # (wall clock, estimate, busy seconds) then
        self._busy_s = 0.0                                    # seconds busy with one command, in all
        self._busy_since: float | None = None

    @classmethod
    def for_file(cls, info: GcodeInfo, start_line: int = 0) -> Eta:
        """The estimate of the G-code file ``info`` describes (``read_info``), at every line of a file
        of up to 50,000 lines, every k-th of a longer one; its pace is measured from the first
        layer's line or the line a resumed job starts after, whichever is later; the file's own
        estimate (``info.estimate_s``) is the prior."""
        from slicer.gcodeparse import GcodeNumberError
        from slicer.remaining import timeline_by_line

        from .gcodeinfo import open_gcode

        try:
            with open_gcode(info.path) as fh:
                total, lines, elapsed = timeline_by_line((line.rstrip("\n") for line in fh),
                                                         every=max(1, info.lines // MAX_POINTS))
        except GcodeNumberError as exc:            # a damaged line: named by its file and its line there
            with open_gcode(info.path) as fh:      # (the timeline's reader counts the marks it puts in)
                at = next((no for no, line in enumerate(fh, start=1) if " ".join(line.split()) == exc.text),
                          exc.line)
            raise GcodeNumberError(at, exc.text, exc.why).with_path(info.path) from None
        first = info.layer_lines[0] if info.layer_lines else 0
        return cls(total, lines, elapsed, settled_line=max(first, start_line + 1), stated_s=info.estimate_s)

    def done(self, line: int) -> float:
        """Estimated seconds of printing before file line ``line`` ends."""
        if not len(self.lines):
            return 0.0
        return float(np.interp(line + 1, self.lines, self.elapsed, right=self.total))

    def printed(self, line: int) -> float | None:
        """The share of the estimated printing time done when file line ``line`` is (None: no moves)."""
        return min(1.0, max(0.0, self.done(line) / self.total)) if self.total > 0 else None

    def hold(self) -> None:
        """The printer is not printing (paused): measure its pace afresh afterwards."""
        self._ref = None

    def busy(self, now: float, busy: bool) -> None:
        """Whether the printer says it is busy with one command at wall-clock time ``now``."""
        if busy and self._busy_since is None:
            self._busy_since = now
        elif not busy and self._busy_since is not None:
            self._busy_s += now - self._busy_since
            self._busy_since = None

    def _busy_until(self, now: float) -> float:
        return self._busy_s + (now - self._busy_since if self._busy_since is not None else 0.0)

    def left(self, now: float, line: int) -> float | None:
        if self.total <= 0:
            return None
        est = self.done(line)
        pace = self.prior
        if self._ref is None:
            if line >= self.settled_line:
                self._ref = (now, est, self._busy_until(now))
        elif est - self._ref[1] >= MIN_MEASURED_S:
            lo, hi = PACE_LIMITS
            printing = now - self._ref[0] - (self._busy_until(now) - self._ref[2])
            pace = min(hi, max(lo, printing / (est - self._ref[1])))
        return max(0.0, self.total - est) * pace
