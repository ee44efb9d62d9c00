"""Pictures of foam layers: cells colored by site, deposition paths drawn on top (PNG), and the drawing
helpers the G-code preview (``gcodeview.py``) shares: mm to pixels, panel titles, atomic PNG output."""

from __future__ import annotations

import numpy as np

from .files import atomic_output
from .sites import hash_u32


def cell_colors(keys: np.ndarray) -> np.ndarray:
    """A pastel RGB color (uint8) per site key, stable across layers and runs."""
    k = np.asarray(keys, dtype=np.int64)
    h = hash_u32(k & 0xFFFFFFFF, k >> 32)
    rgb = np.stack([(h >> np.uint32(s)) & np.uint32(0xFF) for s in (0, 8, 16)], axis=-1).astype(np.float64)
    return (150 + rgb * (100 / 255)).astype(np.uint8)


def ramp(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGB (uint8) from blue (lo) through green to red (hi), for coloring paths by a parameter."""
    t = np.clip((np.asarray(values, dtype=np.float64) - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    r = np.clip(2.0 * t - 0.5, 0, 1)
    g = 1.0 - np.abs(2.0 * t - 1.0)
    b = np.clip(1.5 - 2.0 * t, 0, 1)
    return (np.stack([r, g, b], axis=-1) * 220).astype(np.uint8)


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
