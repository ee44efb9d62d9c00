"""slicer.gcode.Writer: a chain of paths written in one go matches path-by-path writing."""

from __future__ import annotations

import dataclasses
import io
import itertools
import re

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from slicer import profiles
from slicer.gcode import Writer

PRINTER = profiles.load_printer("prusa-mk3s")
PLA = profiles.load_material("pla")

coord = st.floats(0, 50, allow_nan=False).map(lambda v: round(v, 4))
point = st.tuples(coord, coord)


def _path(steps):
    """Points from (point, again) steps: ``again`` puts the point 1e-4 mm from the one before instead
    (closer than the 5e-4 mm that the writer skips)."""
    out = []
    for p, again in steps:
        out.append((out[-1][0] + 1e-4, out[-1][1]) if again and out else p)
    return out


# Paths of 1 to 6 points, some of them too close to the point before.
path = st.lists(st.tuples(point, st.booleans()), min_size=1, max_size=6).map(_path)


def _writer(relative: bool, start, retracted: bool) -> tuple[Writer, io.StringIO]:
    buf = io.StringIO()
    wr = Writer(buf, dataclasses.replace(PRINTER, relative_e=relative), PLA)
    if start is not None:
        wr.travel(*start, retract=False)
    wr.e = 3.25
    if retracted:                   # and lifted: the MK3S profile hops on retraction
        wr.retract()
    buf.seek(0)
    buf.truncate()
    return wr, buf


def _numbers(text: str) -> list[tuple[str, dict]]:
    return [(ln.split()[0], {w[0]: float(w[1:]) for w in ln.split()[1:]}) for ln in text.splitlines()]


@settings(max_examples=150, deadline=None)
@given(st.lists(path, min_size=1, max_size=8), st.booleans(), st.one_of(st.none(), point),
       st.booleans(), st.booleans())
def test_extrude_chain_writes_what_travel_and_extrude_write(paths, relative, start, close, retracted):
    """Same lines (G0 travels, G1 extrusions, feedrates; from a retracted and lifted nozzle too) as
    travel + extrude per path; E equal to the printed digits, but for absolute E summed over the chain
    (one cumsum) instead of per path."""
    paths = [np.array(p, float) for p in paths]
    if close:                 # each path starts where the one before ended: no travel between them
        for a, b in itertools.pairwise(paths):
            b[0] = a[-1]
    one, fa = _writer(relative, start, retracted)
    for p in paths:
        one.travel(float(p[0][0]), float(p[0][1]), retract=False)
        one.extrude(p, 0.0333, 40.0)
    chain, fb = _writer(relative, start, retracted)
    length = chain.extrude_chain(paths, 0.0333, 40.0)
    a, b = _numbers(fa.getvalue()), _numbers(fb.getvalue())
    assert [(c, sorted(w)) for c, w in a] == [(c, sorted(w)) for c, w in b]
    for (_, wa), (_, wb) in zip(a, b):
        for k in wa:
            assert abs(wa[k] - wb[k]) <= (2e-5 if k == "E" else 0.0), (k, wa, wb)
    assert re.sub(r" E[-\d.]+", "", fa.getvalue()) == re.sub(r" E[-\d.]+", "", fb.getvalue())
    assert (chain.x, chain.y) == (one.x, one.y) and chain.f == one.f
    assert abs(chain.e - one.e) < 1e-9 and abs(chain.filament - one.filament) < 1e-9
    assert abs(length - one.layer_length) < 1e-9
