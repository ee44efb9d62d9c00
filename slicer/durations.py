"""Durations as slicers write them in G-code comments: ``1d 2h 3m 4s``."""

from __future__ import annotations

import re

_UNIT = re.compile(r"(\d+(?:\.\d+)?)\s*([dhms])")


def format_duration(seconds: float) -> str:
    """PrusaSlicer's style: '1h 2m 3s'."""
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    parts = [f"{d}d"] * bool(d) + [f"{h}h"] * bool(d or h) + [f"{m}m"] * bool(d or h or m) + [f"{s}s"]
    return " ".join(parts)


def parse_duration(text: str) -> float | None:
    """``"1d 2h 3m 4s"`` (any subset) -> seconds; None when it has no unit."""
    parts = _UNIT.findall(text)
    if not parts:
        return None
    scale = {"d": 86400, "h": 3600, "m": 60, "s": 1}
    return float(sum(float(v) * scale[u] for v, u in parts))
