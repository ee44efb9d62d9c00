"""Speed of the G-code reader and the print-time estimator, and the estimate against PrusaSlicer's.

Slices a 40 mm cube (gyroid infill, 20%) with ``prusa-slicer`` (Marlin 2 flavour, machine limits in
the file), then prints JSON lines:

- ``read_moves``: lines per second and moves per second of ``slicer.gcodeparse.read_moves``, and
  ``read_move_batches`` the same for the reader the estimator uses (numpy, plain G0/G1 lines in bulk);
- ``estimate``: lines per second of ``slicer.estimate.estimate``, for Marlin's default junction
  deviation and for a classic-jerk firmware, with our estimate, PrusaSlicer's ("normal mode") and
  their ratio.

Times are the best of ``--repeat`` runs over the file's lines held in memory.

Run: ``python bench/bench_estimate.py [--repeat 3] [--size 40]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

from prusaslicer import prusa_estimate, slice_mesh  # noqa: E402

from slicer.estimate import MachineLimits, estimate  # noqa: E402
from slicer.gcodeparse import MoveBatch, read_move_batches, read_moves  # noqa: E402
from slicer.mesh import box_mesh  # noqa: E402


def best(repeat, func):
    times, result = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        result = func()
        times.append(time.perf_counter() - t)
    return min(times), result


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--size", type=float, default=40.0, help="cube edge, mm (default 40)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        gcode = slice_mesh(box_mesh((args.size,) * 3), Path(tmp), "cube", "--fill-pattern", "gyroid",
                           "--fill-density", "20%")
        slice_s = time.perf_counter() - t
        lines = gcode.read_text().splitlines(keepends=True)
        theirs = prusa_estimate(gcode)
    part = {"part": f"{args.size:g} mm cube, gyroid 20%", "lines": len(lines)}
    secs, moves = best(args.repeat, lambda: sum(1 for _ in read_moves(lines)))
    print(json.dumps({"bench": "read_moves", **part, "moves": moves, "seconds": round(secs, 4),
                      "lines_per_s": round(len(lines) / secs), "moves_per_s": round(moves / secs)}))
    secs, moves = best(args.repeat, lambda: sum(len(m.x) if type(m) is MoveBatch else 1
                                                 for m in read_move_batches(lines)))
    print(json.dumps({"bench": "read_move_batches", **part, "moves": moves, "seconds": round(secs, 4),
                      "lines_per_s": round(len(lines) / secs), "moves_per_s": round(moves / secs)}))
    for mode, limits in (("junction deviation", None), ("classic jerk", MachineLimits(junction_deviation=None))):
        secs, est = best(args.repeat, lambda limits=limits: estimate(lines, limits))
        print(json.dumps({"bench": "estimate", **part, "mode": mode, "seconds": round(secs, 4),
                          "lines_per_s": round(len(lines) / secs), "ours_s": round(est.total_s, 1),
                          "prusaslicer_s": theirs, "ratio": round(est.total_s / theirs, 4),
                          "prusaslicer_slice_s": round(slice_s, 2)}))


if __name__ == "__main__":
    main()
