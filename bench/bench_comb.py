"""Benchmark: combing on plates with many holes (docs/slicing.md, "planner").

A 100 x 100 mm plate, 0.8 mm thick (4 layers at the default 0.2 mm), with
n x n round holes (dodecagons 0.6 of the pitch across, pitch 100 / n mm), so
that most travels of the foam would cross a hole and comb around it.  Prints one
JSON line per plate:

* ``slice_wall_s``: the median wall time of ``foamslicer slice`` on it
  (default workers, the default cone foam), with the fastest and slowest run;
* ``route_us``: the median time of one ``planner.Combing.route`` over travels
  of 1 to 20 mm from the first layer's ring vertices, its section made into a
  ``Combing`` once (``build_ms``); ``combed``: how many of those go around a
  ring.  Its time grows with the rings a travel meets, not with the holes of
  the layer (when each travel overlaid the whole layer and scanned all its
  rings, the slice took 149 s with 2500 holes: docs/slicing.md, "planner").

Run: ``python bench/bench_comb.py [--holes 20,30,50] [--repeat 3]`` (the
argument: holes per side)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import shapely

from slicer import layers, mesh, planner, shells

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIZE, THICK, WIDTH, MAX_LEN = 100.0, 0.8, 0.45, 20.0


def plate(n: int) -> shapely.Polygon:
    """The plate's outline with its n x n holes."""
    pitch = SIZE / n
    holes = [shapely.Point(pitch * (i + 0.5), pitch * (j + 0.5)).buffer(pitch * 0.3, quad_segs=3).exterior
             for i in range(n) for j in range(n)]
    return shapely.Polygon(shapely.box(0, 0, SIZE, SIZE).exterior, holes)


def routes(m: mesh.Mesh, travels: int) -> dict:
    """Combing.route timed over random travels on the first layer's section."""
    sec = layers.cross_section(m, 0.1)
    t0 = time.perf_counter()
    combing = planner.Combing(shells.as_multipolygon(sec.buffer(-WIDTH / 4)), MAX_LEN)
    build = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    pts = shapely.get_coordinates(sec.buffer(-WIDTH / 2).boundary)
    a = pts[rng.integers(len(pts), size=travels)]
    ang = rng.uniform(0, 2 * np.pi, travels)
    b = np.clip(a + rng.uniform(1, MAX_LEN, (travels, 1)) * np.stack([np.cos(ang), np.sin(ang)], axis=1), 0.5,
                SIZE - 0.5)
    times, combed = [], 0
    for p, q in zip(a, b):
        t0 = time.perf_counter()
        r = combing.route(p, q)
        times.append(time.perf_counter() - t0)
        combed += r is not None and len(r) > 1
    return {"route_us": round(statistics.median(times) * 1e6, 1), "build_ms": round(build * 1e3, 1),
            "travels": travels, "combed": combed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--holes", default="20,30,50", help="holes per side of each plate (default 20,30,50)")
    ap.add_argument("--repeat", type=int, default=3, help="slices of each plate; the median is reported (3)")
    ap.add_argument("--travels", type=int, default=2000, help="routes timed on each plate (2000)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(v) for v in args.holes.split(",")):
            m = mesh.extrude_polygon(plate(n), THICK)
            stl, out = os.path.join(tmp, f"plate{n}.stl"), os.path.join(tmp, f"plate{n}.gcode")
            mesh.write_stl(stl, m)
            walls = []
            for _ in range(max(1, args.repeat)):
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-m", "slicer.cli", "slice", stl, "-o", out, "-q"], check=True,
                               cwd=ROOT)
                walls.append(time.perf_counter() - t0)
            print(json.dumps({"figure": "comb_plate", "holes": n * n, "size_mm": SIZE, "thick_mm": THICK,
                              "slice_wall_s": round(statistics.median(walls), 2),
                              "slice_wall_range_s": [round(min(walls), 2), round(max(walls), 2)],
                              **routes(m, args.travels)}), flush=True)


if __name__ == "__main__":
    main()
