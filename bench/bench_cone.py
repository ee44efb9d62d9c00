"""Benchmark: cone-Voronoi labeling and path extraction of one 1000 x 1000 slice (seed 002 §4.4).

The configuration timed in the paper: theta = 45 deg, k = 8, mu = 0.6,
sigma = 1 (20 ms labeling on a GTX 1080, 1600 ms extraction).  Prints one
JSON line per figure; goals on 2 CPU cores: labeling <= 50 ms, extraction
<= 30 ms.  Run: python bench/bench_cone.py [--repeat N] [--device SPEC]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import shapely

from slicer import boundaries, runtime
from slicer.conefoam import ConeFoam, ConeSettings, clip_polylines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--device", default=None)
    ap.add_argument("--cell", type=float, default=2.0, help="site cell, mm (default 2: 25 cells across)")
    args = ap.parse_args()
    if args.device:
        runtime.select_device(args.device)
    foam = ConeFoam(ConeSettings(k=8, theta=45.0, mu=0.6, sigma=1.0, cell=args.cell, label=0.05))
    box = (0.0, 0.0, 50.0, 50.0)                         # 1000 x 1000 labels of 0.05 mm
    gi0, gj0, nx, ny = foam.grid_window(*box)
    z = 10.0
    foam.check((*box[:2], z, *box[2:], z))
    t0 = time.perf_counter()
    sl = foam.slice_sites(z, *box)
    t_sites = time.perf_counter() - t0
    foam.labels(z, gi0, gj0, nx, ny, sl=sl)              # warm-up: kernel build / cache
    lab_t, ext_t, clip_t = [], [], []
    region = shapely.box(*box)
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        lab, _ = foam.labels(z, gi0, gj0, nx, ny, sl=sl)
        t1 = time.perf_counter()
        pts, ids = boundaries.extract(lab, foam.facet_pieces(z, gi0, gj0, sl))
        pts = (pts + (gi0, gj0)) * foam.settings.label
        t2 = time.perf_counter()
        paths = clip_polylines(pts, ids, region)
        t3 = time.perf_counter()
        lab_t.append(t1 - t0)
        ext_t.append(t2 - t1)
        clip_t.append(t3 - t2)
    rt = runtime.get()
    labels = nx * ny
    common = {"device": rt.name, "labels": labels, "sites": len(sl.sites), "repeat": args.repeat,
              "theta": 45, "k": 8, "mu": 0.6, "sigma": 1.0, "cell_mm": args.cell, "label_mm": 0.05}
    med_l = statistics.median(lab_t)
    print(json.dumps({"figure": "labeling", "ms": round(med_l * 1e3, 2), "labels_per_s": round(labels / med_l),
                      "goal_ms": 50, **common}))
    print(json.dumps({"figure": "extraction", "ms": round(statistics.median(ext_t) * 1e3, 2),
                      "clip_ms": round(statistics.median(clip_t) * 1e3, 2),
                      "total_ms": round((statistics.median(ext_t) + statistics.median(clip_t)) * 1e3, 2),
                      "paths": len(paths), "points": len(pts), "goal_ms": 30, **common}))
    print(json.dumps({"figure": "site_table", "ms": round(t_sites * 1e3, 2), **common}))


if __name__ == "__main__":
    main()
