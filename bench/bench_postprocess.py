"""Time of ``foamslicer postprocess`` on the 40 mm cube's PrusaSlicer G-code, next to PrusaSlicer's
own slicing time of that cube in the same run.

Slices a 40 mm cube (20% rectilinear infill, Marlin 2 flavour, as tests/prusaslicer.py) with
``prusa-slicer``, then runs ``foamslicer postprocess`` on it (in this process, as
``foamslicer postprocess FILE -o OUT``; the foam: cone, label 0.1 mm) and prints one JSON line:
PrusaSlicer's slicing time, the post-processing time (best of ``--repeat``), their ratio, the file's
lines, layers and blocks replaced, foam paths, filament and estimated time before and after.

Run: ``python bench/bench_postprocess.py [--repeat 1] [--size 40]``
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

from prusaslicer import slice_mesh

from slicer import postprocess as pp
from slicer.cli import build_parser, foam_from_args
from slicer.mesh import box_mesh


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--size", type=float, default=40.0, help="cube edge, mm (default 40)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        gcode = slice_mesh(box_mesh((args.size,) * 3), Path(tmp), "cube", "--fill-density", "20%")
        slice_s = time.perf_counter() - t
        out = Path(tmp) / "cube-foam.gcode"
        opts = build_parser().parse_args(["postprocess", str(gcode), "-o", str(out), "--foam", "cone",
                                          "--label", "0.1", "-q"])
        times, rep = [], None
        for _ in range(args.repeat):
            t = time.perf_counter()
            lines = pp._split_lines(gcode.read_bytes(), str(gcode))
            dialect = pp.detect(lines, str(gcode))
            foam = foam_from_args(opts)
            new, rep = pp.postprocess(lines, foam, pp.Settings(pp.read_config(lines, dialect), dialect=dialect),
                                      dialect)
            out.write_text("\n".join(new), encoding="utf-8")
            times.append(time.perf_counter() - t)
    best = min(times)
    print(json.dumps({"bench": "postprocess", "part": f"{args.size:g} mm cube, rectilinear 20%",
                      "prusaslicer_slice_s": round(slice_s, 3), "postprocess_s": round(best, 3),
                      "ratio": round(best / slice_s, 2), "lines": len(lines), "layers": rep.layers,
                      "layers_replaced": rep.layers_replaced, "blocks_replaced": rep.blocks_replaced,
                      "foam_paths": rep.foam_paths, "filament_m": [round(rep.filament_before / 1000, 3),
                                                                  round(rep.filament_after / 1000, 3)],
                      "estimate_s": [round(rep.time_before), round(rep.time_after)]}))


if __name__ == "__main__":
    main()
