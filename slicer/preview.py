"""Pictures of foam layers: cells colored by site, deposition paths drawn on top (PNG), and the drawing
helpers the G-code preview (``gcodeview.py``) and ``estimate --plot`` share: mm to pixels, panel titles,
scale bars, a picture's output name, atomic PNG output."""

from __future__ import annotations

import math
import os

import numpy as np

from .errors import UserError
from .files import atomic_output, output_named
from .sites import hash_u32


def cell_colors(keys: np.ndarray) -> np.ndarray:
    """A pastel RGB color (uint8) per site key, stable across layers and runs."""
    k = np.asarray(keys, dtype=np.int64)
    h = hash_u32(k & 0xFFFFFFFF, k >> 32)
    rgb = np.stack([(h >> np.uint32(s)) & np.uint32(0xFF) for s in (0, 8, 16)], axis=-1).astype(np.float64)
    return (150 + rgb * (100 / 255)).astype(np.uint8)


# viridis (matplotlib's) at 0, 1/4, 1/2, 3/4 and 1: dark purple to yellow, its lightness rising all
# the way, so that it reads the same to the colour-blind (no red/green ends) and in grey.
_VIRIDIS = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=np.float64)


def ramp(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGB (uint8) from dark purple (lo) through teal to yellow (hi), for coloring paths by a parameter."""
    t = np.clip((np.asarray(values, dtype=np.float64) - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    at = np.linspace(0.0, 1.0, len(_VIRIDIS))
    return np.stack([np.interp(t, at, _VIRIDIS[:, k]) for k in range(3)], axis=-1).round().astype(np.uint8)


def nice_step(raw: float) -> float:
    """1, 2 or 5 times a power of ten, at least raw (an axis's step, a scale bar's length)."""
    if raw <= 0:
        return 1.0
    p = 10.0 ** math.floor(math.log10(raw))
    return next(m * p for m in (1, 2, 5, 10) if m * p >= raw)


def to_pixels(coords, box, scale: float, origin: tuple[float, float] = (0.0, 0.0)) -> list[tuple[float, float]]:
    """Pixel positions of (x, y) mm points in a picture of ``box`` (x0, y0, x1, y1) at ``scale`` px/mm
    whose top-left corner is at ``origin``; y grows upwards in mm, downwards in pixels."""
    x0, _, _, y1 = box
    ox, oy = origin
    return [(ox + (x - x0) * scale, oy + (y1 - y) * scale) for x, y in coords]


def draw_title(draw, text: str, origin: tuple[int, int] = (0, 0)) -> None:
    """``text`` in black on a white box at ``origin`` (the default bitmap font, 8 px a character)."""
    x, y = origin
    draw.rectangle([x, y, x + 8 * len(text) + 8, y + 16], fill=(255, 255, 255))
    draw.text((x + 4, y + 2), text, fill=(0, 0, 0))


def draw_scale(draw, scale: float, origin: tuple[int, int], span_px: int) -> None:
    """A scale bar at ``origin`` (its left end, at the top of its 14 px): a round number of mm at
    ``scale`` px/mm, from a sixth to under half of ``span_px``, so a panel tells its size."""
    mm = nice_step(span_px / scale / 6)
    x, y = origin
    x1 = x + mm * scale
    draw.line([(x, y + 6), (x1, y + 6)], fill=(0, 0, 0), width=2)
    for end in (x, x1):
        draw.line([(end, y + 2), (end, y + 10)], fill=(0, 0, 0))
    draw.text((x1 + 6, y + 1), f"{mm:g} mm", fill=(0, 0, 0))


def png_output(path: str, default: str, option: str = "--out") -> None:
    """Refuse, before any work, a picture's name that is no .png (:func:`slicer.files.output_named`),
    and a folder's (``--out pics/``) with a file name in it to use (``pics/preview.png``), not
    ``pics/.png``."""
    if path and not os.path.basename(path):
        raise UserError(f"{option} {path}: a folder; name the picture in it, e.g. {os.path.join(path, default)}")
    output_named(path, (".png",), "the picture is written as PNG", option=option)


def save_png(img, path) -> None:
    """Write a Pillow image as PNG, atomically."""
    with atomic_output(path, "wb") as fh:
        img.save(fh, format="PNG")


def render_layer(path, keys_grid: np.ndarray | None, box, paths, region=None, max_px: int = 1200,
                 title: str | None = None, segment_colors: list[np.ndarray] | None = None) -> None:
    """Write a PNG of one layer: ``keys_grid`` (rows from y min) colored, ``paths`` in black.

    ``segment_colors``: per path, an (N - 1, 3) uint8 array coloring its segments instead.
    """
    from PIL import Image, ImageDraw

    x0, y0, x1, y1 = box
    span = max(x1 - x0, y1 - y0)
    scale = max_px / span                      # px per mm
    w, h = max(1, int(round((x1 - x0) * scale))), max(1, int(round((y1 - y0) * scale)))
    if keys_grid is not None:
        rows, cols = keys_grid.shape
        ri = np.clip(((np.arange(h)[::-1] + 0.5) / h * rows).astype(int), 0, rows - 1)
        ci = np.clip(((np.arange(w) + 0.5) / w * cols).astype(int), 0, cols - 1)
        img = Image.fromarray(cell_colors(keys_grid[np.ix_(ri, ci)]), "RGB")
    else:
        img = Image.new("RGB", (w, h), (245, 245, 245))
    draw = ImageDraw.Draw(img)

    def px(c):
        return to_pixels(c, box, scale)

    if region is not None:
        for poly in getattr(region, "geoms", [region]):
            for ring in [poly.exterior, *poly.interiors]:
                draw.line(px(np.asarray(ring.coords)), fill=(200, 30, 30), width=2)
    width = max(1, int(round(scale * 0.15)))
    for i, p in enumerate(paths):
        if segment_colors is None:
            draw.line(px(p), fill=(20, 20, 20), width=width)
            continue
        q = px(p)
        for a, b, c in zip(q[:-1], q[1:], segment_colors[i]):
            draw.line([a, b], fill=tuple(int(v) for v in c), width=width)
    if title:
        draw_title(draw, title)
    save_png(img, path)
