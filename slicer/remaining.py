"""What a G-code file says of its own time: ``M73`` progress lines and the summary comments.

A printer streamed a job over USB cannot tell how far it is; one printing from its card can only
count bytes. Prusa's firmware, Marlin (``LCD_SET_PROGRESS_MANUALLY``, ``USE_M73_REMAINING_TIME``)
and Klipper show what ``M73 P<percent> R<minutes>`` tells them instead. ``slice`` writes them from
its own estimate where the printer profile's ``remaining_times`` says so. ``postprocess`` retimes
those another slicer wrote (and Cura's ``;TIME_ELAPSED:``), and its summary comments of time and
filament, which hosts show and plan by, since the foam changes both.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator

import numpy as np

from .durations import format_duration, parse_duration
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
    what comes before the first is elapsed at it, what comes after the last is the last one's; at
    a marker with nothing after it, the whole of the estimate (not the sums' rounding short of it:
    100%, no time left)."""
    per = np.zeros(marks)
    got = est.per_layer_s[:marks]
    per[:len(got)] = got
    before = est.total_s - float(np.sum(est.per_layer_s))
    if before < 1e-6:                   # nothing before the first, but for the sums' rounding
        before = 0.0
    elapsed = before + np.cumsum(per) - per
    elapsed[np.cumsum(per[::-1])[::-1] == 0.0] = est.total_s
    return elapsed


def progress_lines(est: Estimate, marks: list[int], at_layer: list[bool], end: int) -> tuple[list[int], list[str]]:
    """Where ``slice`` writes its M73 lines and what they say: (character offsets in the body,
    lines). ``est`` is the estimate of the body with each mark (a ``;LAYER:`` or ``;TYPE:`` line, or a
    line start between them, at ``marks``; ``at_layer``: which are layers' starts) as a layer
    marker; ``end`` is where the end template starts. One line at the start, one before every
    layer, one at any other mark where the percent or the minutes left have changed since the last
    (as PrusaSlicer writes them), and ``M73 P100 R0`` before the end template."""
    total = est.total_s
    offsets, lines = [0], [progress_line(0.0, total)]
    for off, layer, t in zip(marks, at_layer, elapsed_at(est, len(marks))):
        if off >= end:
            break
        line = progress_line(float(t), total)
        if layer or line != lines[-1]:
            offsets.append(off)
            lines.append(line)
    return offsets + [end], lines + [progress_line(total, total)]


def is_mark(line: str) -> bool:
    """An M73 line, or Cura's ``;TIME_ELAPSED:`` (seconds elapsed at a layer's end)."""
    if line[:1] not in _MARK_STARTS:
        return False
    s = line.lstrip()
    return (s[:3].upper() == "M73" and not s[3:4].isdigit()) or s.startswith(";TIME_ELAPSED:")


_MARK_STARTS = frozenset("Mm; \t")


def _as_marks(lines: Iterable[str], count: list[int]) -> Iterator[str]:
    """The lines with each mark (:func:`is_mark`) as a ``;LAYER:<k>`` marker (k counting them) and the
    file's own layer markers blanked, so that the estimator's per-layer times are the times between
    marks."""
    k = 0
    for ln in lines:
        s = ln.lstrip()
        if s.startswith(";LAYER"):
            yield ""
        elif is_mark(ln):
            yield f";LAYER:{k}"
            k += 1
        else:
            yield ln
    count[0] = k


def timeline(lines: Iterable[str], limits: MachineLimits | None = None) -> tuple[float, np.ndarray]:
    """(estimated seconds in all, seconds elapsed at each mark (:func:`is_mark`) in order) of a G-code
    file."""
    count = [0]
    est = estimate(_as_marks(lines, count), limits)
    return est.total_s, elapsed_at(est, count[0])


def _every(lines: Iterable[str], every: int, count: list[int]) -> Iterator[str]:
    """The lines with a ``;LAYER:<k>`` marker before lines 1, 1 + every, 1 + 2 every, ... and the
    file's own layer markers blanked; ``count``: [markers, lines]."""
    k = no = 0
    for no, ln in enumerate(lines, start=1):
        if no % every == 1 % every:
            yield f";LAYER:{k}"
            k += 1
        yield "" if ln.lstrip().startswith(";LAYER") else ln
    count[:] = [k, no]


def timeline_by_line(lines: Iterable[str], every: int = 100,
                     limits: MachineLimits | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """(estimated seconds in all, file lines 1, 1 + every, 1 + 2 every, ... and one past the last,
    the seconds elapsed as each begins) of a G-code file: what a print host needs to tell the time
    left from the line the printer is at."""
    every = max(1, every)
    count = [0, 0]
    est = estimate(_every(lines, every, count), limits)
    starts = np.append(1 + every * np.arange(count[0]), count[1] + 1)
    return est.total_s, starts, np.append(elapsed_at(est, count[0]), est.total_s)


_WORD = re.compile(r"([A-Za-z])(-?\d+(?:\.\d*)?)")


def retimed(line: str, before: tuple[float, float], after: tuple[float, float]) -> str:
    """A mark (:func:`is_mark`) another slicer wrote, for the file as changed: ``before`` and
    ``after`` are (total, elapsed here) estimated on the old file and on the new. In an M73 line, P
    (and Q, the stealth mode's) become the new percent, R the new minutes left; S (stealth minutes
    left), C and D (minutes to the next filament change, normal and stealth), which the estimator
    does not replay, are scaled by the new time left over the old; other words, the spacing and
    any comment stay. ``;TIME_ELAPSED:`` (the slicer's own estimate) is moved by the time the
    change added before it (new elapsed less old), and left as it was where that is nothing."""
    total, now = after
    if line.lstrip().startswith(";TIME_ELAPSED:"):
        shift = now - before[1]
        try:
            old = float(line.split(":", 1)[1])
        except ValueError:
            return line
        if abs(shift) < 5e-4:
            return line
        return f";TIME_ELAPSED:{old + shift:.6f}" + line[len(line.rstrip("\r")):]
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


_SUMMARY = re.compile(r"^(; *(?:estimated printing time \((normal|silent) mode\)"
                      r"|(?:total )?filament used \[(?:mm|cm3|g)\]|(?:total )?filament cost) *= *)(.*?)(\r?)$")
_ORCA_TIMES = re.compile(r"^(; *model printing time: *)(.*?)(; *total estimated time: *)(.*?)(\r?)$")
_ORCA_FILAMENT = re.compile(r"^(; *total filament (?:length \[mm\]|volume \[cm\^3\]|weight \[g\]) *: *)(.*?)(\r?)$")
_CURA_TIME = re.compile(r"^(;TIME: *)(\d+(?:\.\d*)?)( *\r?)$")
_CURA_FILAMENT = re.compile(r"^(;Filament used: *)(.*?)(\r?)$")
_NUMBER = re.compile(r"\d+(?:\.\d+)?")
_STATED = re.compile(r"^;\s*(?:estimated printing time(?: \(normal mode\))?\s*=|(?:model printing time:.*?;\s*)?"
                     r"total estimated time:)\s*(.+?)\s*$")


def stated_time(line: str) -> float | None:
    """The seconds a summary comment says the whole file takes, or None for any other line: the
    slicer's own estimate as PrusaSlicer, SuperSlicer, Orca and foamslicer write it (``; estimated
    printing time (normal mode) = 1h 2m 3s``), Orca's and Bambu's header (``; model printing time:
    ...; total estimated time: 1h 5m``) and Cura's ``;TIME:<s>``."""
    if not line.startswith(";") or ("time" not in line and "TIME" not in line):   # most comments, quickly
        return None
    m = _STATED.match(line)
    if m:
        return parse_duration(m.group(1))
    m = _CURA_TIME.match(line.strip())
    return float(m.group(2)) if m else None


def summary_line(line: str, times: tuple[float, float], filament: tuple[float, float]) -> str | None:
    """A summary comment of the slicer's (PrusaSlicer's and Orca's ``; estimated printing time
    (normal mode) = 1h 2m 3s``, ``(silent mode)``, ``; filament used [mm] = ...``, ``[cm3]``, ``[g]``,
    ``; filament cost = ...`` and their ``total`` forms; the header lines of Orca's and Bambu's
    ``; model printing time: ...; total estimated time: ...`` and ``; total filament length [mm] :
    ...``, ``volume [cm^3]``, ``weight [g]``; Cura's ``;TIME:<s>`` and ``;Filament used: <m>m``)
    rewritten for the changed file, or None for any other line. ``times``: the estimate of
    the old file and of the new; ``filament``: the filament of each. The normal-mode time and Cura's
    (the slicer's own estimates) are moved by new less old, so that they keep the slicer's
    reckoning; the stealth mode's, which the estimator does not replay, and every filament figure
    (one per extruder) are scaled by new over old."""
    if not line.startswith(";"):
        return None
    t_scale = times[1] / times[0] if times[0] > 0 else 1.0
    f_scale = filament[1] / filament[0] if filament[0] > 0 else 1.0

    def scaled(text: str, k: float) -> str:
        def one(m: re.Match) -> str:
            digits = len(m.group(0).partition(".")[2])
            return f"{float(m.group(0)) * k:.{digits}f}"
        return _NUMBER.sub(one, text)

    m = _SUMMARY.match(line)
    if m:
        head, mode, value, eol = m.groups()
        if mode:
            old = parse_duration(value)
            if old is None:
                return line
            return head + format_duration(max(0.0, old + times[1] - times[0]) if mode == "normal"
                                          else old * t_scale) + eol
        return head + scaled(value, f_scale) + eol
    m = _ORCA_TIMES.match(line)
    if m:
        parts = list(m.groups())
        for k in (1, 3):
            old = parse_duration(parts[k])
            if old is not None:
                parts[k] = format_duration(max(0.0, old + times[1] - times[0]))
        return "".join(parts)
    m = _ORCA_FILAMENT.match(line)
    if m:
        return m.group(1) + scaled(m.group(2), f_scale) + m.group(3)
    m = _CURA_TIME.match(line)
    if m:
        return m.group(1) + str(int(round(max(0.0, float(m.group(2)) + times[1] - times[0])))) + m.group(3)
    m = _CURA_FILAMENT.match(line)
    if m:
        return m.group(1) + scaled(m.group(2), f_scale) + m.group(3)
    return None
