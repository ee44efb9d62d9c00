"""Time of ``foamslicer postprocess`` on the 40 mm cube's PrusaSlicer G-code, next to PrusaSlicer's
own slicing time of that cube in the same run.

Slices a 40 mm cube (20% rectilinear infill, Marlin 2 flavour, as tests/prusaslicer.py) with
``prusa-slicer``, then runs ``foamslicer postprocess FILE -o OUT`` on it (in this process, through ``slicer.cli.main``;
the foam: cone, label 0.1 mm), with ``--threads 1`` and with a worker per core, and prints one JSON
line for each: PrusaSlicer's slicing time and the
post-processing time (each the best of ``--repeat``), their ratio, the lines in and out, and the
command's summary (layers and blocks replaced, foam paths, filament and estimated time before and
after).

Run: ``python bench/bench_postprocess.py [--repeat 1] [--size 40]``
"""

from __future__ import annotations

import argparse
import contextlib
import io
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

from slicer import cli
from slicer.layerpool import default_threads
from slicer.mesh import box_mesh


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--size", type=float, default=40.0, help="cube edge, mm (default 40)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        slice_times = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            gcode = slice_mesh(box_mesh((args.size,) * 3), Path(tmp), "cube", "--fill-density", "20%")
            slice_times.append(time.perf_counter() - t)
        slice_s = min(slice_times)
        lines = sum(1 for _ in gcode.open())
        outputs = {}
        for threads in sorted({1, default_threads()}):
            out = Path(tmp) / f"cube-foam-{threads}.gcode"
            times, summary = [], ""
            for _ in range(args.repeat):
                err = io.StringIO()
                t = time.perf_counter()
                with contextlib.redirect_stderr(err):
                    rc = cli.main(["postprocess", str(gcode), "-o", str(out), "--foam", "cone", "--label", "0.1",
                                   "--threads", str(threads), "-q"])
                times.append(time.perf_counter() - t)
                if rc != 0:
                    raise SystemExit(f"postprocess failed: {err.getvalue()}")
                summary = err.getvalue().strip()
            outputs[threads] = out.read_bytes()
            best = min(times)
            print(json.dumps({"bench": "postprocess", "part": f"{args.size:g} mm cube, rectilinear 20%",
                              "threads": threads, "prusaslicer_slice_s": round(slice_s, 3),
                              "postprocess_s": round(best, 3), "ratio": round(best / slice_s, 1),
                              "lines_in": lines, "lines_out": outputs[threads].count(b"\n") + 1,
                              "same_output_as_1_thread": outputs[threads] == outputs[1], "summary": summary}))


if __name__ == "__main__":
    main()
