"""Pictures of G-code layers: ``foamslicer preview part.gcode`` draws chosen layers side by side.

Any slicer's Marlin G-code (foamslicer, PrusaSlicer, Orca, Cura): the moves come from
:func:`slicer.gcodeparse.read_moves`, layers from its ``;LAYER`` markers (or, in a file without any,
a new layer wherever extrusion starts at a new height), extrusions are coloured by the kind of their
``;TYPE:`` feature (:func:`slicer.gcodeparse.feature_class`) and drawn as wide as ``;WIDTH:`` says
(0.45 mm where the file does not say, or says no positive number; at most a panel's width); a
number no printer takes (a position beyond 100 m, ``X1e30``: :data:`slicer.gcodeparse.MAX_MM`) is
refused with the file and line that hold it. foamslicer
writes its foam as Cura's ``FILL`` (which other viewers know): in a file whose header says
``; foamslicer: foam = ...``, FILL is drawn as foam, and so is the sparse infill of a file
``foamslicer postprocess`` changed. Travel moves are thin grey lines on request. Layers go by the
file's own numbers (a Cura raft's are below 0: ``;LAYER:-6``); an arc back to its start is a full
circle, as Marlin draws it. One panel per layer, in a grid, all at one scale over the layers' common
extent, each titled with its number and height and with a scale bar in mm, the file's name on top,
and a legend of the kinds drawn below. At most 64 panels, and at most 89 Mpx in all (Pillow's
decompression-bomb limit, past which viewers refuse the PNG): a bigger ``--panel`` times ``--layers``
is refused before anything is drawn.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import sys
from dataclasses import dataclass, field

from .errors import UserError
from .files import HEAD_BYTES, gcode_input
from .gcodeparse import (
    GcodeNumberError,
    Move,
    arc_geometry,
    feature_class,
    flatten_arc,
    layer_number,
    read_moves,
)
from .preview import draw_scale, draw_title, png_output, save_png, to_pixels

__all__ = [
    "COLORS",
    "TRAVEL_COLOR",
    "Sheet",
    "Survey",
    "add_preview_command",
    "parse_layers",
    "read_layers",
    "render",
    "survey",
]

# Okabe-Ito's colour-blind-safe colours, and Paul Tol's wine, indigo and sand for the three more
# kinds: under protanopia and deuteranopia (Machado 2009) any two stay at least 17.9 apart in CIELAB
# (foam/support, deuteranopia; foam/inner wall 51.6, infill/solid infill 24.8), where Tableau's had
# foam and support the same (0.5) and the infill kinds' blues 5.7 to 12 apart.
COLORS = {
    "outer wall": (213, 94, 0),         # vermillion
    "inner wall": (230, 159, 0),        # orange
    "infill": (0, 114, 178),            # blue
    "solid infill": (86, 180, 233),     # sky blue
    "bridge": (136, 34, 85),            # wine
    "top/bottom": (51, 34, 136),        # indigo
    "skirt/brim": (221, 204, 119),      # sand
    "support": (204, 121, 167),         # reddish purple
    "foam": (0, 158, 115),              # bluish green
    "other": (0, 0, 0),
}
TRAVEL_COLOR = (175, 175, 175)
DEFAULT_WIDTH = 0.45            # mm, where no ;WIDTH: says (or it says no positive number)
FAR = 1e12                      # mm: a coordinate beyond this is drawn at it (the reader refuses past 1e5 mm)
MAX_PANELS = 64
# Pillow's own MAX_IMAGE_PIXELS (1024 * 1024 * 1024 // 4 // 3): a bigger picture makes Pillow warn of
# a decompression bomb, and one twice as big it refuses to open, so the preview stays at most this.
MAX_PICTURE_PX = 89_478_485
_MOTION = frozenset(("G0", "G1", "G2", "G3"))
_GAP, _TITLE, _SCALE, _LEGEND_ROW = 12, 20, 18, 22


@dataclass
class LayerPaths:
    """What one layer draws: polylines in mm with their colour kind (``"travel"`` or a feature kind)
    and width, in file order."""
    index: int
    z: float
    paths: list[tuple[str, float, list[tuple[float, float]]]] = field(default_factory=list)


@contextlib.contextmanager
def _opened(path: str, source=None):
    """The G-code as a binary file at its start: ``source``, one that :func:`slicer.files.gcode_input`
    opened (``preview`` reads it twice: a pipe copied once), or else ``path`` opened so."""
    if source is not None:
        source.seek(0)
        yield source
        return
    with gcode_input(path) as raw:
        yield raw


@contextlib.contextmanager
def _text(raw):
    """Binary file ``raw`` read as text, and left open at the end."""
    fh = io.TextIOWrapper(raw, encoding="utf-8", errors="replace")
    try:
        yield fh
    finally:
        fh.detach()


class _Lines:
    """A file's lines on their way to read_moves, noting whether a ``;LAYER:n`` has gone by: a move in
    layer -1 is one before the first marker (the parser's start: a start G-code's purge line) unless
    one has, as Cura numbers a raft's layers below 0 (``;LAYER:-6`` .. ``;LAYER:-1``)."""

    def __init__(self, fh):
        self.fh, self.marker_seen = fh, False

    def __iter__(self):
        for line in self.fh:
            if not self.marker_seen:
                s = line.lstrip()
                self.marker_seen = s[:1] == ";" and layer_number(s[1:]) is not None
            yield line

    def in_marked_layer(self, m: Move) -> bool:
        """Whether ``m`` is in a layer the file marks (by ``;LAYER:n`` or ``;LAYER_CHANGE``)."""
        return m.layer != -1 or self.marker_seen


def _moves(lines: _Lines, path: str):
    """read_moves of an open file, a number no printer takes (``G1 X1e30``) refused with the file named."""
    try:
        yield from read_moves(lines)
    except GcodeNumberError as exc:
        raise exc.with_path(path) from None


def _layered(lines: _Lines, path: str, marked: bool):
    """``(layer, move)`` for motion moves: by the file's markers (its own numbers, a raft's below 0
    among them), or, when it has none, a new layer at each extrusion that starts at a new height."""
    moves = _moves(lines, path)
    if marked:
        for m in moves:
            if lines.in_marked_layer(m):
                yield m.layer, m
        return
    layer, z = -1, None
    for m in moves:
        if m.kind in _MOTION and m.e > m.e0 and m.z != z:
            layer, z = layer + 1, m.z
        if layer >= 0:
            yield layer, m


@dataclass(frozen=True)
class Survey:
    """What one pass tells of a file: whether it marks its layers, each layer's height by its number
    in the file, in order (that of its first extrusion, or for a layer without one the nozzle's
    height at its end: the Z it moved to), and the feature names that are foam
    (``postprocess.foam_features``: foamslicer's FILL, or a post-processed file's sparse infill)."""
    marked: bool
    heights: dict[int, float]
    foam: frozenset[str]


def survey(path: str, source=None) -> Survey:
    """Read ``path`` (or ``source``: :func:`_opened`) once for its layers; raises UserError if it has
    no moves."""
    from .postprocess import foam_features

    first: dict[int, float] = {}            # a marked layer's first extrusion's height
    last: dict[int, float] = {}             # where each marked layer leaves the nozzle
    by_z: list[float] = []
    any_move = False
    with _opened(path, source) as raw:
        foam = foam_features(raw.read(HEAD_BYTES).decode("utf-8", "replace"))
        raw.seek(0)
        with _text(raw) as fh:
            lines = _Lines(fh)
            for m in _moves(lines, path):
                any_move = True
                extrudes = m.kind in _MOTION and m.e > m.e0
                if lines.in_marked_layer(m):
                    last[m.layer] = m.z
                    if extrudes:
                        first.setdefault(m.layer, m.z)
                if extrudes and (not by_z or by_z[-1] != m.z):
                    by_z.append(m.z)
    if not any_move:
        raise UserError(f"{path}: no G-code moves in it; is it a G-code file?")
    if last:
        return Survey(True, {i: first.get(i, last[i]) for i in sorted(last)}, foam)
    return Survey(False, dict(enumerate(by_z)), foam)


def _runs(numbers: list[int]) -> str:
    """Sorted layer numbers in words: ``-6..-3, 0..19`` (a Cura raft's below 0, then the part's)."""
    runs: list[list[int]] = []
    for i in numbers:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(f"{a}" if a == b else f"{a}..{b}" for a, b in runs)


def parse_layers(text: str | None, numbers: list[int], path: str) -> list[int]:
    """Layer numbers from ``--layers``, as the file numbers them (so a Cura raft's, below 0, can be
    drawn: ``--layers=-6:-3``): ``10,50``, ranges ``10:20`` (inclusive: the file's layers in it), or
    None for the first, middle and last of ``numbers``, the file's layers in order."""
    if not numbers:
        raise UserError(f"{path}: no layers with extrusion to draw")
    if text is None:
        return sorted({numbers[0], numbers[len(numbers) // 2], numbers[-1]})
    have = set(numbers)
    out: list[int] = []
    for part in text.split(","):
        try:
            bounds = [int(v) for v in part.split(":")]
        except ValueError:
            raise UserError(f"--layers {text}: use layer indices and ranges, e.g. 10,50 or 10:20") from None
        if len(bounds) > 2 or (len(bounds) == 2 and bounds[1] < bounds[0]):
            raise UserError(f"--layers {text}: a range is FIRST:LAST with FIRST <= LAST, e.g. 10:20")
        for i in bounds:
            if i not in have:
                raise UserError(f"--layers {text}: layer {i} is out of range; {path} has {len(numbers)} layers "
                                f"({_runs(numbers)})")
        out.extend(i for i in numbers if bounds[0] <= i <= bounds[-1])
    out = list(dict.fromkeys(out))
    if len(out) > MAX_PANELS:
        raise UserError(f"--layers {text}: {len(out)} layers is too many for one picture (at most {MAX_PANELS})")
    return out


def _at(x: float, y: float) -> tuple[float, float]:
    """A point as drawn: each coordinate within +-FAR, however far (1e300) the file sends the nozzle."""
    return min(max(x, -FAR), FAR), min(max(y, -FAR), FAR)


def _points(m: Move) -> list[tuple[float, float]]:
    """The points a move draws to, after its start: an arc's chords, or its end alone (a line, or an
    arc whose centre or sweep is no finite number: R1e300)."""
    if m.is_arc:
        sweep = abs(arc_geometry(m)[2])
        if math.isfinite(sweep):
            pts = [(x, y) for x, y, _, _ in flatten_arc(m, math.ceil(sweep / math.radians(5)))]
            if all(math.isfinite(x) and math.isfinite(y) for x, y in pts):
                return [_at(x, y) for x, y in pts]
    return [_at(m.x, m.y)]


def read_layers(path: str, wanted: list[int], info: Survey, travel: bool, source=None) -> list[LayerPaths]:
    """The paths of the ``wanted`` layers of ``path`` (or ``source``: :func:`_opened`), consecutive moves
    of one style joined into polylines."""
    layers = {i: LayerPaths(i, info.heights[i]) for i in wanted}
    with _opened(path, source) as raw, _text(raw) as fh:
        for index, m in _layered(_Lines(fh), path, info.marked):
            lp = layers.get(index)
            # A line that goes nowhere in XY draws nothing; an arc back to its start is a full circle.
            if lp is None or m.kind not in _MOTION or (not m.is_arc and m.x == m.x0 and m.y == m.y0):
                continue
            if m.e > m.e0:
                style = "foam" if m.feature in info.foam else feature_class(m.feature)
                width = m.width if 0 < m.width < math.inf else DEFAULT_WIDTH        # (not NaN either)
            elif travel:
                style, width = "travel", 0.0
            else:
                continue
            start = _at(m.x0, m.y0)
            last = lp.paths[-1] if lp.paths else None
            if last and last[0] == style and last[1] == width and last[2][-1] == start:
                last[2].extend(_points(m))
            else:
                lp.paths.append((style, width, [start, *_points(m)]))
    return [layers[i] for i in wanted]


@dataclass(frozen=True)
class Sheet:
    """Where things landed in the picture: the mm box every panel shows, px per mm, and each panel's
    layer and top-left pixel (of its drawing, below its title)."""
    box: tuple[float, float, float, float]
    scale: float
    panels: tuple[tuple[int, int, int], ...]
    size: tuple[int, int]

    def pixel(self, panel: int, x: float, y: float) -> tuple[int, int]:
        _, left, top = self.panels[panel]
        (px, py), = to_pixels([(x, y)], self.box, self.scale, (left, top))
        return int(px), int(py)


def _extent(layers: list[LayerPaths]) -> tuple[float, float, float, float]:
    xs = [x for lp in layers for _, _, pts in lp.paths for x, _ in pts]
    ys = [y for lp in layers for _, _, pts in lp.paths for _, y in pts]
    if not xs:
        return 0.0, 0.0, 10.0, 10.0
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    pad = 0.03 * max(x1 - x0, y1 - y0, 1.0)
    return x0 - pad, y0 - pad, x1 + pad, y1 + pad


def render(out: str, layers: list[LayerPaths], panel_px: int = 500, name: str = "") -> Sheet:
    """Draw ``layers`` in a grid of panels and write the PNG to ``out``: ``name`` (the file's) on top,
    each panel titled with its layer and height and with a scale bar under it (every panel is
    stretched to ``panel_px``: a 5 mm part and a 200 mm plate would look the same), and a legend of
    the kinds drawn (a colour no line has would only ask the reader to look for it)."""
    from PIL import Image, ImageDraw

    box = _extent(layers)
    scale = panel_px / max(box[2] - box[0], box[3] - box[1])
    pw, ph = round((box[2] - box[0]) * scale), round((box[3] - box[1]) * scale)
    cols = math.ceil(math.sqrt(len(layers)))
    rows = math.ceil(len(layers) / cols)
    width = max(cols * (pw + _GAP) + _GAP, 360)
    drawn = {style for lp in layers for style, _, _ in lp.paths}
    legend = [(k, c) for k, c in COLORS.items() if k in drawn]
    if "travel" in drawn:
        legend.append(("travel", TRAVEL_COLOR))
    per_row = max(1, (width - _GAP) // 130)
    legend_rows = math.ceil(len(legend) / per_row)
    head = _GAP + _TITLE
    height = head + rows * (ph + _TITLE + _SCALE + _GAP) + _GAP + legend_rows * _LEGEND_ROW + _GAP
    if width * height > MAX_PICTURE_PX:
        raise UserError(f"--panel {panel_px} with {len(layers)} layers makes a {width}x{height} picture "
                        f"({width * height / 1e6:.0f} Mpx), more than the {MAX_PICTURE_PX / 1e6:.0f} Mpx "
                        f"an image viewer opens: give a smaller --panel or fewer --layers")
    img = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    if name:
        draw_title(draw, name, (_GAP - 5, _GAP // 2))
    panels = []
    for k, lp in enumerate(layers):
        left = _GAP + (k % cols) * (pw + _GAP)
        top = head + (k // cols) * (ph + _TITLE + _SCALE + _GAP) + _TITLE
        panels.append((lp.index, left, top))
        draw.rectangle([left - 1, top - 1, left + pw, top + ph], fill=(246, 246, 246), outline=(200, 200, 200))
        empty = "" if any(style != "travel" for style, _, _ in lp.paths) else "  (no extrusion)"
        draw_title(draw, f"layer {lp.index}  z={lp.z:g} mm{empty}", (left - 1, top - _TITLE))
        draw_scale(draw, scale, (left, top + ph + 4), pw)
        for style, w, pts in lp.paths:
            if style != "travel":
                draw.line(to_pixels(pts, box, scale, (left, top)), fill=COLORS[style],
                          width=max(1, round(min(w * scale, panel_px))), joint="curve")
        for style, _, pts in lp.paths:                   # travel on top, thin
            if style == "travel":
                draw.line(to_pixels(pts, box, scale, (left, top)), fill=TRAVEL_COLOR, width=1)
    y0 = height - _GAP - legend_rows * _LEGEND_ROW
    for k, (label, color) in enumerate(legend):
        x, y = _GAP + (k % per_row) * 130, y0 + (k // per_row) * _LEGEND_ROW
        draw.rectangle([x, y + 3, x + 14, y + 15], fill=color)
        draw.text((x + 20, y + 4), label, fill=(0, 0, 0))
    save_png(img, out)
    return Sheet(box, scale, tuple(panels), (width, height))


def cmd_preview(args) -> int:
    png_output(args.out, "preview.png")
    if args.panel < 50 or args.panel > 4000:
        raise UserError(f"--panel {args.panel}: give a panel size from 50 to 4000 pixels")
    with gcode_input(args.gcode) as source:          # one open: a pipe is read once
        info = survey(args.gcode, source)
        wanted = parse_layers(args.layers, list(info.heights), args.gcode)
        layers = read_layers(args.gcode, wanted, info, args.travel, source)
    render(args.out, layers, args.panel, os.path.basename(args.gcode))
    if not args.quiet:
        print(f"wrote {args.out}: layers {', '.join(map(str, wanted))} of {len(info.heights)}", file=sys.stderr)
    return 0


def add_preview_command(sub) -> None:
    """``foamslicer preview FILE.gcode [--layers ...] [--travel] [--out ...]`` on the CLI's subparsers."""
    sp = sub.add_parser("preview", help="a PNG of chosen layers of a G-code file, coloured by feature",
                        description="Draw layers of a G-code file (any slicer's) side by side, extrusions "
                                    "coloured by feature type.")
    sp.add_argument("gcode", help="the G-code file")
    sp.add_argument("--layers", help="layers as the file numbers them, and ranges, e.g. 10,50 or 10:20; a Cura "
                                     "raft's are below 0: --layers=-6:-3 (default: the first, middle and last "
                                     "layer)")
    sp.add_argument("--travel", action="store_true", help="draw travel moves as thin grey lines")
    sp.add_argument("--panel", type=int, default=500, help="size of a layer's panel, pixels (default 500)")
    sp.add_argument("--out", "-o", default="preview.png", help="output PNG (default preview.png)")
    sp.add_argument("--quiet", "-q", action="store_true", help="no summary line")
    sp.set_defaults(func=cmd_preview)
