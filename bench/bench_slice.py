"""Benchmark: slicing a 40 mm cube at 0.2 mm layers with the cone foam (issue 3).

Prints one JSON line per figure:

* wall time and peak memory (resident memory of the process and its layer
  workers together) of ``foamslicer slice`` on the cube with the cone foam
  (label 0.1 mm), in one process (``--threads 1``) and with the default worker
  per core (the user's cache holding the kernels and the foam's density, as
  after a first slice; that first slice is timed once too, its cache empty),
  and on a cube twice as tall (peak memory should stay flat: layers
  stream out); and the cube with ``--foam none`` (rectilinear 20%), what the
  rest of the slicer costs without the foam (against PrusaSlicer's time in
  ``prusaslicer_wall_s``'s ``ratio_ours_rectilinear``);
* the estimated print time of the foam against ``--foam none`` (rectilinear)
  at the same extruded infill volume: the rectilinear density is solved for so
  that its sparse-infill filament matches the foam's within 2%;
* the same foam printed as seed 002 §5.4 printed its foams ("go to the next
  closest path": each wall between junctions on its own, nearest first, no
  rounded corners: ``--foam-order nearest --infill-smoothing 0``) against
  ours (Euler trails through the junctions, 2-opt, rounded corners): the
  seed reports its foam printing 14-15% slower than straight-line infill with
  that heuristic, and issue 3 asks ours to do clearly better;
* where the foam's sparse-infill time goes (``fill_transitions``): its
  trails straightened and printed back to back with no travel, each from a
  stop (what a planner that stops between trails pays without corners or
  travels), against the rectilinear's sparse infill; the trails as they are,
  corners and all, printed back to back with no travel (what they cost
  whatever the order and the travels: ``trails_back_to_back_ratio``, and the
  whole print's ratio with that sparse infill); and what the 1.05 goal would
  leave for each travel between two trails: its mean length over that time is
  the speed the travels would need, turns at both ends included;
* the foam's rounded corners as G2/G3 arcs against their chords (``--arcs`` /
  ``--no-arcs``: the printer profile's ``arc_fitting`` picks one for the
  default), estimated as the profile's firmware cuts arcs, and the lines of each;
* when ``prusa-slicer`` is on the PATH, its wall time for the same cube with
  gyroid infill, in the same run: one of its slices after each of our two-worker
  slices of the cube (with the foam and without), so that a machine whose speed
  drifts over the benchmark's minutes slows both alike;
* the same two slices of a curved part with a fine mesh, a torus 70 mm across
  (360,000 triangles, 20 mm tall): there the outlines' offsets and overlays,
  not the foam, are most of the work.

Goals: slice <= 3x PrusaSlicer's time, foam print time <= 1.05x rectilinear
at equal volume, flat memory.  Each timed slice is run ``--repeat`` times
(3) and the best is reported, ours and PrusaSlicer's alike: the timings of a
shared machine vary from run to run.
Run: python bench/bench_slice.py [--printer P] [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _tree_rss_mib(root: int) -> float:
    """Resident memory of process root and all its descendants (the layer workers), MiB, from /proc
    (each thread's ``children`` list: a few small reads, not a scan of every process)."""
    page = os.sysconf("SC_PAGE_SIZE")
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        try:
            with open(f"/proc/{pid}/statm") as fh:
                total += int(fh.read().split()[1]) * page
            for tid in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{tid}/children") as fh:
                    todo.extend(int(c) for c in fh.read().split())
        except (OSError, IndexError, ValueError):      # gone meanwhile
            continue
    return total / 2 ** 20


def _best(args: list[str], repeat: int) -> tuple[float, float]:
    """(best wall s, the largest peak MiB) over repeat runs of the same command."""
    runs = [_child(args) for _ in range(max(1, repeat))]
    return min(w for w, _ in runs), max(m for _, m in runs)


def _child(args: list[str], env: dict | None = None) -> tuple[float, float]:
    """(wall s, peak resident MiB of the process and its workers together, sampled every 20 ms)."""
    t0 = time.perf_counter()
    peak = 0.0
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err, env=env)
        while proc.poll() is None:
            peak = max(peak, _tree_rss_mib(proc.pid))
            time.sleep(0.02)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            err.seek(0)
            sys.exit(f"bench: {' '.join(args)} failed:\n{err.read()}")
    return wall, peak


def _compile_bytecode() -> None:
    """The project's modules compiled to bytecode once, as an installed package has them (pip compiles
    on install; a first run writes them).  Where PYTHONDONTWRITEBYTECODE is set, each timed process
    would otherwise compile its 45 modules anew: 0.18 s for the main process and again for each
    worker, which no user's run pays."""
    import compileall

    root = os.path.dirname(HERE)
    for pkg in ("slicer", "printer", "kernels"):
        compileall.compile_dir(os.path.join(root, pkg), quiet=1)


def _stl(path: str, size) -> None:
    from slicer import mesh

    mesh.write_stl(path, mesh.box_mesh(size))


def _torus_stl(path: str, n: int = 600, m: int = 300, big: float = 25.0, small: float = 10.0) -> None:
    """A torus of n x m quads (2 n m triangles), outer diameter 2 (big + small), as binary STL."""
    import numpy as np

    from slicer import mesh

    u = np.linspace(0, 2 * np.pi, n, endpoint=False)[:, None]
    v = np.linspace(0, 2 * np.pi, m, endpoint=False)[None, :]
    ring = big + small * np.cos(v)
    pts = np.stack(np.broadcast_arrays(ring * np.cos(u), ring * np.sin(u), small * np.sin(v)), -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    a, b = i * m + j, ((i + 1) % n) * m + j
    c, d = ((i + 1) % n) * m + (j + 1) % m, i * m + (j + 1) % m
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh.write_stl(path, mesh.Mesh(pts, faces))


def _prusaslicer_once(ps: str, stl: str, out: str) -> tuple[float, bool]:
    """PrusaSlicer's wall time of one slice of stl with gyroid infill, and whether it ran."""
    t0 = time.perf_counter()
    proc = subprocess.run([ps, "-g", "--gcode-flavor", "marlin2", "--fill-pattern", "gyroid",
                           "--layer-height", "0.2", "-o", out, stl], capture_output=True, text=True)
    return time.perf_counter() - t0, proc.returncode == 0


class _Peer:
    """PrusaSlicer's slices of one part, run one at a time between ours (``_interleaved``): its best
    wall time over all of them, and whether all ran (None without prusa-slicer)."""

    def __init__(self, ps: str | None, stl: str, out: str):
        self.ps, self.stl, self.out = ps, stl, out
        self.best, self.ok = math.inf, True

    def run(self) -> None:
        if self.ps:
            wall, ok = _prusaslicer_once(self.ps, self.stl, self.out)
            self.best, self.ok = min(self.best, wall), self.ok and ok


def _interleaved(args: list[str], peer: _Peer, repeat: int) -> tuple[float, float]:
    """(best wall s, the largest peak MiB) over repeat runs of our command, each followed by one of
    the peer's: the timings of a shared machine drift over the minutes a benchmark takes, and
    alternating the two lets the drift weigh on both alike."""
    runs = []
    for _ in range(max(1, repeat)):
        runs.append(_child(args))
        peer.run()
    return min(w for w, _ in runs), max(m for _, m in runs)


def _fill_filament(path: str, printer: str) -> tuple[float, float, float]:
    """(sparse-infill filament mm, estimated print time s, of which sparse infill s) of a foamslicer G-code,
    planned as the printer's firmware plans (classic jerk or junction deviation)."""
    from slicer.estimate import estimate
    from slicer.gcode import planner_limits
    from slicer.gcodeparse import read_moves
    from slicer.profiles import load_printer

    fill = 0.0
    with open(path) as fh:
        for mv in read_moves(fh):
            if getattr(mv, "feature", "") == "FILL" and mv.e > mv.e0 and (mv.x, mv.y) != (mv.x0, mv.y0):
                fill += mv.e - mv.e0
    with open(path) as fh:
        est = estimate(fh, planner_limits(load_printer(printer)))
    return fill, est.total_s, est.per_feature_s.get("FILL", 0.0)


def _fill_trails(path: str) -> tuple[list[str], list[tuple[int, float, float, float, list]], list[float]]:
    """The sparse infill of a foamslicer G-code as its trails: (the machine-limit lines before the first
    layer, (layer, length mm, filament mm, feedrate mm/min, its moves as relative G-code lines) per
    continuous extrusion, the length of each travel between two of them in a layer)."""
    from slicer.gcodeparse import Command, read_moves

    limits, trails, links = [], [], []
    cur, gap, layer = None, None, None       # the trail being read; travel since the last one in its layer
    with open(path) as fh:
        for mv in read_moves(fh, commands=("M201", "M203", "M204", "M205")):
            if isinstance(mv, Command):
                if not trails and cur is None:
                    limits.append(f"{mv.code} " + " ".join(f"{k}{v:g}" for k, v in mv.params.items() if v is not None))
                continue
            moves = (mv.x, mv.y) != (mv.x0, mv.y0)
            if mv.feature == "FILL" and mv.e > mv.e0 and moves:
                if cur is None:
                    if gap is not None and layer == mv.layer:
                        links.append(gap)
                    cur, gap, layer = [mv.layer, 0.0, 0.0, mv.f, []], None, mv.layer
                cur[1] += mv.length
                cur[2] += mv.e - mv.e0
                arc = f" I{mv.i:.4f} J{mv.j:.4f}" if mv.kind in ("G2", "G3") else ""
                cur[4].append(f"{'G1' if mv.kind in ('G0', 'G1') else mv.kind} X{mv.x - mv.x0:.4f} "
                              f"Y{mv.y - mv.y0:.4f}{arc} E{mv.e - mv.e0:.5f} F{mv.f:g}")
                continue
            if cur is not None:
                trails.append(tuple(cur))
                cur, gap = None, 0.0
            if gap is not None and mv.feature == "FILL" and mv.layer == layer:
                gap += mv.length if moves else 0.0
            else:
                gap = None
    if cur is not None:
        trails.append(tuple(cur))
    return limits, trails, links


def _fill_s(lines: list[str], printer: str) -> float:
    """Estimated seconds of the sparse infill (``;TYPE:FILL``) of G-code lines on a printer profile."""
    from slicer.estimate import estimate
    from slicer.gcode import planner_limits
    from slicer.profiles import load_printer

    return estimate(lines, planner_limits(load_printer(printer))).per_feature_s.get("FILL", 0.0)


def _straight_trails_s(limits: list[str], trails, printer: str) -> float:
    """Estimated seconds of the trails straightened, one after another with no travel between them, each
    turned 90 degrees from the last (as good as a stop: the way into the next trail is not the way out of
    this one): what a planner that stops between trails would pay with no corners and free travels."""
    out = [*limits, "G21", "G90", "M83", "G92 E0"]
    x = y = 0.0
    layer = None
    for k, (ly, length, e, f, _) in enumerate(trails):
        if ly != layer:
            out += [f";LAYER:{ly}", ";TYPE:FILL"]
            layer = ly
        dx, dy = ((1, 0), (0, 1), (-1, 0), (0, -1))[k % 4]
        x, y = x + dx * length, y + dy * length
        out.append(f"G1 X{x:.4f} Y{y:.4f} E{e:.5f} F{f:g}")
    return _fill_s(out, printer)


def _back_to_back_s(limits: list[str], trails, printer: str) -> float:
    """Estimated seconds of the trails as they are, corners and all, printed back to back with no
    travel: each starts where the one before it ended (relative moves), the way into it as it falls.
    What the trails themselves cost, whatever the order and the travels between them."""
    out = [*limits, "G21", "G91", "M83", "G92 E0"]
    layer = None
    for ly, _, _, _, moves in trails:
        if ly != layer:
            out += [f";LAYER:{ly}", ";TYPE:FILL"]
            layer = ly
        out += moves
    return _fill_s(out, printer)


def _lines(path: str) -> int:
    with open(path, "rb") as fh:
        return sum(chunk.count(b"\n") for chunk in iter(lambda: fh.read(1 << 20), b""))


def _same(a: str, b: str) -> bool:
    with open(a, "rb") as fa, open(b, "rb") as fb:
        return fa.read() == fb.read()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--printer", default="prusa-mk3s")
    ap.add_argument("--label", default="0.1")
    ap.add_argument("--repeat", type=int, default=3,
                    help="runs of each timed slice, ours and PrusaSlicer's; the best is reported (3)")
    args = ap.parse_args()
    exe = [sys.executable, "-m", "slicer.cli"]
    _compile_bytecode()
    from slicer.layerpool import default_threads

    threads = default_threads()
    with tempfile.TemporaryDirectory() as tmp:
        cube, tall = os.path.join(tmp, "cube40.stl"), os.path.join(tmp, "cube40x80.stl")
        _stl(cube, (40, 40, 40))
        _stl(tall, (40, 40, 80))
        common = ["--printer", args.printer, "--material", "pla", "-q"]
        foam_g = os.path.join(tmp, "foam.gcode")
        one_g = os.path.join(tmp, "foam1.gcode")
        wall1, rss1 = _best(exe + ["slice", cube, "-o", one_g, "--foam", "cone", "--label", args.label,
                                    "--threads", "1"] + common, args.repeat)
        print(json.dumps({"figure": "slice_wall_s", "part": "cube 40 mm", "foam": "cone", "label": float(args.label),
                          "threads": 1, "value": round(wall1, 2), "peak_rss_mib": round(rss1, 1)}))
        ps = shutil.which("prusa-slicer")
        peer = _Peer(ps, cube, os.path.join(tmp, "ps.gcode"))
        wall, rss = _interleaved(exe + ["slice", cube, "-o", foam_g, "--foam", "cone", "--label", args.label]
                                 + common, peer, args.repeat)
        print(json.dumps({"figure": "slice_wall_s", "part": "cube 40 mm", "foam": "cone", "label": float(args.label),
                          "threads": threads, "value": round(wall, 2), "peak_rss_mib": round(rss, 1),
                          "same_gcode_as_1_thread": _same(one_g, foam_g)}))
        # A first slice of these foam settings: foamslicer's user cache empty (the kernels built from
        # source, the foam's density measured on its probe), PoCL's own cache of compiles kept.
        pocl = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "pocl")
        cold_env = {**os.environ, "XDG_CACHE_HOME": os.path.join(tmp, "cold-cache"),
                    "POCL_CACHE_DIR": os.environ.get("POCL_CACHE_DIR", pocl)}
        cwall, _ = _child(exe + ["slice", cube, "-o", os.path.join(tmp, "cold.gcode"), "--foam", "cone",
                                 "--label", args.label] + common, env=cold_env)
        print(json.dumps({"figure": "slice_wall_s", "part": "cube 40 mm", "foam": "cone", "label": float(args.label),
                          "threads": threads, "user_cache": "empty (the first slice of these settings)",
                          "value": round(cwall, 2), "with_the_cache_kept": round(wall, 2)}))
        rwall, rrss = _interleaved(exe + ["slice", cube, "-o", os.path.join(tmp, "none.gcode"), "--foam", "none"]
                                   + common, peer, args.repeat)
        print(json.dumps({"figure": "slice_wall_s", "part": "cube 40 mm", "foam": "none (rectilinear 20%)",
                          "threads": threads, "value": round(rwall, 2), "peak_rss_mib": round(rrss, 1)}))
        wall2, rss2 = _best(exe + ["slice", tall, "-o", os.path.join(tmp, "tall.gcode"), "--foam", "cone",
                                      "--label", args.label] + common, args.repeat)
        print(json.dumps({"figure": "slice_wall_s", "part": "40 x 40 x 80 mm", "foam": "cone", "threads": threads,
                          "value": round(wall2, 2), "peak_rss_mib": round(rss2, 1)}))
        ffill, ftime, ffill_s = _fill_filament(foam_g, args.printer)
        # Rectilinear at the same sparse volume: fill filament grows linearly with density.
        dens, rect = 0.3, None
        for _ in range(4):
            rect_g = os.path.join(tmp, "rect.gcode")
            _child(exe + ["slice", cube, "-o", rect_g, "--foam", "none", "--infill-density", f"{dens:.4f}"] + common)
            rfill, rtime, rfill_s = _fill_filament(rect_g, args.printer)
            rect = (dens, rfill, rtime, rfill_s)
            if abs(rfill / ffill - 1) < 0.02:
                break
            dens = min(1.0, dens * ffill / rfill)
        print(json.dumps({"figure": "print_time_ratio", "value": round(ftime / rect[2], 4),
                          "foam_s": round(ftime), "rectilinear_s": round(rect[2]),
                          "rectilinear_density": round(rect[0], 4), "foam_fill_filament_mm": round(ffill),
                          "rectilinear_fill_filament_mm": round(rect[1]), "goal": "<= 1.05",
                          "sparse_infill_only_ratio": round(ffill_s / rect[3], 4)}))
        limits, trails, links = _fill_trails(foam_g)
        straight_s = _straight_trails_s(limits, trails, args.printer)
        as_is_s = _back_to_back_s(limits, trails, args.printer)
        fill_budget = 1.05 * rect[2] - (ftime - ffill_s)      # the goal's time for the sparse infill
        per_link = (fill_budget - straight_s) / max(1, len(links))
        print(json.dumps({"figure": "fill_transitions", "value": round(straight_s / rect[3], 4),
                          "straight_trails_no_travel_s": round(straight_s), "rectilinear_fill_s": round(rect[3]),
                          "foam_fill_s": round(ffill_s), "trails_back_to_back_s": round(as_is_s),
                          "trails_back_to_back_ratio": round(as_is_s / rect[3], 4),
                          "whole_print_ratio_with_free_travels": round((ftime - ffill_s + as_is_s) / rect[2], 4),
                          "trails": len(trails),
                          "trails_per_layer": round(len(trails) / max(1, len({t[0] for t in trails})), 1),
                          "mean_travel_mm": round(sum(links) / max(1, len(links)), 3),
                          "goal_s_per_travel": round(per_link, 4),
                          "goal_travel_speed_mm_s": round(sum(links) / max(1, len(links)) / per_link, 1)
                          if per_link > 0 else None}))
        near_g = os.path.join(tmp, "nearest.gcode")
        _child(exe + ["slice", cube, "-o", near_g, "--foam", "cone", "--label", args.label,
                      "--foam-order", "nearest", "--infill-smoothing", "0"] + common)
        nfill, ntime, nfill_s = _fill_filament(near_g, args.printer)
        print(json.dumps({"figure": "planner_vs_next_closest", "value": round(ftime / ntime, 4),
                          "foam_s": round(ftime), "next_closest_s": round(ntime),
                          "next_closest_vs_rectilinear": round(ntime / rect[2], 4),
                          "foam_vs_rectilinear": round(ftime / rect[2], 4),
                          "sparse_infill_only": round(ffill_s / nfill_s, 4),
                          "foam_fill_filament_mm": round(ffill), "next_closest_fill_filament_mm": round(nfill)}))
        from slicer.profiles import load_printer

        fitting = load_printer(args.printer).arc_fitting
        other_g = os.path.join(tmp, "other.gcode")
        _child(exe + ["slice", cube, "-o", other_g, "--foam", "cone", "--label", args.label,
                      "--no-arcs" if fitting else "--arcs"] + common)
        otime = _fill_filament(other_g, args.printer)[1]
        arcs_g, chords_g = (foam_g, other_g) if fitting else (other_g, foam_g)
        arcs_s, chords_s = (ftime, otime) if fitting else (otime, ftime)
        print(json.dumps({"figure": "arcs_vs_chords", "value": round(arcs_s / chords_s, 4),
                          "arcs_s": round(arcs_s), "chords_s": round(chords_s), "profile_arc_fitting": fitting,
                          "arcs_lines": _lines(arcs_g), "chords_lines": _lines(chords_g)}))
        if ps:
            pwall, ok = peer.best, peer.ok
            print(json.dumps({"figure": "prusaslicer_wall_s", "part": "cube 40 mm", "infill": "gyroid",
                              "value": round(pwall, 2), "ok": ok, "runs": 2 * args.repeat,
                              "interleaved_with": "the two-worker cube slices, with and without the foam",
                              "ratio_ours": round(wall / pwall, 1), "goal": "ratio <= 3",
                              "ratio_ours_rectilinear": round(rwall / pwall, 1)}))
        else:
            print(json.dumps({"figure": "prusaslicer_wall_s", "value": None, "note": "prusa-slicer not installed"}))
        torus = os.path.join(tmp, "torus.stl")
        _torus_stl(torus)
        tpeer = _Peer(ps, torus, os.path.join(tmp, "ps-torus.gcode"))
        twall, trss = _interleaved(exe + ["slice", torus, "-o", os.path.join(tmp, "torus.gcode"), "--foam", "cone",
                                          "--label", args.label] + common, tpeer, args.repeat)
        fig = {"figure": "slice_wall_s", "part": "torus 70 mm, 360k triangles", "foam": "cone",
               "threads": threads, "value": round(twall, 2), "peak_rss_mib": round(trss, 1)}
        if ps:
            fig.update({"prusaslicer_wall_s": round(tpeer.best, 2), "prusaslicer_ok": tpeer.ok,
                        "ratio_ours": round(twall / tpeer.best, 1)})
        print(json.dumps(fig))


if __name__ == "__main__":
    main()
