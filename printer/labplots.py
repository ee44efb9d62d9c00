"""PNG plots of the lab report, drawn with Pillow (no matplotlib): curves and ratio bars.

Axes get 'nice' ticks (1, 2, 5 x 10^k); text uses Pillow's default bitmap font, as the slicer's
previews do (``slicer.preview``: ``draw_title``, ``save_png``).
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from slicer.preview import draw_title, save_png

__all__ = ["curves_png", "nice_ticks", "ratios_png"]

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
W, H, LEFT, RIGHT, TOP, BOTTOM = 900, 600, 80, 190, 40, 60


def nice_ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.floor(lo / step + 1e-9)
    last = math.ceil(hi / step - 1e-9)
    return [round(i * step, 12) for i in range(first, last + 1)]


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def _span(lo: float, hi: float) -> tuple[float, float, list[float]]:
    """An axis over the data, lo to hi (1 wide where they are one), and its nice ticks inside it: not
    widened to the ticks around it (a tension curve's noise of -0.3 MPa took the axis to -20)."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        lo = lo if math.isfinite(lo) else 0.0
        hi = lo + 1.0
    eps = 1e-9 * (hi - lo)
    return lo, hi, [v for v in nice_ticks(lo, hi) if lo - eps <= v <= hi + eps]


class _Axes:
    def __init__(self, draw, xlo, xhi, ylo, yhi, xlabel, ylabel, xticks=True, xlabel_at=28):
        self.d = draw
        self.x0, self.x1, self.xt = _span(xlo, xhi)
        self.y0, self.y1, self.yt = _span(ylo, yhi)
        draw.rectangle([LEFT, TOP, W - RIGHT, H - BOTTOM], outline=(0, 0, 0))
        for v in (self.xt if xticks else []):
            px = self.px(v, self.y0)[0]
            draw.line([px, H - BOTTOM, px, H - BOTTOM + 5], fill=(0, 0, 0))
            draw.text((px - 3 * len(_fmt(v)), H - BOTTOM + 8), _fmt(v), fill=(0, 0, 0))
        for v in self.yt:
            py = self.px(self.x0, v)[1]
            draw.line([LEFT - 5, py, LEFT, py], fill=(0, 0, 0))
            draw.line([LEFT, py, W - RIGHT, py], fill=(235, 235, 235))
            draw.text((LEFT - 8 - 6 * len(_fmt(v)), py - 5), _fmt(v), fill=(0, 0, 0))
        draw.text(((LEFT + W - RIGHT) // 2 - 3 * len(xlabel), H - BOTTOM + xlabel_at), xlabel, fill=(0, 0, 0))
        draw.text((8, TOP - 16), ylabel, fill=(0, 0, 0))

    def px(self, x, y):
        sx = (W - RIGHT - LEFT) / (self.x1 - self.x0)
        sy = (H - BOTTOM - TOP) / (self.y1 - self.y0)
        return LEFT + (x - self.x0) * sx, H - BOTTOM - (y - self.y0) * sy


def curves_png(path, title: str, curves: list[dict], xlabel="strain (mm/mm)", ylabel="stress (MPa)") -> None:
    """Curves in one pair of units (the report's: stress on strain); each dict has label, x, y and
    optionally window (i0, i1), drawn thick with its ends marked."""
    img = Image.new("RGB", (W, H), (255, 255, 255))
    d = ImageDraw.Draw(img)
    xs = [np.asarray(c["x"]) for c in curves] or [np.array([0.0, 1.0])]
    ys = [np.asarray(c["y"]) for c in curves] or [np.array([0.0, 1.0])]
    ax = _Axes(d, min(float(x.min()) for x in xs), max(float(x.max()) for x in xs),
               min(0.0, min(float(y.min()) for y in ys)), max(float(y.max()) for y in ys), xlabel, ylabel)
    for i, c in enumerate(curves):
        col = PALETTE[i % len(PALETTE)]
        x, y = np.asarray(c["x"]), np.asarray(c["y"])
        step = max(1, len(x) // 1500)
        pts = [ax.px(a, b) for a, b in zip(x[::step], y[::step])]
        if len(pts) > 1:
            d.line(pts, fill=col, width=1)
        win = c.get("window")
        if win:
            i0, i1 = win
            seg = [ax.px(a, b) for a, b in zip(x[i0:i1 + 1], y[i0:i1 + 1])]
            if len(seg) > 1:
                d.line(seg, fill=col, width=4)
            for px, py in (seg[0], seg[-1]):
                d.ellipse([px - 4, py - 4, px + 4, py + 4], outline=(0, 0, 0), width=2)
        ly = TOP + 14 * i
        d.line([W - RIGHT + 10, ly + 6, W - RIGHT + 30, ly + 6], fill=col, width=3)
        d.text((W - RIGHT + 36, ly), str(c["label"])[:24], fill=(0, 0, 0))
    d.text((W - RIGHT + 10, TOP + 14 * len(curves) + 8), "thick: fitted window", fill=(0, 0, 0))
    draw_title(d, title, (LEFT, 8))
    save_png(img, path)


def ratios_png(path, title: str, labels: list[str], measured: list, predicted: list | None = None) -> None:
    """Bars of the measured ratio per specimen (with the spread as whiskers when given as (r, sd)),
    and the predicted ratio beside each where there is one; a label's lines ('S1\nmu=0.4': the
    specimen and its swept value) go under its bar, one under the other."""
    img = Image.new("RGB", (W, H), (255, 255, 255))
    d = ImageDraw.Draw(img)
    vals = [m[0] if isinstance(m, tuple) else m for m in measured]
    hi = max([v for v in vals if v is not None] + [v for v in (predicted or []) if v is not None] + [1.0]) * 1.15
    ax = _Axes(d, 0, max(len(labels), 1), 0.0, hi, "specimen", "ratio to the series mean", xticks=False,
               xlabel_at=40)
    n = max(len(labels), 1)
    bw = (W - RIGHT - LEFT) / n
    have_pred = predicted is not None and any(p is not None for p in predicted)
    for i, lab in enumerate(labels):
        m = measured[i]
        v, sd = (m if isinstance(m, tuple) else (m, None))
        xl = LEFT + i * bw + bw * 0.15
        xr = LEFT + (i + 1) * bw - bw * (0.5 if have_pred else 0.15)
        if v is not None:
            top = ax.px(0, v)[1]
            d.rectangle([xl, top, xr, H - BOTTOM], fill=PALETTE[0])
            if sd:
                xc = (xl + xr) / 2
                d.line([xc, ax.px(0, v - sd)[1], xc, ax.px(0, v + sd)[1]], fill=(0, 0, 0), width=2)
        if have_pred and predicted[i] is not None:
            top = ax.px(0, predicted[i])[1]
            d.rectangle([xr + 2, top, LEFT + (i + 1) * bw - bw * 0.15, H - BOTTOM], fill=PALETTE[1])
        for k, text in enumerate(lab.split("\n")[:2]):
            d.text((LEFT + i * bw + bw / 2 - 3 * len(text), H - BOTTOM + 8 + 13 * k), text, fill=(0, 0, 0))
    py = ax.px(0, 1.0)[1]
    d.line([LEFT, py, W - RIGHT, py], fill=(0, 0, 0))
    d.rectangle([W - RIGHT + 10, TOP, W - RIGHT + 24, TOP + 10], fill=PALETTE[0])
    d.text((W - RIGHT + 30, TOP), "measured", fill=(0, 0, 0))
    if have_pred:
        d.rectangle([W - RIGHT + 10, TOP + 16, W - RIGHT + 24, TOP + 26], fill=PALETTE[1])
        d.text((W - RIGHT + 30, TOP + 16), "predicted", fill=(0, 0, 0))
    else:
        d.text((W - RIGHT + 10, TOP + 16), "no predictions yet", fill=(0, 0, 0))
    draw_title(d, title, (LEFT, 8))
    save_png(img, path)
