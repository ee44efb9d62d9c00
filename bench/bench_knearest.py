"""Benchmark: orthotropic k-nearest foam graphs and FFF layers (seed 003 §4.1-4.2, §5.4).

Prints JSON lines: per-block edges per second for 2D and 3D foams in a
50 mm box at a 2 mm cell, k = 6, with stretch 1 and 8 (the whole block:
site generation with the L_max padding, metric tensors, the OpenCL k-nearest
kernel and the edge list; the kernel build is warmed up first, and the
layer-to-layer graph cache is defeated by a fresh foam per repeat), the
kernel's share, and extrusion starts per layer before chaining (one per
clipped beam) and after (Euler trails).  For 3D foams (§7, §6): unsupported
local minima in the 50 mm box (count at theta* = 0 and 45 degrees, trimming
until none is left) with timings, per-layer beam cross-sections (0.25 mm
radius, 20 mm box: union and PNG mask at 20 px/mm) and the watertight mesh
of a 10 mm box.
Run: python bench/bench_knearest.py [--repeat N] [--device SPEC]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import shapely

from slicer import runtime
from slicer.beams import beams_mesh, section_png, sections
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
    for stretch in (1.0, 8.0):
        foam = KNearestFoam(KNearestSettings(dim=3, stretch=stretch, angle=30.0, cell=2.0, seed=1))
        box = (0.0, 0.0, 0.0, 50.0, 50.0, 50.0)
        foam.block(box)                                     # warm: the k-nearest lists are cached (sites and metric are not)
        t0 = time.perf_counter()
        m = foam.minima(box)
        t_count = time.perf_counter() - t0
        t0 = time.perf_counter()
        mt = foam.minima(box, trim="iterate")
        t_trim = time.perf_counter() - t0
        m45 = foam.minima(box, theta_star=45.0)
        print(json.dumps({"bench": "knearest_minima", "dim": 3, "stretch": stretch, "box_mm": 50, "nodes": m.nodes,
                          "beams": m.beams, "local_minima": len(m.strict), "local_minima_pct": round(100 * m.fraction, 3),
                          "paper_pct": 0.57, "unsupported_at_45deg_pct": round(100 * len(m45.unsupported) / m.nodes, 2),
                          "trimmed_iterated": len(mt.trimmed), "trim_rounds": mt.rounds,
                          "count_seconds": round(t_count, 4), "trim_seconds": round(t_trim, 4), "device": dev}),
              flush=True)
    import os
    import tempfile

    foam = KNearestFoam(KNearestSettings(dim=3, stretch=4.0, tilt=60.0, cell=2.0, seed=1))
    r, box = 0.25, (0.0, 0.0, 0.0, 20.0, 20.0, 20.0)
    t0 = time.perf_counter()
    e = foam.beams(box, pad=r)
    t_beams = time.perf_counter() - t0
    zs = [0.05 + 2.0 * i for i in range(10)]
    with tempfile.TemporaryDirectory() as tmp:
        t_sec = t_png = 0.0
        area = 0.0
        for i, z in enumerate(zs):
            t0 = time.perf_counter()
            g = sections(e.a, e.b, r, z, clip=shapely.box(0, 0, 20, 20))
            t_sec += time.perf_counter() - t0
            t0 = time.perf_counter()
            section_png(os.path.join(tmp, f"l{i}.png"), g, (0, 0, 20, 20), 20.0)
            t_png += time.perf_counter() - t0
            area += g.area
    print(json.dumps({"bench": "knearest_sections", "dim": 3, "stretch": 4.0, "box_mm": 20, "radius_mm": r,
                      "beams": len(e), "beams_seconds": round(t_beams, 4),
                      "section_ms_per_layer": round(1000 * t_sec / len(zs), 2),
                      "png_ms_per_layer": round(1000 * t_png / len(zs), 2), "px_per_mm": 20,
                      "mean_solid_fraction": round(area / len(zs) / 400.0, 4), "device": dev}), flush=True)
    small = (0.0, 0.0, 0.0, 10.0, 10.0, 10.0)
    e = foam.beams(small, pad=r)
    t0 = time.perf_counter()
    m = beams_mesh(e.a, e.b, r, small)
    t_mesh = time.perf_counter() - t0
    print(json.dumps({"bench": "knearest_mesh", "box_mm": 10, "radius_mm": r, "step_mm": round(r / 3, 4),
                      "beams": len(e), "triangles": len(m.faces), "volume_mm3": round(m.volume(), 2),
                      "seconds": round(t_mesh, 3), "device": dev}), flush=True)


if __name__ == "__main__":
    main()
