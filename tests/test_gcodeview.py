"""``foamslicer preview FILE.gcode``: real G-code (PrusaSlicer's and hand-made), real PNGs, pixels
checked where known moves lie, mistakes refused with one line and exit code 2."""

import math

import numpy as np
import pytest
from PIL import Image
from prusaslicer import slice_mesh

from slicer.cli import main
from slicer.gcodeparse import Move, read_moves
from slicer.gcodeview import COLORS, TRAVEL_COLOR, parse_layers, read_layers, render, survey
from slicer.mesh import box_mesh

BACKGROUND = (246, 246, 246)

HAND = """\
; a hand-made file: two layers
G21
G90
M83
G28
;LAYER:0
G1 Z0.3 F600
;TYPE:WALL-OUTER
;WIDTH:0.5
G1 X0 Y0 F3000
G1 X40 Y0 E2
G1 X40 Y40 E2
G1 X0 Y40 E2
G1 X0 Y0 E2
;TYPE:FOAM
G1 X5 Y5
G1 X35 Y35 E2
G1 X35 Y5
G1 X5 Y35 E2
;LAYER:1
G1 Z0.6
;TYPE:FILL
G1 X5 Y20
G1 X35 Y20 E1.5
;TYPE:WALL-INNER
G1 X30 Y10
G2 X10 Y10 I-10 J0 E2
"""


def pixel(img, sheet, panel, x, y):
    px, py = sheet.pixel(panel, x, y)
    return tuple(int(v) for v in img[py, px])


def along(x0, y0, x1, y1, ts=(0.3, 0.4, 0.5, 0.6, 0.7)):
    return [(x0 + (x1 - x0) * t, y0 + (y1 - y0) * t) for t in ts]


def draw(path, out, layers=None, travel=False):
    marked, heights = survey(str(path))
    wanted = parse_layers(layers, len(heights), str(path))
    sheet = render(str(out), read_layers(str(path), wanted, marked, heights, travel))
    return sheet, np.asarray(Image.open(out).convert("RGB"))


def test_hand_made_file_colours_and_places_features(tmp_path):
    g = tmp_path / "hand.gcode"
    g.write_text(HAND)
    out = tmp_path / "hand.png"
    assert main(["preview", str(g), "--out", str(out), "-q"]) == 0
    img = np.asarray(Image.open(out).convert("RGB"))
    sheet, again = draw(g, tmp_path / "again.png")
    assert (img == again).all()                          # the CLI draws what render() draws
    assert img.shape[:2] == (sheet.size[1], sheet.size[0])
    # Two layers, both drawn by default (first, middle = last), side by side.
    assert [p[0] for p in sheet.panels] == [0, 1]
    assert sheet.panels[1][1] > sheet.panels[0][1] and sheet.panels[1][2] == sheet.panels[0][2]
    foam, wall = COLORS["foam"], COLORS["outer wall"]
    for x, y in along(5, 5, 35, 35) + along(35, 5, 5, 35, ts=(0.3, 0.7)):
        assert pixel(img, sheet, 0, x, y) == foam
    for x, y in along(0, 0, 40, 0) + along(40, 0, 40, 40):
        assert pixel(img, sheet, 0, x, y) == wall
    assert pixel(img, sheet, 0, 30, 20) == BACKGROUND      # nothing there
    assert pixel(img, sheet, 0, 35, 20) == BACKGROUND      # travel, not drawn unless asked
    for x, y in along(5, 20, 35, 20):
        assert pixel(img, sheet, 1, x, y) == COLORS["infill"]
    # The arc: centre (20, 10), radius 10, clockwise from (30, 10) through the bottom to (10, 10).
    for deg in (-45, -90, -135):
        a = math.radians(deg)
        assert pixel(img, sheet, 1, 20 + 10 * math.cos(a), 10 + 10 * math.sin(a)) == COLORS["inner wall"]
    assert pixel(img, sheet, 1, 20, 15) == BACKGROUND
    # Line widths follow ;WIDTH: (0.5 mm) at this scale.
    x, y = sheet.pixel(0, 20, 0)
    column = img[y - 20:y + 20, x]
    assert abs(int((column == wall).all(axis=1).sum()) - round(0.5 * sheet.scale)) <= 1


def test_travel_moves_on_request(tmp_path):
    g = tmp_path / "hand.gcode"
    g.write_text(HAND)
    sheet, img = draw(g, tmp_path / "t.png", layers="0", travel=True)
    assert len(sheet.panels) == 1
    assert pixel(img, sheet, 0, 35, 20) == TRAVEL_COLOR     # the travel from (35, 35) down to (35, 5)


def test_file_without_layer_markers_is_layered_by_height(tmp_path):
    text = "\n".join(line for line in HAND.splitlines() if not line.startswith(";LAYER"))
    g = tmp_path / "plain.gcode"
    g.write_text(text)
    marked, heights = survey(str(g))
    assert not marked and heights == [0.3, 0.6]


def test_prusaslicer_file_infill_where_its_moves_are(tmp_path):
    gcode = slice_mesh(box_mesh((30, 30, 6)), tmp_path, "plate", "--fill-pattern", "rectilinear",
                       "--fill-density", "15%", "--layer-height", "0.3")
    marked, heights = survey(str(gcode))
    assert marked and len(heights) == 20
    out = tmp_path / "plate.png"
    assert main(["preview", str(gcode), "--layers", "3,8:10", "--travel", "--out", str(out), "-q"]) == 0
    sheet, img = draw(gcode, tmp_path / "again.png", layers="3,8:10", travel=True)
    got = np.asarray(Image.open(out).convert("RGB"))
    assert (got == img).all()
    assert [p[0] for p in sheet.panels] == [3, 8, 9, 10]                    # a 2 x 2 grid
    assert len({p[1] for p in sheet.panels}) == 2 and len({p[2] for p in sheet.panels}) == 2
    # The longest infill line of layer 9 is infill blue along its middle.
    with open(gcode) as fh:
        infill = [m for m in read_moves(fh) if isinstance(m, Move) and m.layer == 9
                  and m.feature == "Internal infill" and m.e > m.e0]
    m = max(infill, key=lambda m: m.length)
    assert m.length > 10
    hits = [pixel(img, sheet, 2, x, y) == COLORS["infill"] for x, y in along(m.x0, m.y0, m.x, m.y)]
    assert sum(hits) >= 4
    # Every panel shows walls and infill.
    for k in range(4):
        _, left, top = sheet.panels[k]
        w, h = round((sheet.box[2] - sheet.box[0]) * sheet.scale), round((sheet.box[3] - sheet.box[1]) * sheet.scale)
        colours = {tuple(c) for c in img[top:top + h, left:left + w].reshape(-1, 3)[::7].tolist()}
        assert COLORS["outer wall"] in colours and COLORS["inner wall"] in colours
    assert main(["preview", str(gcode), "--out", str(tmp_path / "default.png"), "-q"]) == 0
    assert Image.open(tmp_path / "default.png").size == Image.open(out).size      # 3 default panels: 2 x 2


@pytest.mark.parametrize("make, argv, words", [
    (None, [], "not found"),
    (lambda p: p.write_bytes(bytes(range(256)) * 40), [], "binary"),
    (lambda p: p.write_text("hello, this is not G-code\n"), [], "no G-code moves"),
    (lambda p: p.write_text(HAND), ["--layers", "7"], "has 2 layers (0..1)"),
    (lambda p: p.write_text(HAND), ["--layers", "1:0"], "FIRST <= LAST"),
    (lambda p: p.write_text(HAND), ["--layers", "a,b"], "indices and ranges"),
    (lambda p: p.write_text(HAND), ["--panel", "10"], "--panel 10"),
])
def test_mistakes_exit_2_with_one_line(tmp_path, capsys, make, argv, words):
    g = tmp_path / "in.gcode"
    if make:
        make(g)
    out = tmp_path / "out.png"
    assert main(["preview", str(g), *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err
    assert not out.exists()
