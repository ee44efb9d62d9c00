"""``M73`` progress lines: the percent done and the minutes left, for the printer's display.

A printer streamed a job over USB cannot tell how far it is; one printing from its card can only
count bytes. Prusa's firmware, Marlin (``LCD_SET_PROGRESS_MANUALLY``, ``USE_M73_REMAINING_TIME``)
and Klipper show what ``M73 P<percent> R<minutes>`` tells them instead. ``slice`` writes them from
its own estimate where the printer profile's ``remaining_times`` says so; ``postprocess`` retimes
those another slicer wrote, since the foam changes how long the print takes.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator

import numpy as np

from .estimate import Estimate, MachineLimits, estimate


def progress_line(elapsed_s: float, total_s: float) -> str:
    """``M73 P<percent done> R<minutes left>`` for a point ``elapsed_s`` seconds into a print of
    ``total_s``: the percent rounded down (100 only at the end), the minutes to the nearest."""
    return f"M73 P{_percent(elapsed_s, total_s)} R{_minutes(total_s - elapsed_s)}"


def _percent(elapsed_s: float, total_s: float) -> int:
    return 100 if elapsed_s >= total_s else min(99, max(0, int(100.0 * elapsed_s / total_s)))


def _minutes(seconds: float) -> int:
    return int(max(0.0, seconds) / 60.0 + 0.5)


def elapsed_at(est: Estimate, marks: int) -> np.ndarray:
    """Seconds elapsed at each of ``marks`` ``;LAYER:`` markers 0 .. marks - 1 of an estimated file:
    what comes before the first is elapsed at it, what comes after the last is the last one's."""
    per = np.zeros(marks)
    got = est.per_layer_s[:marks]
    per[:len(got)] = got
    return est.total_s - float(np.sum(est.per_layer_s)) + np.cumsum(per) - per


def layer_lines(est: Estimate, layers: int) -> list[str]:
    """The lines ``slice`` writes: one for the start of the file, one for each layer's start and
    one for the end template, from the estimate of the whole file."""
    total = est.total_s
    return ([progress_line(0.0, total)] + [progress_line(float(t), total) for t in elapsed_at(est, layers)]
            + [progress_line(total, total)])


def is_progress(line: str) -> bool:
    return line.lstrip()[:3].upper() == "M73" and not line.lstrip()[3:4].isdigit()


def _as_marks(lines: Iterable[str], count: list[int]) -> Iterator[str]:
    """The lines with each M73 line as a ``;LAYER:<k>`` marker (k counting them) and the file's own
    layer markers blanked, so that the estimator's per-layer times are the times between M73s."""
    k = 0
    for ln in lines:
        s = ln.lstrip()
        if s.startswith(";LAYER"):
            yield ""
        elif is_progress(ln):
            yield f";LAYER:{k}"
            k += 1
        else:
            yield ln
    count[0] = k


def timeline(lines: Iterable[str], limits: MachineLimits | None = None) -> tuple[float, np.ndarray]:
    """(estimated seconds in all, seconds elapsed at each M73 line in order) of a G-code file."""
    count = [0]
    est = estimate(_as_marks(lines, count), limits)
    return est.total_s, elapsed_at(est, count[0])


_WORD = re.compile(r"([A-Za-z])(-?\d+(?:\.\d*)?)")


def retimed(line: str, before: tuple[float, float], after: tuple[float, float]) -> str:
    """An M73 line another slicer wrote, for the file as changed: ``before`` and ``after`` are (total,
    elapsed here) estimated on the old file and on the new. P (and Q, the stealth mode's) become the
    new percent, R the new minutes left; S (stealth minutes left), C and D (minutes to the next
    filament change, normal and stealth), which the estimator does not replay, are scaled by the
    new time left over the old. Other words, the spacing and any comment stay."""
    total, now = after
    left_new = max(0.0, total - now)
    left_old = max(0.0, before[0] - before[1])
    scale = left_new / left_old if left_old > 0 else 1.0
    pct = str(_percent(now, total))
    code_end = len(line) - len(line.lstrip()) + 3
    body, sep, comment = line[code_end:].partition(";")

    def word(m: re.Match) -> str:
        letter, value = m.group(1), m.group(2)
        up = letter.upper()
        if up in "PQ":
            return letter + pct
        if up == "R":
            return letter + str(_minutes(left_new))
        if up in "SCD":
            return letter + str(int(float(value) * scale + 0.5))
        return m.group(0)

    return line[:code_end] + _WORD.sub(word, body) + sep + comment
