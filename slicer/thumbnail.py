"""A picture of the part for the G-code's header, as PrusaSlicer embeds one (``; thumbnail begin WxH
N`` / base64 PNG lines / ``; thumbnail end``), which OctoPrint's thumbnail plugins, PrusaLink and
printers with a screen show in their file lists.

The part is drawn from its own layers, as printed: every few layers' cross-section, projected
isometrically (seen from the front left, above), filled from the bottom layer up, each a little
lighter than the one below, with a layer line every few pixels: the top face shows whole, the sides
as stacked layers, curved tops shaded by height; holes stay open. The same layers give the same
bytes.
"""

from __future__ import annotations

import base64
import io
import math

import numpy as np
import shapely

__all__ = ["Outlines", "gcode_lines", "load_drawing", "render"]

FACE = (236, 128, 36)          # the part: orange, as slicers show parts
EDGE = (160, 78, 12)           # the layer lines on its sides
LINE = 78                      # base64 characters a comment line, as PrusaSlicer writes them
MAX_LAYERS = 160               # sections kept for the picture, at most
EDGE_PX = 3.0                  # pixels between the layer lines drawn on the sides


class Outlines:
    """The cross-sections of every ``step``-th layer (and the last), simplified to a tenth of a mm,
    kept as the layers go by, for :func:`render`."""

    def __init__(self, layers: int):
        self.step = max(1, math.ceil(layers / MAX_LAYERS))
        self.last = layers - 1
        self.kept: list[tuple[float, list[np.ndarray], list[np.ndarray]]] = []

    def add(self, index: int, z: float, section) -> None:
        if section.is_empty or (index % self.step and index != self.last):
            return
        simple = shapely.simplify(section, 0.1)
        outer, holes = [], []
        for poly in shapely.get_parts(simple):
            if poly.geom_type != "Polygon" or poly.is_empty:
                continue
            outer.append(np.asarray(poly.exterior.coords))
            holes += [np.asarray(r.coords) for r in poly.interiors]
        if outer:
            self.kept.append((z, outer, holes))


def _project(pts: np.ndarray, z: float) -> np.ndarray:
    """(right, up) on screen of points at height z, seen along (1, 1, -1) (an isometric view)."""
    x, y = pts[:, 0], pts[:, 1]
    return np.stack([(x - y) / math.sqrt(2.0), (x + y + 2.0 * z) / math.sqrt(6.0)], axis=1)


def load_drawing() -> None:
    """Import Pillow now (10-16 ms), where a command has the time, rather than at :func:`render`."""
    from PIL import Image, ImageDraw  # noqa: F401


def render(outlines: Outlines, size: tuple[int, int]) -> bytes:
    """PNG bytes of the part, ``size`` (width, height) pixels, on a transparent background."""
    from PIL import Image, ImageDraw

    w, h = size
    img = Image.new("RGBA", (w, h), (0, 0, 0, 0))
    if not outlines.kept:
        return _png(img)
    allpts = np.concatenate([_project(p, z) for z, outer, _ in outlines.kept for p in outer])
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    span = np.maximum(hi - lo, 1e-6)
    margin = 0.06 * min(w, h)
    scale = min((w - 2 * margin) / span[0], (h - 2 * margin) / span[1])
    offset = np.array([w, h]) / 2.0 - (lo + hi) / 2.0 * np.array([scale, -scale])

    def px(p: np.ndarray, z: float) -> list[tuple[float, float]]:
        q = _project(p, z) * np.array([scale, -scale]) + offset
        return [tuple(v) for v in q.tolist()]

    draw = ImageDraw.Draw(img)
    zs = [z for z, _, _ in outlines.kept]
    z_top = max(zs[-1], 1e-6)
    pitch = (zs[-1] - zs[0]) / max(1, len(zs) - 1) * 2.0 / math.sqrt(6.0) * scale   # px between kept layers
    lines = max(1, math.ceil(EDGE_PX / pitch)) if pitch > 0 else 1
    for k, (z, outer, holes) in enumerate(outlines.kept):
        shade = 0.72 + 0.28 * z / z_top                  # lower layers darker: depth on curved tops
        face = tuple(int(round(c * shade)) for c in FACE) + (255,)
        edge = EDGE + (255,) if k % lines == 0 and k < len(zs) - 1 else None
        for ring in outer:
            draw.polygon(px(ring, z), fill=face, outline=edge)
        for ring in holes:
            draw.polygon(px(ring, z), fill=(0, 0, 0, 0), outline=edge)
    return _png(img)


def _png(img) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def gcode_lines(png: bytes, size: tuple[int, int]) -> list[str]:
    """The thumbnail block of G-code comment lines for PNG bytes of ``size`` pixels."""
    text = base64.b64encode(png).decode("ascii")
    out = [f"; thumbnail begin {size[0]}x{size[1]} {len(text)}"]
    out += [f"; {text[i:i + LINE]}" for i in range(0, len(text), LINE)]
    return out + ["; thumbnail end", ";"]
