"""Benchmark: orthotropic k-nearest foam graphs and FFF layers (seed 003 §4.1-4.2, §5.4).

Prints JSON lines: per-block edges per second for 2D and 3D foams in a
50 mm box at a 2 mm cell, k = 6, with stretch 1 and 8 (the whole block:
site generation with the L_max padding, metric tensors, the OpenCL k-nearest
kernel and the edge list; the kernel build is warmed up first, and the
layer-to-layer graph cache is defeated by a fresh foam per repeat), the
kernel's share, and extrusion starts per layer before chaining (one per
clipped beam) and after (Euler trails).
Run: python bench/bench_knearest.py [--repeat N] [--device SPEC]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import shapely

from slicer import runtime
from slicer.knearest import KNearestFoam, KNearestSettings, paper_bound


def _block_timing(settings: KNearestSettings, box, repeat: int) -> dict:
    KNearestFoam(settings).edges(box)                       # warm-up: kernel build
    total, kern = [], []
    for _ in range(repeat):
        foam = KNearestFoam(settings)
        orig = foam._knn

        def timed(*a, _orig=orig, **kw):
            t = time.perf_counter()
            out = _orig(*a, **kw)
            kern.append(time.perf_counter() - t)
            return out
        foam._knn = timed
        t0 = time.perf_counter()
        e = foam.edges(box)
        total.append(time.perf_counter() - t0)
    b = foam.block(box)
    t = statistics.median(total)
    return {"edges": len(e), "sites": len(b.sites), "queries": len(b.query), "reach_mm": round(b.reach, 2),
            "seconds": round(t, 4), "edges_per_s": round(len(e) / t), "kernel_seconds": round(statistics.median(kern), 4),
            "max_edge_mm": round(float(e.lengths().max()), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default=None)
    args = ap.parse_args()
    if args.device:
        runtime.select_device(args.device)
    dev = runtime.get().name
    for dim in (2, 3):
        for stretch in (1.0, 8.0):
            st = KNearestSettings(dim=dim, stretch=stretch, angle=30.0, cell=2.0, seed=1)
            box = (0.0, 0.0, 0.0, 50.0, 50.0, 50.0 if dim == 3 else 0.0)
            out = {"bench": "knearest_edges", "dim": dim, "stretch": stretch, "box_mm": 50, "cell_mm": 2.0, "k": 6,
                   "device": dev}
            out.update(_block_timing(st, box, args.repeat))
            out["paper_bound_mm"] = round(paper_bound(2.0, 6, (stretch, 1.0, 1.0), dim), 2)
            print(json.dumps(out), flush=True)
    region = shapely.box(0, 0, 50, 50).difference(shapely.Point(25, 25).buffer(8))
    for stretch in (1.0, 8.0):
        foam = KNearestFoam(KNearestSettings(stretch=stretch, angle=30.0, seed=1))
        segs = foam._pieces(0.2, region)[0]
        t0 = time.perf_counter()
        paths = foam.paths(5.0, region)                     # the same graph as z = 0.2: cached k-nearest lists
        t = time.perf_counter() - t0
        print(json.dumps({"bench": "knearest_layer", "stretch": stretch, "region": "50 mm square, 16 mm hole",
                          "beams": len(segs), "starts_before_chaining": len(segs),
                          "starts_after_chaining": len(paths),
                          "mean_segments_per_path": round(len(segs) / max(len(paths), 1), 2),
                          "layer_seconds": round(t, 4), "device": dev}), flush=True)


if __name__ == "__main__":
    main()
