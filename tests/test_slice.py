"""The slicer end to end on real parts: containment, closed perimeters, flow, determinism, errors.

Every check reads the written G-code back with ``slicer.gcodeparse`` and
recomputes the layers' cross-sections from the mesh, independently of the
planner.
"""

import itertools
import math
import os
import re

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from slicer import layers, mesh, profiles, shells
from slicer.cli import main
from slicer.errors import UserError
from slicer.estimate import estimate
from slicer.foam import make_foam
from slicer.gcodeparse import arc_geometry, flatten_arc, read_moves
from slicer.shells import bead_area
from slicer.slicejob import Slicer, SliceSettings

PRINTER = profiles.load_printer("prusa-mk3s")
PLA = profiles.load_material("pla")


def _slice(m, tmp_path, foam=None, name="part.gcode", **kw):
    placed = mesh.place_on_bed(m, PRINTER.bed_size)
    out = tmp_path / name
    rep = Slicer(placed, PRINTER, PLA, SliceSettings(**kw), foam, quiet=True).write(str(out))
    return placed, out, rep


def _motions(path):
    """(move, whether it moves in x/y) for every motion of a G-code file, as the parser reads them."""
    with open(path) as fh:
        for mv in read_moves(fh):
            if hasattr(mv, "x0"):
                yield mv, (mv.x, mv.y) != (mv.x0, mv.y0)


def _runs(path, per_segment=False):
    """Per layer: list of (feature, polyline (N, 2), filament mm) for each continuous extrusion (the
    filament of each segment (N - 1,) instead, with per_segment)."""
    out: dict[int, list] = {}
    cur = None
    for mv, moved in _motions(path):
        extruding = mv.kind in ("G1", "G2", "G3") and mv.e > mv.e0 + 1e-9 and moved
        if extruding and mv.layer >= 0:
            if cur is None or cur[0] != mv.feature or cur[3] != mv.layer:
                cur = [mv.feature, [(mv.x0, mv.y0)], [], mv.layer]
                out.setdefault(mv.layer, []).append(cur)
            if mv.is_arc:         # the arc itself, in chords of at most 2 degrees
                pts = flatten_arc(mv, math.ceil(abs(arc_geometry(mv)[2]) / math.radians(2)))
                cur[1] += [(x, y) for x, y, _, _ in pts]
                cur[2] += [(mv.e - mv.e0) / len(pts)] * len(pts)
            else:
                cur[1].append((mv.x, mv.y))
                cur[2].append(mv.e - mv.e0)
        elif moved or mv.e < mv.e0:
            cur = None
    return {k: [(f, np.array(p), np.array(e) if per_segment else float(sum(e))) for f, p, e, _ in v]
            for k, v in out.items()}


def _check_part(placed, path, rep, width=0.45):
    runs = _runs(path)
    segs = _runs(path, per_segment=True)
    assert len(runs) <= rep.layers
    for i, (z, h) in enumerate(rep.layer_heights):
        sec = layers.cross_section(placed, z - h / 2)
        allowed = sec.buffer(0.02)                       # 0.001 mm G-code rounding, and a margin
        shapely.prepare(allowed)
        length = fil = bridge_length = bridge_fil = 0.0
        loop = None                                     # the perimeter being followed: [start, end]
        for (feat, pts, e), (_, _, de) in zip(runs.get(i, []), segs.get(i, [])):
            # Perimeters are closed: a loop may be cut into walls and overhangs (over air), which
            # follow each other end to start and come back to where the loop began.
            if feat.startswith("WALL") or feat == "OVERHANG":
                if loop is not None and np.allclose(pts[0], loop[1], atol=2e-3):
                    loop[1] = pts[-1]
                else:
                    assert loop is None or np.allclose(loop[0], loop[1], atol=2e-3), (i, feat)
                    loop = [pts[0], pts[-1]]
            elif loop is not None:
                assert np.allclose(loop[0], loop[1], atol=2e-3), (i, feat)
                loop = None
            seg_len = float(np.hypot(*np.diff(pts, axis=0).T).sum())
            if feat == "GAP-FILL":
                # Each segment's own width, from its filament per mm (a stadium bead), inside the section.
                d = np.hypot(*np.diff(pts, axis=0).T)
                area = de * (math.pi * PRINTER.filament_diameter ** 2 / 4) / d / PLA.extrusion_multiplier
                ws = (area - math.pi * h * h / 4) / h + h
                # gaps from a quarter of a bead, each bead as wide as its gap plus its round sides
                assert np.all((ws >= 0.25 * width + width - shells.bead_spacing(width, h) - 2e-3)
                              & (ws <= 2 * width + 2e-3)), (i, ws)
                beads = shapely.buffer(shapely.linestrings(np.stack([pts[:-1], pts[1:]], axis=1)), ws / 2 * 0.95,
                                       quad_segs=2)
                assert allowed.covers(shapely.union_all(beads)), (i, feat, pts[:3])
                continue
            if feat in ("BRIDGE", "OVERHANG"):
                bridge_length += seg_len            # round strands of the nozzle's diameter
                bridge_fil += e
            else:
                length += seg_len
                fil += e
            if feat == "SKIRT":
                continue
            # The bead, not only its centre line, lies inside the cross-section (no extrusion across holes).
            bead = shapely.LineString(pts).buffer(width / 2 * 0.98, quad_segs=2)
            assert allowed.covers(bead), (i, feat, pts[:3])
        assert loop is None or np.allclose(loop[0], loop[1], atol=2e-3), i
        area = bead_area(width, h) / (math.pi * PRINTER.filament_diameter ** 2 / 4)
        assert fil == pytest.approx(length * area, rel=0.01), i
        strand = (PRINTER.nozzle_diameter / PRINTER.filament_diameter) ** 2
        assert bridge_fil == pytest.approx(bridge_length * strand, rel=0.01, abs=1e-9), i
    return runs


def test_30mm_cube_with_cone_foam(tmp_path):
    foam = make_foam("cone", {"label": "0.1", "theta_star": "40"})
    placed, out, rep = _slice(mesh.box_mesh((30, 30, 30)), tmp_path, foam)
    runs = _check_part(placed, out, rep)
    assert rep.layers == 150
    feats = {f for r in runs.values() for f, _, _ in r}
    assert {"WALL-OUTER", "WALL-INNER", "SKIN", "FILL", "SKIRT"} <= feats
    # Bottom and top layers are solid, the middle is foam.
    assert {f for f, _, _ in runs[1]} >= {"SKIN"} and "FILL" not in {f for f, _, _ in runs[1]}
    assert "FILL" in {f for f, _, _ in runs[75]} and "SKIN" not in {f for f, _, _ in runs[75]}
    assert "FILL" not in {f for f, _, _ in runs[148]}
    text = out.read_text()
    assert "; foamslicer: foam = cone" in text and "; foamslicer: mu = 0.6" in text
    assert f"; foamslicer: estimated_time_s = {rep.estimated_s:.0f}" in text and rep.estimated_s > 600
    assert text.count(";LAYER:") == 150


def test_seed000_tensile_sheet_slices_with_knearest(tmp_path):
    # Seed 000 Fig. 23: a 69.8 x 50 x 3 mm sheet.
    foam = make_foam("knearest", {"cell": "3"})
    placed, out, rep = _slice(mesh.box_mesh((69.8, 50, 3)), tmp_path, foam, top_layers=2, bottom_layers=2)
    runs = _check_part(placed, out, rep)
    assert rep.layers == 15 and any(f == "FILL" for f, _, _ in runs[7])


def test_demo_part_hole_and_plain_infill(tmp_path):
    placed, out, rep = _slice(mesh.demo_mesh(), tmp_path, None, infill_density=0.3)
    runs = _check_part(placed, out, rep)
    mid = len(runs) // 2
    sec = layers.cross_section(placed, rep.layer_heights[mid][0] - 0.1)
    assert any(len(p.interiors) for p in sec.geoms)          # the demo part has a hole ...
    walls = [p for f, p, _ in runs[mid] if f.startswith("WALL")]
    assert len(walls) >= 4                                   # ... with its own perimeters


def test_same_input_gives_identical_gcode(tmp_path):
    foam = make_foam("cone", {"label": "0.1"})
    m = mesh.box_mesh((12, 10, 3))
    _, a, _ = _slice(m, tmp_path, foam, name="a.gcode")
    _, b, _ = _slice(m, tmp_path, make_foam("cone", {"label": "0.1"}), name="b.gcode")
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize("foam", ["cone", "knearest"])
def test_worker_processes_give_the_same_gcode(tmp_path, foam):
    """Layers planned by two worker processes (slicer.layerpool) join into the very file that one
    process writes, report included; the knearest foam's field turns with z, so its overhang check
    (which compares each layer with the one below) runs on layers planned in different workers."""
    from slicer.fields import parse_field_arg

    flds = dict([parse_field_arg("angle=linear from=0,0,0 to=0,0,2.4 values=0,90")]) if foam == "knearest" else {}
    m = mesh.box_mesh((16, 14, 2.4))
    kw = {"bottom_layers": 1, "top_layers": 1}
    reps = {}
    for n in (1, 2):
        placed = mesh.place_on_bed(m, PRINTER.bed_size)
        f = make_foam(foam, {"cell": "3", "label": "0.1"} if foam == "cone" else {"cell": "3", "stretch": "4"}, flds)
        reps[n] = Slicer(placed, PRINTER, PLA, SliceSettings(**kw), f, quiet=True, threads=n).write(
            str(tmp_path / f"{n}.gcode"))
    assert (tmp_path / "1.gcode").read_bytes() == (tmp_path / "2.gcode").read_bytes()
    assert reps[1] == reps[2] and reps[1].foam_paths > 0
    assert reps[1].slowed_layers > 0            # PLA's min_layer_time slows these small layers, alike
    if foam == "knearest":
        assert reps[2].unsupported_layers


def _layer_workers(pid):
    """The layer workers of process pid, from /proc: its children forked from it (their command
    line is its own), or the children of its multiprocessing fork server (a child of pid whose
    command line runs ``multiprocessing.forkserver``) where it has one."""
    procs = {}
    for name in os.listdir("/proc"):
        try:
            with open(f"/proc/{name}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{name}/cmdline") as fh:
                procs[int(name)] = ppid, fh.read()
        except (OSError, ValueError, IndexError):
            continue
    own = procs.get(pid, (0, None))[1]
    servers = {p for p, (ppid, cmd) in procs.items() if ppid == pid and "multiprocessing.forkserver" in cmd}
    return sorted(p for p, (ppid, cmd) in procs.items() if ppid in servers or (ppid == pid and cmd == own))


def test_the_slice_killed_outright_leaves_no_worker_behind(tmp_path):
    """SIGKILL to the slice itself (the OOM killer, or an abort in a native library) while its two
    workers plan layers: they end within seconds (each waits on its parent's sentinel), instead of
    waiting for ever for the next layer and holding their memory."""
    import signal
    import subprocess
    import sys
    import time

    stl = tmp_path / "cube.stl"
    mesh.write_stl(str(stl), mesh.box_mesh((40, 40, 120)))    # 600 layers: 4-5 s
    proc = subprocess.Popen([sys.executable, "-m", "slicer.cli", "slice", str(stl), "-o", str(tmp_path / "c.gcode"),
                             "--foam", "cone", "--label", "0.1", "-q", "--threads", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while len(_layer_workers(proc.pid)) < 2 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)                                  # planning layers by now
        workers = _layer_workers(proc.pid)
        assert len(workers) == 2 and proc.poll() is None
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()

        def alive():                                      # (an exited orphan may stay a zombie of init's)
            out = []
            for w in workers:
                try:
                    with open(f"/proc/{w}/stat") as fh:
                        if fh.read().rsplit(")", 1)[1].split()[0] != "Z":
                            out.append(w)
                except OSError:
                    pass
            return out

        deadline = time.monotonic() + 10
        while alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert alive() == [], "workers outlived the slice"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_a_worker_killed_mid_slice_is_one_line_exit_1_and_no_file(tmp_path):
    """SIGKILL to one of the layer workers (as the OOM killer would): the slice stops with one line
    naming the way out (--threads 1), exit code 1, and neither the output nor its temporary body."""
    import signal
    import subprocess
    import sys
    import time

    stl = tmp_path / "cube.stl"
    mesh.write_stl(str(stl), mesh.box_mesh((40, 40, 120)))    # 600 layers: still planning when the kill comes
    out = tmp_path / "cube.gcode"
    proc = subprocess.Popen([sys.executable, "-m", "slicer.cli", "slice", str(stl), "-o", str(out), "--foam", "cone",
                             "--label", "0.1", "-q", "--threads", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)

    def workers():
        return _layer_workers(proc.pid)

    deadline = time.monotonic() + 60
    while not workers() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)                              # the workers are planning layers by now
    os.kill(workers()[0], signal.SIGKILL)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)         # the slice and the worker it left behind
        proc.communicate()
        pytest.fail("the slice still ran 120 s after one of its workers was killed")
    assert proc.returncode == 1, err
    assert len(err.strip().splitlines()) == 1 and "worker process died" in err and "--threads 1" in err
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.startswith(".foamslicer")]


# A slicing command whose workers warm() forked before it read its model, failing or interrupted before
# its layers: its one line, its exit code, and no worker left (layerpool.release).
_BEFORE_THE_LAYERS = """
import os
import sys

from slicer import cli, mesh

sys.path.insert(0, {tests!r})
from test_slice import _layer_workers

forked = []
load = mesh.load_mesh


def interrupted(path):
    forked.append(len(_layer_workers(os.getpid())))
    raise KeyboardInterrupt


def failed(path):
    forked.append(len(_layer_workers(os.getpid())))
    return load(path)


if __name__ == "__main__":
    mesh.load_mesh = interrupted if sys.argv[1] == "ctrl-c" else failed
    sys.argv = ["foamslicer", "slice", {missing!r}, "-q", "-o", {out!r}, "--threads", "2"]
    rc = cli.main()
    print(rc, forked, _layer_workers(os.getpid()), flush=True)
"""


@pytest.mark.parametrize("how, rc", [("error", 2), ("ctrl-c", 130)])
def test_workers_forked_before_the_model_are_stopped_when_the_slice_ends_before_its_layers(tmp_path, how, rc):
    import subprocess
    import sys

    script = tmp_path / "before.py"
    script.write_text(_BEFORE_THE_LAYERS.format(tests=os.path.dirname(__file__), missing=str(tmp_path / "no.stl"),
                                                out=str(tmp_path / "no.gcode")))
    run = subprocess.run([sys.executable, str(script), how], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split("\n")[0] == f"{rc} [2] []", run.stdout
    assert len(run.stderr.strip().splitlines()) == 1
    assert ("interrupted" if how == "ctrl-c" else "no such file") in run.stderr
    assert not (tmp_path / "no.gcode").exists()


@pytest.mark.parametrize("when", ["starting", "planning"])
def test_ctrl_c_with_workers_is_one_line_exit_130_and_no_file(tmp_path, when):
    """Ctrl-C reaches the whole process group (a terminal sends it so): while the workers start, or
    while they plan layers, the slice ends with one line and exit code 130, no worker's traceback,
    and no file."""
    import signal
    import subprocess
    import sys
    import time

    stl = tmp_path / "cube.stl"
    mesh.write_stl(str(stl), mesh.box_mesh((40, 40, 120)))    # 600 layers: 4-5 s, still planning after 1 s
    out = tmp_path / "cube.gcode"
    proc = subprocess.Popen([sys.executable, "-m", "slicer.cli", "slice", str(stl), "-o", str(out), "--foam", "cone",
                             "--label", "0.1", "-q", "--threads", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    if when == "starting":
        time.sleep(0.6)
    else:                                        # the workers planning layers
        deadline = time.monotonic() + 60
        while not _layer_workers(proc.pid) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
    assert proc.poll() is None, "the slice ended before the Ctrl-C"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    # 130 from exit(130), or -2, death by SIGINT (about 1 run in 40 in the first half second, after
    # the line is out): a shell reports both as 130.
    assert proc.returncode in (130, -signal.SIGINT) and err.strip() == "foamslicer: interrupted", err
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.startswith(".foamslicer")]


@pytest.mark.parametrize("name, group", [("SIGTERM", False), ("SIGHUP", True)])
def test_sigterm_or_sighup_ends_a_slice_as_ctrl_c_does(tmp_path, name, group):
    """SIGTERM (``timeout``, systemd, OctoPrint stopping a script: to the command alone) or SIGHUP (a
    closed terminal: to its process group, the workers too) while the workers plan layers: one line,
    exit 128 + the signal's number, as a shell reports a process it killed, no file, no temporary
    file beside it (once left there: the default action killed the process outright) and no worker
    left running."""
    import signal
    import subprocess
    import sys
    import time

    sig = getattr(signal, name)
    stl = tmp_path / "cube.stl"
    mesh.write_stl(str(stl), mesh.box_mesh((40, 40, 120)))
    out = tmp_path / "cube.gcode"
    proc = subprocess.Popen([sys.executable, "-m", "slicer.cli", "slice", str(stl), "-o", str(out), "--foam", "cone",
                             "--label", "0.1", "-q", "--threads", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 60
    while not _layer_workers(proc.pid) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    workers = _layer_workers(proc.pid)
    assert proc.poll() is None and workers, "the slice ended before the signal"
    (os.killpg if group else os.kill)(proc.pid, sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig and err.strip() == f"foamslicer: terminated ({name})", err
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.startswith(".foamslicer")]
    deadline = time.monotonic() + 5
    while any(os.path.exists(f"/proc/{w}") for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(os.path.exists(f"/proc/{w}") for w in workers)


def test_every_layer_starts_at_the_rear_seam(tmp_path):
    """Each layer's outer wall starts at its point nearest the rear middle of the part (the seams line
    up), after a retraction on the layer change, whatever the layer below ended with."""
    placed, out, rep = _slice(mesh.box_mesh((20, 16, 2)), tmp_path, None, skirt_loops=0)
    lo, hi = placed.bounds
    starts, retracted_at = {}, {}
    last_e = None
    for mv, moved in _motions(out):
        if mv.layer < 0:
            continue
        if mv.feature == "WALL-OUTER" and moved and mv.e > mv.e0 and mv.layer not in starts:
            starts[mv.layer] = (mv.x0, mv.y0)
        if not moved and mv.e < mv.e0:
            last_e = mv.layer
        if moved and mv.layer not in retracted_at:
            retracted_at[mv.layer] = last_e
    assert len(starts) == rep.layers
    for i, (x, y) in starts.items():
        # The rear corner nearest (x middle, y max), one wall half-width in (and the first layer's
        # elephant foot compensation).
        d = 0.225 + (PRINTER.elephant_foot_compensation if i == 0 else 0.0)
        assert y == pytest.approx(hi[1] - d, abs=0.01), i
        assert x == pytest.approx(lo[0] + d, abs=0.01) or x == pytest.approx(hi[0] - d, abs=0.01)
        if i > 0:
            assert retracted_at[i] == i - 1, i          # retracted at the end of the layer below


def test_random_seams_scatter_around_the_part_the_same_every_run(tmp_path):
    """--seam random: the outer walls start at many different places round the outline (not at the
    rear), the same ones on every run and with workers or without."""
    m = mesh.box_mesh((20, 16, 3))
    placed, out, rep = _slice(m, tmp_path, None, skirt_loops=0, seam="random")
    placed2 = mesh.place_on_bed(m, PRINTER.bed_size)
    again = Slicer(placed2, PRINTER, PLA, SliceSettings(skirt_loops=0, seam="random"), None, quiet=True,
                   threads=2).write(str(tmp_path / "again.gcode"))
    assert out.read_bytes() == (tmp_path / "again.gcode").read_bytes() and again == rep
    starts = {}
    for mv, moved in _motions(out):
        if mv.layer >= 0 and mv.feature == "WALL-OUTER" and moved and mv.e > mv.e0 and mv.layer not in starts:
            starts[mv.layer] = (round(mv.x0, 2), round(mv.y0, 2))
    assert len(starts) == rep.layers == 15
    assert len(set(starts.values())) >= 3                     # the 4 corners of a box: scattered
    assert "; foamslicer: seam = random" in out.read_text()


def test_fields_are_in_the_parts_own_coordinates(tmp_path):
    # The same part placed at two bed positions gets the same foam, shifted.
    from slicer.fields import parse_field_arg

    m = mesh.box_mesh((10, 10, 2))
    flds = dict([parse_field_arg("mu=linear from=0,0,0 to=10,0,0 values=0.4,0.8")])
    outs = []
    for centre in ((60, 60), (100, 80)):
        placed = mesh.place_on_bed(m, PRINTER.bed_size, center=centre)
        out = tmp_path / f"{centre[0]}.gcode"
        Slicer(placed, PRINTER, PLA, SliceSettings(skirt_loops=0, bottom_layers=1, top_layers=1),
               make_foam("cone", {"label": "0.1"}, flds), quiet=True).write(str(out))
        # The moves' end points: an arc's chords (``_runs``) depend on its sweep, which the 3 decimals
        # of its rounded ends change by a hair from one placement to the other.
        fill = [(mv.x, mv.y) for mv, moved in _motions(out)
                if mv.layer == 5 and mv.feature == "FILL" and moved and mv.e > mv.e0]
        outs.append(np.array(fill) - centre)
    a, b = outs
    assert len(a) > 50 and len(a) == len(b)
    gap = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1]).min(axis=1)
    assert gap.max() < 0.003                               # G-code rounds to 0.001 mm


def test_fields_follow_the_model_through_scale_and_rotate(tmp_path):
    """A field is drawn on the model before --scale/--rotate (docs/fields.md, "The frame"): a density
    step at the model's x = 30 of a 60 x 30 mm plate, scaled 2 in x and turned 180 degrees about z,
    lands where that x went (bed x 110 of the plate's 50..170), dense on the side of the model's
    high x (low bed x now); the foam's bead length per 4 mm window of bed x shows it."""
    stl = tmp_path / "plate.stl"
    mesh.write_stl(str(stl), mesh.box_mesh((60, 30, 0.6)))
    out = tmp_path / "turned.gcode"
    field = "density=linear from=0,0,0 to=60,0,0 values=0,0,1,1 stops=0,0.499,0.501,1"
    assert main(["slice", str(stl), "-q", "-o", str(out), "--top-layers", "0", "--bottom-layers", "0",
                 "--infill-density", "0.1", "--field", field, "--rotate", "0,0,180", "--scale", "2,1,1"]) == 0
    edges = np.arange(52.0, 169.0, 4.0)
    length = np.zeros(len(edges) - 1)
    for layer in _runs(out, per_segment=True).values():
        for feature, p, _ in layer:
            if feature == "FILL":
                length += np.histogram((p[1:, 0] + p[:-1, 0]) / 2, edges,
                                       weights=np.hypot(*np.diff(p, axis=0).T))[0]
    dense, sparse = length[edges[:-1] < 104], length[edges[1:] > 120]      # one coarse cell about x 110
    assert dense.min() > 2 * sparse.max(), (dense, sparse)
    assert "(in the model's frame before --scale/--rotate)" in out.read_text()


def test_a_field_fabricable_in_the_part_is_read_there_only(tmp_path, capsys):
    """mu rising from 0.4 at the bottom to 1.5 (not fabricable) at z = 20 mm, in a part 6 mm tall: inside
    the part mu stays under 0.75 and the slice goes on (it once stopped with a traceback: the cones of
    the sites above the part, which reach into it, were given the field's values up there, NaN). The
    foam's sites beyond the part take the field's value at its nearest point; the cell for the
    infill density is the one of the foam without its fields; the same field over a part 18 mm tall
    is refused with the range it reaches in the part, one line, exit 2."""
    from slicer.fields import parse_field_arg

    field = "mu=linear from=0,0,0 to=0,0,20 values=0.4,1.5"
    flds = dict([parse_field_arg(field)])
    foam = make_foam("cone", {"label": "0.1"}, flds, density=0.2)
    assert foam.settings.cell == make_foam("cone", {"label": "0.1"}, density=0.2).settings.cell
    foam.check((0.0, 0.0, 0.0, 10.0, 10.0, 6.0))
    pts = np.array([[5.0, 5.0, 3.0], [5.0, 5.0, 9.0], [-4.0, 20.0, -2.0]])
    assert np.allclose(foam.site_params(pts)[1], flds["mu"](np.clip(pts, 0.0, [10.0, 10.0, 6.0])))
    assert foam.site_params(pts)[1].max() < 0.75
    part = mesh.place_on_bed(mesh.box_mesh((10, 10, 6)), PRINTER.bed_size)
    out = tmp_path / "graded.gcode"
    rep = Slicer(part, PRINTER, PLA, SliceSettings(), foam, quiet=True).write(str(out))
    assert rep.foam_paths > 0
    stl = tmp_path / "tall.stl"
    mesh.write_stl(str(stl), mesh.box_mesh((10, 10, 18)))
    capsys.readouterr()
    assert main(["slice", str(stl), "--field", field, "-q", "-o", str(tmp_path / "tall.gcode")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "field 'mu' ranges 0.4..1.39" in err[0] and not (tmp_path / "tall.gcode").exists()


def test_a_label_too_coarse_for_the_default_cell_is_checked_against_the_cell_chosen():
    """--label 0.6 with the cell chosen for 20% infill (about 5.8 mm): the label is checked against
    that cell, not the default 2 mm (once "label <= cell / 4 = 0.5"); the cell is the one the same
    foam at a finer label gets, within a few percent (the density scales as 1 / cell)."""
    coarse = make_foam("cone", {"label": "0.6"}, density=0.2)
    fine = make_foam("cone", {"label": "0.1"}, density=0.2)
    assert coarse.settings.label == 0.6 and coarse.settings.cell >= 2.4
    assert coarse.settings.cell == pytest.approx(fine.settings.cell, rel=0.1)
    with pytest.raises(Exception, match="label = 0.6 is out of range"):
        make_foam("cone", {"label": "0.6", "cell": "2"}, density=0.2)


@pytest.mark.parametrize("relative_e", [False, True])
@pytest.mark.parametrize("bed", [(220, 220, 250), (40, 40, 14)])
def test_the_default_templates_stay_on_the_bed_in_either_e_mode(tmp_path, relative_e, bed):
    """The generic printer's start template purges 18 mm of filament in two strokes whatever the E mode
    (its second stroke once meant E18 from E9: 27 mm under M83), along the left edge within a bed of
    40 mm (once to y = 100); its end template lifts to at most the bed's height (once 10 mm above
    the print, past the top of a low bed)."""
    import dataclasses

    printer = dataclasses.replace(profiles.load_printer("generic-marlin"), relative_e=relative_e, bed_size=bed)
    part = mesh.place_on_bed(mesh.box_mesh((10, 10, 6)), printer.bed_size)
    out = tmp_path / "t.gcode"
    Slicer(part, printer, PLA, SliceSettings(), None, quiet=True).write(str(out))
    moves = [mv for mv, _ in _motions(out)]
    start = [mv for mv in moves if mv.layer < 0 and mv.e > mv.e0 and (mv.x, mv.y) != (mv.x0, mv.y0)]
    assert sum(mv.e - mv.e0 for mv in start) == pytest.approx(18.0 if bed[1] > 110 else 2 * 0.1 * 20)
    assert all(0 <= v <= b for mv in moves for v, b in ((mv.x, bed[0]), (mv.y, bed[1]), (mv.z, bed[2])))
    assert max(mv.z for mv in moves) == pytest.approx(min(bed[2], 16.0))


@pytest.mark.parametrize("size, line", [((120, 100), "left"), ((212, 100), "short"), ((212, 170), "front"),
                                        ((212, 212), "left")])
def test_the_default_purge_line_keeps_clear_of_the_first_layer(tmp_path, size, line):
    """The generic printer's purge line runs along the bed's left edge (y = 10 to 100 mm); a first
    layer that comes near it (its beads or skirt within 2.5 mm) has it stop short of the part, or run
    along the front edge, where there is room (it ran under a bed-wide part's first layer, which was
    then printed on it); a part that covers both edges leaves it where it was."""
    printer = profiles.load_printer("generic-marlin")
    part = mesh.place_on_bed(mesh.box_mesh((*size, 0.6)), printer.bed_size)
    out = tmp_path / "t.gcode"
    Slicer(part, printer, PLA, SliceSettings(skirt_loops=0, perimeters=1, top_layers=1, bottom_layers=1),
           None, quiet=True).write(str(out))
    moves = [mv for mv, _ in _motions(out)]
    purge = np.array([(mv.x0, mv.y0, mv.x, mv.y) for mv in moves if mv.layer < 0 and mv.e > mv.e0 + 1e-9])
    assert len(purge) == 2
    lo, hi = purge[:, [0, 1, 2, 3]].min(axis=0)[:2], purge[:, [2, 3, 0, 1]].max(axis=0)[:2]
    length = np.abs(purge[:, 2:] - purge[:, :2]).sum(axis=1)
    first = np.array([(mv.x, mv.y) for mv in moves if mv.layer == 0 and mv.e > mv.e0 + 1e-9])
    gap = max(*(first.min(axis=0) - hi), *(lo - first.max(axis=0)))     # between the two boxes
    kind = "front" if hi[0] - lo[0] > 1 else ("left" if length[0] == pytest.approx(90) else "short")
    assert kind == line
    assert length.min() >= 20 and sum(mv.e - mv.e0 for mv in moves if mv.layer < 0 and mv.e > mv.e0) \
        == pytest.approx(0.2 * length[0], abs=0.02)
    if size != (212, 212):
        assert gap > 2.5, f"the purge line comes within {gap:.2f} mm of the first layer"


@pytest.mark.parametrize("opts, named", [(["--mu", "5"], "--mu describes"), (["--foam-param", "bogus=1"], "--foam-param"),
                                         (["--theta", "50", "--field", "mu=0.5"], "--theta, --field describe")])
def test_foam_options_with_no_foam_are_refused(tmp_path, capsys, opts, named):
    """--foam none (rectilinear infill) with options that describe a foam, which nothing would read
    (once accepted silently, even --mu 5): one line naming them, exit 2, no file."""
    out = tmp_path / "x.gcode"
    capsys.readouterr()
    assert main(["slice", "--foam", "none", *opts, "-q", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0] and "with --foam none" in err[0] and not out.exists()


def test_a_part_too_thin_for_a_bead_is_nothing_to_print(tmp_path, capsys):
    """A wall 0.1 mm thick (or a pin 0.05 mm across) has no wall, skin or infill on any layer: one line
    saying so, exit 2, no file (once a file of skirts, its filament -0.3 mm)."""
    for size in ((20, 0.1, 5), (0.05, 0.05, 5)):
        stl = tmp_path / "thin.stl"
        mesh.write_stl(str(stl), mesh.box_mesh(size))
        out = tmp_path / "thin.gcode"
        capsys.readouterr()
        assert main(["slice", str(stl), "-q", "-o", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "thin.stl: nothing to print: no layer has a wall, skin or infill" in err[0]
        assert not out.exists()


def test_a_skirt_or_brim_off_the_bed_is_refused(tmp_path, capsys):
    """A part that fits the bed but whose skirt or brim would not (a 218 mm slab on the generic printer's
    220 mm bed, or a brim 150 mm wide): one line naming what and how far, exit 2, no file (once
    written off the bed); without the skirt the slab slices, every move on the bed."""
    stl = tmp_path / "slab.stl"
    mesh.write_stl(str(stl), mesh.box_mesh((218, 30, 0.6)))
    cube = tmp_path / "cube.stl"
    mesh.write_stl(str(cube), mesh.box_mesh((10, 10, 2)))
    out = tmp_path / "x.gcode"
    for args, what in (([str(stl)], "the skirt would reach 2.5 mm beyond the bed (220 x 220 mm)"),
                       ([str(cube), "--brim-width", "150", "--skirt-loops", "0"], "the brim would reach")):
        capsys.readouterr()
        assert main(["slice", *args, "--printer", "generic-marlin", "-q", "-o", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and what in err[0] and not out.exists()
    assert main(["slice", str(stl), "--printer", "generic-marlin", "--skirt-loops", "0", "-q", "-o", str(out)]) == 0
    bed = profiles.load_printer("generic-marlin").bed_size
    xy = np.array([(mv.x, mv.y) for mv, moved in _motions(out) if moved])
    assert (xy >= 0).all() and (xy[:, 0] <= bed[0]).all() and (xy[:, 1] <= bed[1]).all()


def test_relative_e_gives_the_same_flow(tmp_path):
    import dataclasses

    rel = dataclasses.replace(PRINTER, relative_e=True)
    placed = mesh.place_on_bed(mesh.box_mesh((10, 10, 2)), PRINTER.bed_size)
    out = tmp_path / "rel.gcode"
    rep = Slicer(placed, rel, PLA, SliceSettings(), None, quiet=True).write(str(out))
    text = out.read_text()
    assert "M83" in text and "G92 E0\n;" not in text.split(";LAYER:1")[1][:50]
    _check_part(placed, out, rep)


@pytest.mark.parametrize("printer, classic", [("prusa-mk3s", True), ("generic-marlin", False)])
def test_the_header_estimate_plans_as_the_profiles_firmware(tmp_path, printer, classic):
    """The MK3S's firmware plans with classic jerk (``junction_deviation = 0``): the file's M205 gives
    X/Y jerk but says nothing of the mode, so the slicer's estimate must be told; a junction-deviation
    profile writes M205 J and plans by it."""
    import dataclasses

    from slicer.estimate import MachineLimits, estimate

    prof = profiles.load_printer(printer)
    assert (prof.junction_deviation == 0) == classic
    placed = mesh.place_on_bed(mesh.box_mesh((12, 12, 2)), prof.bed_size)
    out = tmp_path / "part.gcode"
    foam = make_foam("cone", {"label": "0.2"})
    # Chords, not arcs: the arcs' fine segments print about as fast under either mode on this part;
    # at full speed: slowed down for PLA's min_layer_time, its junctions would matter less.
    rep = Slicer(placed, prof, dataclasses.replace(PLA, min_layer_time=0),
                 SliceSettings(top_layers=1, bottom_layers=1, arcs=False), foam,
                 quiet=True).write(str(out))
    body = [ln for ln in out.read_text().splitlines() if not ln.startswith("; ")]
    jerk = estimate(body, MachineLimits(junction_deviation=None)).total_s
    jd = estimate(body).total_s
    assert abs(jerk - jd) > 1.0
    assert rep.estimated_s == pytest.approx(jerk if classic else jd, abs=1e-6)


def test_remaining_time_lines_count_down_as_the_estimate_says(tmp_path):
    """A printer with ``remaining_times`` (the MK3S) gets ``M73 P<percent> R<minutes left>`` after
    the header, before each layer, within a layer wherever the figures have changed (the layers of
    this 60 mm plate take minutes: no more than 75 s of printing between two lines) and before the
    end template: the time each says is left, checked against the estimate of the file cut at that
    line, is within half a minute (the rounding) of the whole file's estimate less it; the lines
    take no time; a printer without the key gets the same file without them."""
    import dataclasses
    import re

    from slicer.gcode import planner_limits

    placed = mesh.place_on_bed(mesh.box_mesh((60, 60, 0.8)), PRINTER.bed_size)
    foam = make_foam("cone", {"label": "0.2"})
    settings = SliceSettings(top_layers=1, bottom_layers=1)
    out = tmp_path / "part.gcode"
    rep = Slicer(placed, PRINTER, PLA, settings, foam, quiet=True).write(str(out))
    lines = out.read_text().splitlines()
    lim = planner_limits(PRINTER)
    total = estimate(lines, lim).total_s
    assert total == pytest.approx(rep.estimated_s, abs=1e-6) and total / rep.layers > 180
    assert estimate([ln for ln in lines if not ln.startswith("M73")], lim).total_s == pytest.approx(total)
    at = [i for i, ln in enumerate(lines) if ln.startswith("M73")]
    assert lines[at[0] + 1].startswith("M201") and lines[at[0] - 1] == ""      # after the header
    assert all(lines[i - 1].startswith("M73") for i, ln in enumerate(lines) if ln.startswith(";LAYER:"))
    after = [lines[i + 1] for i in at[1:]]
    assert after[-1] == ";TYPE:CUSTOM" and sum(a.startswith(";LAYER:") for a in after) == rep.layers
    got = [tuple(map(int, re.fullmatch(r"M73 P(\d+) R(\d+)", lines[i]).groups())) for i in at]
    assert got[0][0] == 0 and got[-1] == (100, 0)
    assert all(a[0] <= b[0] and a[1] >= b[1] for a, b in zip(got, got[1:]))
    assert all(a != b for a, b, nxt in zip(got, got[1:], after) if not nxt.startswith(";LAYER:"))
    done = [estimate(lines[:i], lim).total_s for i in at]
    for i, (pct, left), t in zip(at, got, done):
        assert abs((total - t) / 60.0 - left) <= 0.5 + 0.02
        assert pct == 100 if i == at[-1] else 0 <= 100 * t / total - pct < 1.0 + 0.02
    assert max(b - a for a, b in zip(done, done[1:])) <= 75.0
    assert len(at) - rep.layers - 2 >= total / 60 - 2 * rep.layers                    # within the layers

    plain = dataclasses.replace(PRINTER, remaining_times=False)
    out2 = tmp_path / "plain.gcode"
    Slicer(placed, plain, PLA, settings, foam, quiet=True).write(str(out2))
    assert [ln for ln in lines if not ln.startswith("M73")] == out2.read_text().splitlines()


def test_foam_walls_one_by_one_nearest_first_as_seed_002_printed_them(tmp_path):
    """``foam_order = "nearest"`` (seed 002 §7's baseline) prints the same walls as the trails,
    cut at every junction: more, shorter paths, the same extruded length (no corners rounded in
    either), inside the section; each wall is the one with the endpoint nearest the nozzle."""
    foam = make_foam("cone", {"label": "0.1", "cell": "4"})
    part = mesh.box_mesh((16, 16, 3))
    got = {}
    for order in ("trails", "nearest"):
        placed, out, rep = _slice(part, tmp_path, foam, name=f"{order}.gcode", foam_order=order,
                                  infill_smoothing=0.0, top_layers=1, bottom_layers=1)
        runs = _check_part(placed, out, rep)
        fill = sum(float(np.hypot(*np.diff(p, axis=0).T).sum()) for lay in runs.values() for f, p, _ in lay
                   if f == "FILL")
        got[order] = rep.foam_paths, fill
        assert f"; foamslicer: foam_order = {order}" in out.read_text()
    assert got["nearest"][0] > 1.5 * got["trails"][0]
    assert got["nearest"][1] == pytest.approx(got["trails"][1], rel=2e-3)
    # The order itself, on one layer's trails.
    sl = Slicer(mesh.place_on_bed(part, PRINTER.bed_size), PRINTER, PLA,
                SliceSettings(foam_order="nearest", infill_smoothing=0.0), foam, quiet=True)
    trails = foam.paths(1.5, shapely.box(0.5, 0.5, 15.5, 15.5))
    pos = np.array([0.0, 0.0])
    walls = [w for w, _ in sl.order_fill(trails, pos)]
    assert len(walls) > len(trails)

    def segments(paths):
        return sorted(tuple(sorted((tuple(a), tuple(b)))) for p in paths for a, b in itertools.pairwise(p))

    assert segments(walls) == segments(trails)                 # every segment once
    for i, w in enumerate(walls):
        here = pos if i == 0 else walls[i - 1][-1]
        rest = np.concatenate([[q[0], q[-1]] for q in walls[i:]])
        assert np.hypot(*(w[0] - here)) <= np.hypot(*(rest - here).T).min() + 1e-9


def test_foam_corners_are_arcs_where_the_printer_runs_them(tmp_path):
    """The foam's rounded corners are G2/G3 arcs (inside the section, E for their length: checked on
    the arcs themselves), fewer lines than their chords and, under the MK3S's classic jerk, a faster
    print; ``arcs=False`` or a printer without ``arc_fitting`` gets the chords."""
    import dataclasses

    foam = make_foam("cone", {"label": "0.1"})
    part = mesh.box_mesh((16, 16, 4))
    placed, out, rep = _slice(part, tmp_path, foam, name="arcs.gcode", top_layers=1, bottom_layers=1)
    _check_part(placed, out, rep)
    arcs = [m for m in read_moves(out.read_text().splitlines()) if m.is_arc]
    assert len(arcs) > 100 and {m.feature for m in arcs} == {"FILL"} and all(m.e > m.e0 for m in arcs)
    _, plain, rep_plain = _slice(part, tmp_path, foam, name="chords.gcode", top_layers=1, bottom_layers=1,
                                 arcs=False)
    no_support = tmp_path / "no-support.gcode"
    rep_ns = Slicer(placed, dataclasses.replace(PRINTER, arc_fitting=False), PLA,
                    SliceSettings(top_layers=1, bottom_layers=1), foam, quiet=True).write(str(no_support))
    for path in (plain, no_support):
        text = path.read_text()
        assert "\nG2 " not in text and "\nG3 " not in text and "; foamslicer: arcs = False" in text
    assert "; foamslicer: arcs = True" in out.read_text()
    assert rep_ns.estimated_s == rep_plain.estimated_s
    assert len(out.read_text().splitlines()) < 0.98 * len(plain.read_text().splitlines())
    assert rep.estimated_s < 0.98 * rep_plain.estimated_s
    assert rep.filament_mm == pytest.approx(rep_plain.filament_mm, rel=1e-2)    # arcs: a little longer


def test_arcs_follow_the_printer_profile_unless_told(tmp_path):
    """``--arcs``/``--no-arcs`` override the profile's ``arc_fitting`` (the MK3S's on, a generic Marlin's
    off: a firmware that cannot run G2/G3 must not get them unasked)."""
    part = tmp_path / "part.stl"
    mesh.write_stl(str(part), mesh.box_mesh((12, 12, 2)))
    for printer, flag, want in [("generic-marlin", [], False), ("generic-marlin", ["--arcs"], True),
                                ("prusa-mk3s", [], True), ("prusa-mk3s", ["--no-arcs"], False)]:
        out = tmp_path / f"{printer}{''.join(flag)}.gcode"
        assert main(["slice", str(part), "-o", str(out), "--foam", "cone", "--label", "0.2", "--printer", printer,
                     "--top-layers", "1", "--bottom-layers", "1", "-q", *flag]) == 0
        text = out.read_text()
        assert (("\nG2 " in text) or ("\nG3 " in text)) == want and f"; foamslicer: arcs = {want}" in text


def test_cli_slices_the_demo_part(tmp_path, capsys):
    out = tmp_path / "demo.gcode"
    assert main(["slice", "-o", str(out), "--foam", "none", "--printer", "creality-ender3", "--material", "petg",
                 "--layer-height", "0.3"]) == 0
    text = out.read_text()
    assert "; foamslicer: printer = Creality Ender-3" in text and "M104 S240" in text
    assert "estimated" in capsys.readouterr().err


def test_min_layer_time_option_overrides_the_material(tmp_path, capsys):
    """``--min-layer-time 0`` prints a small part's solid layers at full speed (under 15 s each); 30 slows
    them to 30 s, more than PLA's 15."""
    stl = tmp_path / "box.stl"
    mesh.write_stl(stl, mesh.box_mesh((15, 15, 1)))
    per_layer = {}
    for value in ("0", None, "30"):
        out = tmp_path / f"{value}.gcode"
        assert main(["slice", str(stl), "--printer", "prusa-mk3s", "--foam", "none", "-o", str(out)]
                    + ([] if value is None else ["--min-layer-time", value])) == 0
        err = capsys.readouterr().err
        assert ("layers slowed down" in err) == (value != "0")
        with open(out) as fh:
            per_layer[value] = estimate(fh).per_layer_s[1:-1]
    assert all(a < 15 for a in per_layer["0"])
    assert all(a < b < c and 0.98 * 30 <= c <= 1.06 * 30
               for a, b, c in zip(per_layer["0"], per_layer[None], per_layer["30"]))


def test_a_flexible_material_slices_with_the_default_foam(tmp_path, capsys):
    """TPU 95A needs walls of 50 degrees: with no --theta the cone foam takes that slope (said on stderr)
    instead of refusing the default 45."""
    stl = tmp_path / "box.stl"
    mesh.write_stl(stl, mesh.box_mesh((12, 12, 3)))
    out = tmp_path / "box.gcode"
    assert main(["slice", str(stl), "--material", "tpu95a", "-o", str(out)]) == 0
    text = out.read_text()
    assert "; foamslicer: theta = 50.0" in text and "; foamslicer: theta_star = 50.0" in text
    assert "cone foam theta 50 degrees" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["missing.stl"], "missing.stl"),
    (["--layer-height", "5"], "--layer-height"),
    (["--printer", "nope"], "printer profile 'nope' not found"),
    (["--scale", "20"], "does not fit the bed"),
    (["--foam", "bogus"], "unknown foam"),
    (["--perimeters", "x"], "invalid int value"),
    (["--threads", "0"], "--threads 0 is out of range"),
    (["--seam", "left"], "--seam left is not one of rear, random"),
    (["--foam-order", "random"], "--foam-order random is not one of trails, nearest"),
    (["--resolution", "0.5"], "--resolution 0.5 is out of range"),
    (["--min-layer-time", "900"], "--min-layer-time 900 is out of range"),
    (["--min-layer-time", "-1"], "must be a number >= 0"),
    (["--infill-anchor-max", "-2"], "--infill-anchor-max: '-2' must be a number >= 0"),
    (["--mu", "0.7", "--foam-param", "mu=0.5"], "--mu 0.7 and --foam-param mu=0.5 both set the foam's mu"),
    (["--fields", ""], "--fields is empty"),
    (["--device", ""], "--device is empty"),
])
def test_cli_errors_are_one_line_exit_2_and_leave_no_file(tmp_path, capsys, argv, message):
    out = tmp_path / "x.gcode"
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert main(["slice", *argv, "-o", str(out)]) == 2
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.startswith(".foamslicer")]


def test_an_output_that_is_a_folder_is_refused_before_the_layers(tmp_path, capsys):
    """``-o`` naming a folder: one line, exit 2, the folder as it was (the rename at the end failed on
    it, with a traceback, after all the layers); ``postprocess`` keeps its G-code."""
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "keep.txt").write_text("x")
    assert main(["slice", "-o", str(folder), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a folder: give the output a file name" in err[0]
    from prusaslicer import slice_mesh

    gcode = slice_mesh(mesh.box_mesh((10, 10, 2)), tmp_path, "box", "--fill-density", "20%")
    before = gcode.read_bytes()
    assert main(["postprocess", str(gcode), "-o", str(folder), "--quiet"]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert gcode.read_bytes() == before and sorted(p.name for p in folder.iterdir()) == ["keep.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.gcode", "box.stl", "out"]


def test_an_empty_output_name_is_refused(tmp_path, capsys, monkeypatch):
    """``-o ''`` (an unset variable in a script) is a mistake, not the default name."""
    monkeypatch.chdir(tmp_path)
    assert main(["slice", "-o", "", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "-o/--out is empty" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_open_mesh_is_refused(tmp_path, capsys):
    # A finely tessellated box with one whole side missing: too big a hole to close.
    sq = shapely.box(0, 0, 20, 20).segmentize(0.5)
    m = mesh.extrude_polygon(sq, 10)
    keep = ~np.isclose(m.vertices[m.faces][:, :, 2], 10).all(axis=1)
    path = tmp_path / "open.stl"
    mesh.write_stl(path, mesh.Mesh(m.vertices, m.faces[keep]))
    assert main(["slice", str(path), "-o", str(tmp_path / "o.gcode")]) == 2
    assert "open edges" in capsys.readouterr().err


def test_sections_are_simplified_within_the_resolution(tmp_path):
    """A round part's outline, cut from 512 facets, is simplified within ``resolution`` (0.0125 mm by
    default): a subset of its points, none of the exact outline farther than that from it, far fewer
    walls' lines in the G-code; resolution 0 keeps the exact section."""
    disc = shapely.Point(0, 0).buffer(10, quad_segs=128)
    part = mesh.place_on_bed(mesh.extrude_polygon(disc, 1.0), PRINTER.bed_size)
    exact = layers.cross_section(part, 0.5)
    got, walls = {}, {}
    for res in (0.0125, 0.0):
        sl = Slicer(part, PRINTER, PLA, SliceSettings(resolution=res), None, quiet=True)
        got[res] = next(iter(sl.sections()))
        out = tmp_path / f"r{res}.gcode"
        sl.write(str(out))
        walls[res] = sum(len(p) - 1 for f, p, _ in _runs(out)[1] if f.startswith("WALL"))
    assert got[0.0].equals_exact(shells.as_multipolygon(exact), 0.0)
    simple = got[0.0125]
    pts = shapely.get_coordinates(simple)
    assert len(pts) < shapely.get_num_coordinates(exact) / 3
    assert shapely.hausdorff_distance(simple.boundary, exact.boundary) <= 0.0125 + 1e-9
    assert shapely.distance(shapely.points(pts), exact.boundary).max() < 1e-9   # points of the outline
    assert walls[0.0125] < walls[0.0] / 3


def test_islands_thin_wall_tower_and_a_tilted_cube(tmp_path):
    # Two islands, a 0.6 mm wall (thinner than two perimeters), a tower whose roof is a top skin inside
    # the part; then a cube tilted on all axes (every layer a different polygon, nearly degenerate ones
    # at the tips, where shapely's overlay once returned hatch lines outside the region).
    poly = shapely.union_all([shapely.box(0, 0, 10, 10), shapely.box(15, 0, 25, 10), shapely.box(0, 12, 25, 12.6)])
    base = mesh.extrude_polygon(poly, 4)
    tower = mesh.box_mesh((4, 4, 4), origin=(3, 3, 4))
    m = mesh.repair(mesh.Mesh(np.vstack([base.vertices, tower.vertices]),
                              np.vstack([base.faces, tower.faces + len(base.vertices)])))
    placed, out, rep = _slice(m, tmp_path, make_foam("cone", {"label": "0.1"}))
    _check_part(placed, out, rep)
    tilted = mesh.transform(mesh.box_mesh((12, 12, 12)), rotate=(30, 20, 45))
    placed, out, rep = _slice(tilted, tmp_path, None, name="tilted.gcode")
    _check_part(placed, out, rep)


def test_a_plate_of_parts_works_out_each_islands_shells_and_sites_as_often_as_one_part(tmp_path, monkeypatch):
    """Nine boxes on the plate, nine islands a layer. Far apart, each island's perimeters and the foam's
    sites of its window are worked out as often as those of one box sliced alone (the caches keep
    every island of a layer, not the last few), and the G-code is the same as with nothing kept.
    Close together, the foam is evaluated once a layer over all nine (``Slicer.foam_walls``): its sites
    as often as one box's, and every wall inside its own island's sparse region."""
    import dataclasses

    from slicer import conefoam

    counts = {}
    for name, owner in (("island_perimeters", shells), ("_generate_sites", conefoam.ConeFoam)):
        real = getattr(owner, name)
        monkeypatch.setattr(owner, name, lambda *a, _f=real, _n=name, **k: counts.__setitem__(_n, counts.get(_n, 0) + 1)
                            or _f(*a, **k))

    def plate(gap):
        boxes = [mesh.box_mesh((8, 8, 2), origin=(gap * i, gap * j, 0)) for i in range(3) for j in range(3)]
        return mesh.Mesh(np.vstack([b.vertices for b in boxes]), np.vstack([b.faces + 8 * k for k, b in enumerate(boxes)]))

    mat = dataclasses.replace(PLA, min_layer_time=0)

    def sliced(part, name):
        counts.clear()
        placed = mesh.place_on_bed(part, PRINTER.bed_size)
        slicer = Slicer(placed, PRINTER, mat, SliceSettings(), make_foam("cone", {"label": "0.1", "cell": "3"}),
                        quiet=True)
        regions = []
        walls = slicer.foam_walls
        monkeypatch.setattr(slicer, "foam_walls", lambda z, rs: regions.append(rs) or walls(z, rs))
        slicer.write(str(tmp_path / name))
        return dict(counts), regions, slicer

    one, _, _ = sliced(mesh.box_mesh((8, 8, 2)), "one.gcode")
    assert one["island_perimeters"] < 10 and one["_generate_sites"] < 10                  # of 10 layers
    far, _, _ = sliced(plate(40), "far.gcode")
    assert far == {k: 9 * v for k, v in one.items()}
    near, regions, slicer = sliced(plate(12), "near.gcode")
    assert near == {"island_perimeters": 9 * one["island_perimeters"], "_generate_sites": one["_generate_sites"]}
    # Each wall inside the sparse region (a bead's slack) of the island whose perimeters came just before.
    with open(tmp_path / "near.gcode") as fh:
        moves = [m for m in read_moves(fh) if hasattr(m, "x0") and m.e > m.e0]
    fills = 0
    for m in moves:
        zones = [shapely.buffer(r, slicer.width) for r in regions[m.layer]] if m.layer < len(regions) else []
        at = [k for k, z in enumerate(zones) if z.covers(shapely.LineString([(m.x0, m.y0), (m.x, m.y)]))]
        if m.feature.startswith("WALL"):
            island = [k for k, z in enumerate(zones) if shapely.dwithin(z, shapely.Point(m.x, m.y), 2.0)]
        elif m.feature == "FILL":
            assert at == island
            fills += 1
    assert fills > 100
    knearest = Slicer(mesh.place_on_bed(plate(12), PRINTER.bed_size), PRINTER, mat, SliceSettings(),
                      make_foam("knearest", {}), quiet=True)
    assert knearest.foam_walls(1.0, regions[3]) == [None] * 9     # its beams join the nodes of one region
    monkeypatch.setattr(conefoam, "SITE_CACHE", 0)          # nothing kept beyond the last two windows
    island = Slicer.island
    monkeypatch.setattr(Slicer, "island", lambda self, *a, keep=8: island(self, *a, keep=1))
    sliced(plate(40), "forgetful.gcode")
    assert (tmp_path / "forgetful.gcode").read_bytes() == (tmp_path / "far.gcode").read_bytes()


def test_knearest_foam_turning_fast_with_z_is_flagged(tmp_path):
    # seed 003 §5.4: a 2D foam extruded vertically stands on itself; a frame angle that turns 90 deg
    # over 2 mm leaves beams overhanging the layer below, which the slicer reports.
    from slicer.fields import parse_field_arg
    from slicer.slicejob import summary

    m = mesh.box_mesh((16, 16, 2.4))
    flds = dict([parse_field_arg("angle=linear from=0,0,0 to=0,0,2.4 values=0,90")])
    turning = make_foam("knearest", {"cell": "3", "stretch": "4"}, flds)
    _, _, rep = _slice(m, tmp_path, turning, bottom_layers=1, top_layers=1, name="turn.gcode")
    assert rep.unsupported_layers and rep.unsupported_mm > 0
    assert "overhang the layer below" in summary(rep, "turn.gcode")
    _, _, rep = _slice(m, tmp_path, make_foam("knearest", {"cell": "3", "stretch": "4"}), bottom_layers=1,
                       top_layers=1, name="still.gcode")
    assert not rep.unsupported_layers


@pytest.mark.parametrize("foam", ["cone", "knearest"])
def test_infill_density_sets_the_foam_cell(tmp_path, foam, capsys):
    # --infill-density means the same for the foam as for rectilinear infill: about as much filament.
    m = mesh.box_mesh((30, 30, 3))
    path = tmp_path / "box.stl"
    mesh.write_stl(path, m)
    fill = {}
    for name, opts in (("rect", ["--foam", "none"]),
                       ("foam", ["--foam", foam] + (["--label", "0.1"] if foam == "cone" else []))):
        out = tmp_path / f"{name}.gcode"
        assert main(["slice", str(path), "-o", str(out), "--infill-density", "0.25", "--bottom-layers", "1",
                     "--top-layers", "1", *opts]) == 0
        fill[name] = sum(e for r in _runs(out).values() for f, _, e in r if f == "FILL")
    assert fill["foam"] == pytest.approx(fill["rect"], rel=0.2)
    assert "for 25% sparse infill" in capsys.readouterr().err


def test_brim_touches_the_part_and_the_skirt_keeps_its_distance(tmp_path):
    placed, out, rep = _slice(mesh.box_mesh((10, 10, 0.6)), tmp_path, None, brim_width=2.0, skirt_distance=3.0)
    outline = shells.elephant_foot(layers.cross_section(placed, 0.1), PRINTER.elephant_foot_compensation)
    loops = [p for f, p, _ in _runs(out)[0] if f == "SKIRT"]
    dist = sorted(round(float(shapely.distance(outline.boundary, shapely.Point(p[0]))), 2) for p in loops)
    # brim loops at w/2, w/2 + s, ... (s = bead spacing) up to 2 mm; the skirt 3 mm beyond the brim
    assert dist[0] == pytest.approx(0.225, abs=0.01)
    assert len(dist) >= 5 and dist[-1] == pytest.approx(2.0 + 3.0 + 0.225, abs=0.05)


def _travels(path):
    """Per layer: (from (2,), to (2,), retracted before it) of every travel move."""
    out: dict[int, list] = {}
    retracted = False
    for mv, moved in _motions(path):
        if mv.e < mv.e0 - 1e-9 and not moved:
            retracted = True
        elif moved and mv.e <= mv.e0 + 1e-9 and mv.layer >= 0:
            out.setdefault(mv.layer, []).append((np.array([mv.x0, mv.y0]), np.array([mv.x, mv.y]), retracted))
        elif mv.e > mv.e0 + 1e-9:
            retracted = False
    return out


def test_travel_combs_around_the_hole_instead_of_retracting(tmp_path):
    """The demo part's hole, with foam on both sides of it: travels that would cross it go around it
    inside the part, unretracted (the planner's combing); every unretracted travel between two points
    of the part longer than a hop stays inside the layer."""
    foam = make_foam("cone", {"cell": "4", "label": "0.2"})
    placed, out, rep = _slice(mesh.demo_mesh(), tmp_path, foam, infill_density=0.3)
    assert rep.combed > 0
    hop = PRINTER.retract_min_travel
    for i, trav in _travels(out).items():
        z, h = rep.layer_heights[i]
        sec = layers.cross_section(placed, z - h / 2).buffer(0.01)
        shapely.prepare(sec)
        for a, b, retracted in trav:
            ends_on_part = sec.covers(shapely.points(a)) and sec.covers(shapely.points(b))
            if ends_on_part and not retracted and np.hypot(*(b - a)) > hop:
                assert sec.covers(shapely.LineString([a, b])), (i, a, b)
    # The same part without combing (max_unretracted 0: every travel off the part retracts) retracts more.
    _, _, plain = _slice(mesh.demo_mesh(), tmp_path, foam, name="plain.gcode", infill_density=0.3,
                         max_unretracted=0.0)
    assert plain.combed == 0 and plain.retractions > rep.retractions


def _gap_runs(path):
    """Per layer: (polyline, filament) of each GAP-FILL extrusion."""
    return {k: [(p, e) for f, p, e in v if f == "GAP-FILL"] for k, v in _runs(path).items()}


def test_walls_thinner_than_two_beads_get_gap_fill(tmp_path):
    """A block with a 0.35 mm and a 0.6 mm fin (no room for a perimeter loop) and a 1.2 mm one (a loop):
    the thin fins are printed as single beads along their middle, as wide as the fin, inside it; the
    1.2 mm fin's loop leaves a 0.3 mm strip inside, too narrow for infill, which gets one too."""
    fins = {"thin": shapely.box(10, 4.7, 25, 5.3), "thinner": shapely.box(0, 10, 0.35, 20)}
    poly = shapely.union_all([shapely.box(0, 0, 10, 10), *fins.values(), shapely.box(5, 10, 6.2, 20)])
    m = mesh.extrude_polygon(poly, 2.0)
    placed, out, rep = _slice(m, tmp_path)
    dx, dy = (placed.bounds[0] - m.bounds[0])[:2]
    h = rep.layer_heights[5][1]
    fil_area = math.pi * PRINTER.filament_diameter ** 2 / 4
    gaps = _gap_runs(out)[5]
    assert gaps
    for name, fin in fins.items():
        fin = shapely.affinity.translate(fin, dx, dy)
        mine = [(p, e) for p, e in gaps if fin.buffer(0.01).covers(shapely.LineString(p))]
        assert mine, name
        length = sum(float(np.hypot(*np.diff(p, axis=0).T).sum()) for p, _ in mine)
        long_side = max(fin.bounds[2] - fin.bounds[0], fin.bounds[3] - fin.bounds[1])
        short_side = min(fin.bounds[2] - fin.bounds[0], fin.bounds[3] - fin.bounds[1])
        # Ends half a fin width in from its tip (and from the block's outer wall at its root).
        assert length == pytest.approx(long_side - short_side, abs=0.3), name
        # The bead is as wide as the fin: its filament is the stadium of that width over its length.
        fil = sum(e for _, e in mine)
        assert fil == pytest.approx(length * bead_area(short_side, h) / fil_area * PLA.extrusion_multiplier,
                                    rel=0.05), name
    loop_fin = shapely.affinity.translate(shapely.box(5, 9.9, 6.2, 20), dx, dy)
    inside = [p for p, _ in gaps if loop_fin.covers(shapely.LineString(p))]
    assert inside and all(np.allclose(p[:, 0], 5.6 + dx, atol=0.02) for p in inside)
    # Without gap fill the thin fins are not printed at all (no room for a loop).
    _, plain, rep2 = _slice(m, tmp_path, name="nogap.gcode", gap_fill=False)
    assert not _gap_runs(plain).get(5) and rep2.length_by_feature.get("GAP-FILL", 0) == 0


def _extrusion_feeds(path):
    """Per layer, the feedrate (mm/min) of each extruding move, and the travels' feedrates."""
    feeds, travels = {}, []
    for mv, moved in _motions(path):
        if mv.layer < 0 or not moved:
            continue
        if mv.e > mv.e0 + 1e-9:
            feeds.setdefault(mv.layer, []).append(mv.f)
        else:
            travels.append(mv.f)
    return feeds, travels


@pytest.mark.parametrize("relative_e", [False, True])
def test_quick_layers_are_slowed_to_the_materials_min_layer_time(tmp_path, relative_e, monkeypatch):
    """PLA's min_layer_time (15 s): a 16 mm box's layers (about 11 s at full speed) are slowed until Marlin
    takes 15 s over each (estimated over the whole file, independently of the slicer's own per-layer
    estimates); only the extrusions' feedrates change: the same lines otherwise, travels as fast.
    With absolute E and with relative E (M83), which the per-layer estimates read as the file does.
    Each layer is estimated at full speed and once slowed: one round each."""
    import dataclasses
    import re

    estimated = []
    layer_seconds = Slicer._layer_seconds
    monkeypatch.setattr(Slicer, "_layer_seconds", lambda self, index, *a: estimated.append(index)
                        or layer_seconds(self, index, *a))

    # (the top surface at the skins' speed: at the MK3S's top_solid_infill_speed the last layer is slow enough)
    printer = dataclasses.replace(PRINTER, relative_e=relative_e, top_solid_infill_speed=0.0)
    placed = mesh.place_on_bed(mesh.box_mesh((16, 16, 2.4)), PRINTER.bed_size)
    foam = make_foam("cone", {"label": "0.1", "cell": "4"})
    files = {}
    for name, mat in (("slow", PLA), ("fast", dataclasses.replace(PLA, min_layer_time=0))):
        files[name] = tmp_path / f"{name}.gcode"
        # (without bridges: the top skin over the foam would be one, slow enough at the bridge speed)
        rep = Slicer(placed, printer, mat, SliceSettings(bottom_layers=1, top_layers=1, bridges=False), foam,
                     quiet=True).write(str(files[name]))
        assert rep.slowed_layers == (11 if name == "slow" else 0)          # all but the first, of 12
    assert sorted(estimated) == sorted(2 * list(range(1, 12)))
    assert PLA.min_layer_time == 15 and PLA.min_print_speed == 15
    with open(files["fast"]) as fh:
        fast = estimate(fh).per_layer_s
    with open(files["slow"]) as fh:
        slow = estimate(fh).per_layer_s
    assert fast[0] == slow[0] > 15                                      # the first layer is slow enough
    for a, b in zip(fast[1:-1], slow[1:-1]):    # (the last layer's time has the end G-code's moves too)
        assert a < 12 and 0.98 * 15 <= b <= 1.06 * 15
    assert "; foamslicer: slowed_layers = 11\n" in files["slow"].read_text()
    body = {k: re.sub(r" F\d+|^M73 .*\n", "", f.read_text().split(";LAYER:0", 1)[1], flags=re.M)
            for k, f in files.items()}
    assert body["slow"] == body["fast"]                 # (the M73 lines count down the slower layers)
    (f_fast, t_fast), (f_slow, t_slow) = _extrusion_feeds(files["fast"]), _extrusion_feeds(files["slow"])
    assert t_slow == t_fast
    for layer in f_fast:
        a, b = np.array(f_fast[layer]), np.array(f_slow[layer])
        assert (b <= a + 0.5).all() and (b >= np.minimum(a, 15 * 60) - 0.5).all()
        assert (b < a - 0.5).any() == (layer > 0)


def test_min_print_speed_is_the_floor_of_the_slowdown(tmp_path, monkeypatch):
    """A 6 mm box cannot take 15 s a layer at PLA's 15 mm/s floor: its extrusions go no slower than that
    (nor faster than their own speed), and the layers stay quicker than the target.  Written at the
    floor, a layer is not estimated again (it can get no slower)."""
    estimated = []
    layer_seconds = Slicer._layer_seconds
    monkeypatch.setattr(Slicer, "_layer_seconds", lambda self, index, *a: estimated.append(index)
                        or layer_seconds(self, index, *a))
    _, out, rep = _slice(mesh.box_mesh((6, 6, 1)), tmp_path, make_foam("cone", {"label": "0.1", "cell": "3"}))
    assert rep.slowed_layers == 5 and estimated == [0, 1, 2, 3, 4]          # once each, of 5
    feeds, _ = _extrusion_feeds(out)
    assert min(PRINTER.first_layer_speed, PRINTER.external_perimeter_speed) > 15       # every feature above it
    assert min(f for fs in feeds.values() for f in fs) >= 15 * 60 - 0.5
    assert max(f for layer, fs in feeds.items() if layer > 0 for f in fs) == pytest.approx(15 * 60, abs=1)
    with open(out) as fh:
        assert all(t < 15 for t in estimate(fh).per_layer_s[1:])


def test_layers_slower_than_min_layer_time_are_left_as_they_were(tmp_path):
    """A 60 mm plate's layers take longer than 15 s: the file is the one written without slowdown (but for
    the setting in its header)."""
    import dataclasses

    placed = mesh.place_on_bed(mesh.box_mesh((60, 60, 0.6)), PRINTER.bed_size)
    outs = []
    for mat in (PLA, dataclasses.replace(PLA, min_layer_time=0)):
        outs.append(tmp_path / f"{len(outs)}.gcode")
        assert Slicer(placed, PRINTER, mat, SliceSettings(), None, quiet=True).write(str(outs[-1])).slowed_layers == 0
    texts = [o.read_text() for o in outs]
    assert "; foamslicer: min_layer_time = 15\n" in texts[0] and "; foamslicer: slowed_layers = 0\n" in texts[0]
    assert texts[0].replace("min_layer_time = 15", "min_layer_time = 0") == texts[1]


def _arch():
    """A 30 x 15 x 10 mm arch: two 5 mm legs, a 20 mm opening 6 mm high under a 4 mm slab."""
    prof = shapely.Polygon([(0, 0), (5, 0), (5, 6), (25, 6), (25, 0), (30, 0), (30, 10), (0, 10)])
    return mesh.transform(mesh.extrude_polygon(prof, 15.0), rotate=(90, 0, 0))


def test_a_skin_over_air_is_bridged_from_leg_to_leg(tmp_path):
    """The first layer over the arch's opening is a bridge: round strands of the nozzle's diameter
    (filament per mm checked by _check_part), at the printer's bridge_speed, with the material's
    bridge fan, every strand across the opening from one leg to the other, and together they
    cover the opening; no layer below has one, and without bridges it is ordinary skin."""
    import dataclasses

    foam = make_foam("cone", {"label": "0.1", "cell": "4"})
    mat = dataclasses.replace(PLA, fan_speed=40.0)          # bridge_fan_speed 100
    placed = mesh.place_on_bed(_arch(), PRINTER.bed_size)
    out = tmp_path / "arch.gcode"
    rep = Slicer(placed, PRINTER, mat, SliceSettings(), foam, quiet=True).write(str(out))
    runs = _check_part(placed, out, rep)
    first = next(i for i, (z, h) in enumerate(rep.layer_heights) if z - h / 2 > 6.0)
    with_bridges = sorted(i for i, r in runs.items() if any(f == "BRIDGE" for f, _, _ in r))
    assert with_bridges[0] == first and first - 1 not in with_bridges
    assert rep.overhang_layers == []                 # a bridge from leg to leg: no support needed
    assert "; foamslicer: needs_support = no\n" in out.read_text()
    z, h = rep.layer_heights[first]
    sec = layers.cross_section(placed, z - h / 2)
    legs = layers.cross_section(placed, rep.layer_heights[first - 1][0] - h / 2)
    opening = sec.difference(legs)
    assert opening.area == pytest.approx(20 * 15, rel=0.02)
    strands = [p for f, p, _ in runs[first] if f == "BRIDGE"]
    held = legs.buffer(0.05)
    for p in strands:
        d = p[-1] - p[0]
        assert abs(d[1]) < 1e-3 * abs(d[0]) + 2e-3                      # along x: straight across the gap
        assert held.contains(shapely.Point(p[0])) and held.contains(shapely.Point(p[-1]))
    # The perimeters across the opening (front and back, two loops each) are overhangs: printed the
    # same way, and only over the opening.
    over = [p for f, p, _ in runs[first] if f == "OVERHANG"]
    assert len(over) == 4
    assert sum(float(np.hypot(*np.diff(p, axis=0).T).sum()) for p in over) == pytest.approx(4 * 20, rel=0.05)
    assert all(opening.buffer(0.45).contains(shapely.LineString(p)) for p in over)
    assert all(f != "OVERHANG" for i in runs if i != first for f, _, _ in runs[i])
    covered = shapely.union_all([shapely.LineString(p).buffer(0.25, cap_style="flat") for p in strands])
    inside = opening.intersection(sec.buffer(-2 * 0.45))           # inside the two perimeters
    assert covered.intersection(inside).area > 0.97 * inside.area
    text = "".join(ln for ln in out.read_text().splitlines(keepends=True) if not ln.startswith("M73 "))
    layer = text.split(f";LAYER:{first}\n", 1)[1].split(";LAYER:", 1)[0]
    before, bridge = layer.split(";TYPE:BRIDGE\n", 1)
    assert before.rstrip("\n").splitlines()[-1] == "M106 S255"           # the bridge fan, then back
    assert bridge.split(";TYPE:", 1)[0].rstrip("\n").splitlines()[-1] == "M106 S102"     # 40% after it
    feeds = {int(w[1:]) for ln in bridge.split(";TYPE:", 1)[0].splitlines() if ln.startswith("G1 X")
             for w in ln.split() if w.startswith("F")}
    assert feeds == {int(PRINTER.bridge_speed * 60)}
    plain = tmp_path / "plain.gcode"
    Slicer(placed, PRINTER, mat, SliceSettings(bridges=False), foam, quiet=True).write(str(plain))
    assert ";TYPE:BRIDGE" not in plain.read_text()


def test_each_feature_prints_at_the_profiles_acceleration(tmp_path):
    """The MK3S profile's accelerations per feature (PrusaSlicer's 0.20mm QUALITY @MK3): each layer
    writes M204 P at its first feature and wherever the acceleration changes, so every extrusion
    runs at 800 mm/s² on the first layer, then at 800 for walls and 1000 for skins, foam and
    bridges; the estimate takes them (the file without them is quicker). A profile that sets none
    writes no M204 in its layers."""
    import dataclasses

    foam = make_foam("cone", {"label": "0.1", "cell": "4"})
    placed = mesh.place_on_bed(_arch(), PRINTER.bed_size)
    out = tmp_path / "arch.gcode"
    Slicer(placed, PRINTER, PLA, SliceSettings(), foam, quiet=True).write(str(out))
    want = {"WALL-OUTER": 800, "WALL-INNER": 800, "GAP-FILL": 800, "SKIN": 1000, "FILL": 1000,
            "BRIDGE": 1000, "OVERHANG": 1000}
    layer, accel, feature, seen = None, None, None, set()
    body = out.read_text().split(";LAYER:0\n", 1)[1].split(";TYPE:CUSTOM", 1)[0]
    for ln in (";LAYER:0\n" + body).splitlines():
        if ln.startswith(";LAYER:"):
            layer, accel = int(ln[7:]), None
        elif ln.startswith("M204"):
            assert ln.startswith("M204 P") and float(ln[6:]) != accel, ln       # only where it changes
            accel = float(ln[6:])
        elif ln.startswith(";TYPE:"):
            feature = ln[6:]
        elif ln.startswith(("G1 ", "G2 ", "G3 ")) and " E" in ln and (" X" in ln or " Y" in ln):
            if feature == "SKIRT":
                assert accel == 800
                continue
            assert accel == (800 if layer == 0 else want[feature]), (layer, feature, accel)
            seen.add(feature)
    assert {"WALL-OUTER", "WALL-INNER", "SKIN", "FILL", "BRIDGE"} <= seen
    with open(out) as fh:
        with_them = estimate(fh).total_s
    without = [ln for ln in out.read_text().splitlines() if not (ln.startswith("M204 P") and ln.count(" ") == 1)]
    assert estimate(without).total_s < with_them
    plain = dataclasses.replace(PRINTER, perimeter_acceleration=0.0, infill_acceleration=0.0,
                                bridge_acceleration=0.0, first_layer_acceleration=0.0)
    Slicer(placed, plain, PLA, SliceSettings(), foam, quiet=True).write(str(out))
    assert out.read_text().count("M204") == 1                          # the machine limits' line alone


def test_the_first_layer_is_shrunk_by_the_elephant_foot_compensation(tmp_path):
    """The MK3S profile's 0.2 mm (PrusaSlicer's): the first layer's outer wall runs 0.2 mm inside the
    second's all round, and every extrusion of it inside the shrunk section (_check_part); a
    printer without it prints the two alike."""
    import dataclasses

    for printer, d in ((PRINTER, 0.2), (dataclasses.replace(PRINTER, elephant_foot_compensation=0.0), 0.0)):
        placed = mesh.place_on_bed(mesh.box_mesh((20, 16, 2)), printer.bed_size)
        out = tmp_path / f"efc{d}.gcode"
        rep = Slicer(placed, printer, PLA, SliceSettings(), None, quiet=True).write(str(out))
        runs = _check_part(placed, out, rep)
        box = {i: shapely.MultiPoint(np.vstack([p for f, p, _ in runs[i] if f == "WALL-OUTER"])).bounds
               for i in (0, 1)}
        lo0, lo1 = np.array(box[0][:2]), np.array(box[1][:2])
        hi0, hi1 = np.array(box[0][2:]), np.array(box[1][2:])
        assert lo0 - lo1 == pytest.approx([d, d], abs=1e-3) and hi1 - hi0 == pytest.approx([d, d], abs=1e-3)


def test_the_top_surface_is_printed_at_the_top_solid_infill_speed(tmp_path):
    """A step (a 20 mm block 2 mm high, a 10 mm block on half of it up to 4 mm), MK3S (top solid
    infill 40 mm/s, solid 80, PrusaSlicer's): on the layer under the step's surface, the skin over
    which nothing lies (the free half) runs at 40, the skin under the upper block at 80; the last
    layer's skin at 40 all over; without the key the skin runs at 80 everywhere. Written ;TYPE:SKIN
    all the same."""
    import dataclasses

    mat = dataclasses.replace(PLA, min_layer_time=0.0)
    step = _profile_part(shapely.Polygon([(0, 0), (20, 0), (20, 2), (10, 2), (10, 4), (0, 4)]))
    placed = mesh.place_on_bed(step, PRINTER.bed_size)
    x_step = placed.bounds[0][0] + 10.0
    for printer, top in ((PRINTER, 40.0), (dataclasses.replace(PRINTER, top_solid_infill_speed=0.0), 80.0)):
        out = tmp_path / f"step{top:g}.gcode"
        rep = Slicer(placed, printer, mat, SliceSettings(), None, quiet=True).write(str(out))
        surface = next(i for i, (z, h) in enumerate(rep.layer_heights) if z > 2.0) - 1
        last = rep.layers - 1
        feeds: dict = {}                  # (layer, speed) -> x of the skin's segments' middles
        for mv, moved in _motions(out):
            if mv.feature == "SKIN" and moved and mv.e > mv.e0 and mv.layer in (surface, last):
                feeds.setdefault((mv.layer, round(mv.f / 60)), []).append((mv.x + mv.x0) / 2)
        assert ";TYPE:SKIN-TOP" not in out.read_text()
        assert {v for ly, v in feeds if ly == last} == {top}
        assert {v for ly, v in feeds if ly == surface} == ({40.0, 80.0} if top == 40 else {80.0})
        if top == 40:
            assert min(feeds[surface, 40.0]) > x_step - 0.5 and max(feeds[surface, 80.0]) < x_step + 0.5


def _profile_part(outline, depth=10.0):
    """A part of a side profile (x, z) drawn in ``outline``, ``depth`` mm deep in y."""
    return mesh.transform(mesh.extrude_polygon(outline, depth), rotate=(90, 0, 0))


@pytest.mark.parametrize("bridges", [True, False])
def test_a_ledge_held_on_one_side_needs_support_and_the_slice_says_so(tmp_path, capsys, bridges):
    """A T: a 10 mm stem under a 30 mm slab. The slab's first layer reaches 10 mm beyond the stem on
    both sides with nothing to bridge to: that layer, and only it, needs support (with bridges or
    without), and the slice's summary warns of it and goes on; the G-code is written."""
    tee = shapely.union(shapely.box(10, 0, 20, 10), shapely.box(0, 10, 30, 14))
    placed, out, rep = _slice(_profile_part(tee), tmp_path, None, bridges=bridges)
    first = next(i for i, (z, h) in enumerate(rep.layer_heights) if z - h / 2 > 10.0)
    assert rep.overhang_layers == [first] and rep.floating_layers == []
    step = rep.layer_heights[first][1] + 0.025           # h / tan 45 degrees, and twice the resolution
    assert rep.overhang_mm2 == pytest.approx(2 * (10 - step) * 10, rel=0.01)
    assert rep.overhang_reach == pytest.approx(10.0, abs=0.02)
    assert "; foamslicer: needs_support = 1 layer from z 10.20 mm, 196 mm2\n" in out.read_text()
    stl = tmp_path / "tee.stl"
    mesh.write_stl(stl, _profile_part(tee))
    assert main(["slice", str(stl), "-o", str(tmp_path / "cli.gcode"), "--foam", "none"]) == 0
    err = capsys.readouterr().err
    assert f"warning: 1 layer overhangs the layer below flatter than min_wall_slope 45° " \
           f"with nothing to bridge to (first: layer {first}, z {rep.layer_heights[first][0]:.2f} mm; " in err
    assert "needs support, which foamslicer does not print" in err
    assert main(["slice", str(stl), "-o", str(tmp_path / "q.gcode"), "--foam", "none", "-q"]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("slope", [60.0, 35.0, 20.0])
def test_a_wall_flatter_than_min_wall_slope_needs_support(tmp_path, slope):
    """A block whose side leans out at ``slope`` degrees from the horizontal for 6 mm: flatter than the
    profiles' min_wall_slope (45, PLA's), every layer of the leaning side needs support, each by the
    rise over tan(slope); steeper, none does; a material that prints flatter walls (min_wall_slope 15)
    takes any of them."""
    import dataclasses

    lean = 6.0 / math.tan(math.radians(slope))
    part = mesh.place_on_bed(_profile_part(shapely.Polygon([(0, 0), (10, 0), (10 + lean, 6), (0, 6)])),
                             PRINTER.bed_size)
    rep = Slicer(part, PRINTER, PLA, SliceSettings(), None, quiet=True).write(str(tmp_path / "lean.gcode"))
    if slope > 45:
        assert rep.overhang_layers == []
    else:
        assert rep.overhang_layers == list(range(1, rep.layers))
        assert rep.overhang_reach == pytest.approx(0.2 / math.tan(math.radians(slope)), rel=0.1)
    flat = dataclasses.replace(PRINTER, min_wall_slope=15.0)
    rep = Slicer(part, flat, dataclasses.replace(PLA, min_wall_slope=15.0), SliceSettings(), None,
                 quiet=True).write(str(tmp_path / "flat.gcode"))
    assert rep.overhang_layers == []


def test_an_island_that_starts_in_mid_air_is_named(tmp_path):
    """A 10 mm cube and, beside it, a 5 mm block from z = 5 to 8 touching nothing below: the block's
    first layer needs support and starts in mid-air; the layers above it rest on it."""
    cube, block = mesh.box_mesh((10, 10, 10)), mesh.box_mesh((5, 5, 3), origin=(20, 0, 5))
    both = mesh.Mesh(np.vstack([cube.vertices, block.vertices]),
                     np.vstack([cube.faces, np.asarray(block.faces) + len(cube.vertices)]))
    placed, out, rep = _slice(both, tmp_path)
    first = next(i for i, (z, h) in enumerate(rep.layer_heights) if z - h / 2 > 5.0)
    assert rep.overhang_layers == [first] and rep.floating_layers == [first]
    assert rep.overhang_mm2 == pytest.approx(25.0, rel=1e-3)


def test_the_first_skin_over_the_foam_is_a_bridge(tmp_path):
    """The foam's cells are open where its region ends: the first top layer over it is bridged (in
    the layer's own skin direction), the top layers above it and the bottom layers are not."""
    foam = make_foam("cone", {"label": "0.1", "cell": "4"})
    placed, out, rep = _slice(mesh.box_mesh((20, 20, 5)), tmp_path, foam)
    runs = _check_part(placed, out, rep)
    n = rep.layers
    kinds = {i: {f for f, _, _ in r} for i, r in runs.items()}
    assert "BRIDGE" in kinds[n - 4] and "FILL" in kinds[n - 5]
    assert all("BRIDGE" not in kinds[i] for i in range(n) if i != n - 4)
    strands = [p for f, p, _ in runs[n - 4] if f == "BRIDGE"]
    angles = {round(math.degrees(math.atan2(*(p[-1] - p[0])[::-1])) % 180) for p in strands}
    assert angles == {(45 + 90 * ((n - 4) % 2)) % 180}


def _thumbnails(text: str) -> list[tuple[str, str]]:
    """(``WxH N`` of each ``; thumbnail begin`` line, its base64 text) in a G-code file's text."""
    out, cur = [], None
    for ln in text.splitlines():
        if ln.startswith("; thumbnail begin "):
            cur = [ln[len("; thumbnail begin "):], []]
        elif ln.startswith("; thumbnail end"):
            out.append((cur[0], "".join(cur[1])))
            cur = None
        elif cur is not None:
            assert ln.startswith("; ") and len(ln) <= 80
            cur[1].append(ln[2:])
    return out


def test_the_header_carries_a_picture_of_the_part(tmp_path):
    """PrusaSlicer's thumbnail block: its size and base64 length on the begin line, a PNG of that
    size that shows the part: opaque where it is (filling the picture to within its margin, the top
    face in the part's colour), transparent around it and through the demo part's hole."""
    import base64
    import dataclasses
    import io

    from slicer import thumbnail

    placed = mesh.place_on_bed(mesh.demo_mesh(), PRINTER.bed_size)
    out = tmp_path / "demo.gcode"
    Slicer(placed, PRINTER, PLA, SliceSettings(), None, quiet=True).write(str(out))
    text = out.read_text()
    (head, data), = _thumbnails(text)
    assert head == f"160x120 {len(data)}" and PRINTER.thumbnails == ((160, 120),)
    assert text.index("; thumbnail begin") < text.index(";LAYER:0")
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGBA"))
    assert img.shape == (120, 160, 4)
    alpha = img[:, :, 3] > 0
    rows, cols = np.flatnonzero(alpha.any(axis=1)), np.flatnonzero(alpha.any(axis=0))
    assert (cols[-1] - cols[0] + 1) >= 0.85 * 160 or (rows[-1] - rows[0] + 1) >= 0.85 * 120
    assert not alpha[0, 0] and not alpha[-1, -1] and not alpha[0, -1] and not alpha[-1, 0]
    assert (img[alpha][:, :3] == thumbnail.FACE).all(axis=1).sum() > 0.2 * alpha.sum()     # the top face
    # The hole goes through: transparent pixels inside the part's silhouette.
    inside = np.zeros_like(alpha)
    for r in range(120):
        c = np.flatnonzero(alpha[r])
        if len(c):
            inside[r, c[0]:c[-1] + 1] = True
    assert (inside & ~alpha).sum() > 50
    for sizes, count in (((), 0), (((16, 16), (220, 124)), 2)):
        other = tmp_path / f"t{count}.gcode"
        Slicer(placed, dataclasses.replace(PRINTER, thumbnails=sizes), PLA, SliceSettings(), None,
               quiet=True).write(str(other))
        got = _thumbnails(other.read_text())
        assert [h.split()[0] for h, _ in got] == [f"{w}x{h}" for w, h in sizes]


def test_thumbnail_sizes_are_read_as_prusaslicer_writes_them():
    assert profiles.thumbnail_sizes("160x120") == ((160, 120),)
    assert profiles.thumbnail_sizes(" 16x16, 220X124 ") == ((16, 16), (220, 124))
    assert profiles.thumbnail_sizes("") == ()
    for bad in ("160", "160x", "x120", "8x8", "1000x100", "160x120x3", "a x b"):
        assert profiles.thumbnail_sizes(bad) is None, bad


@pytest.mark.parametrize("foam", ["cone", "none"])
def test_zero_infill_is_a_hollow_part_with_a_bridged_top(tmp_path, capsys, foam):
    """``--infill-density 0`` (PrusaSlicer's 0%): walls and skins only, no sparse infill and no foam;
    the first top layer bridges the hollow inside; above 1 is refused in one line."""
    out = tmp_path / "hollow.gcode"
    assert main(["slice", "-o", str(out), "--foam", foam, "--infill-density", "0", "--printer", "prusa-mk3s"]) == 0
    err = capsys.readouterr().err
    assert "0% infill: no sparse infill, no foam" in err
    text = out.read_text()
    assert ";TYPE:FILL" not in text and "; foamslicer: foam = none" in text
    assert "; foamslicer: infill_density = 0.0" in text
    placed = mesh.place_on_bed(mesh.demo_mesh(), PRINTER.bed_size)
    n = int(next(ln.split(" = ")[1] for ln in text.splitlines() if ln.startswith("; foamslicer: layers = ")))
    runs = _runs(out)
    first_top = n - SliceSettings().top_layers
    assert "BRIDGE" in {f for f, _, _ in runs[first_top]}
    assert all("BRIDGE" not in {f for f, _, _ in runs[i]} for i in range(n) if i != first_top)
    # The bridge spans the inside: its strands cover most of the top layer's skin.
    z, h = n * 0.2, 0.2
    sec = layers.cross_section(placed, z - 4 * 0.2 + h / 2)
    strands = [p for f, p, _ in runs[first_top] if f == "BRIDGE"]
    covered = shapely.union_all([shapely.LineString(p).buffer(0.25, cap_style="flat") for p in strands])
    assert covered.area > 0.8 * sec.buffer(-1.0).area
    assert main(["slice", "-o", str(out), "--infill-density", "1.5", "--quiet"]) == 2
    assert "--infill-density 1.5 is out of range" in capsys.readouterr().err


@settings(max_examples=12, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(base=st.floats(4, 12), left=st.floats(0, 8), right=st.floats(0, 8), depth=st.floats(4, 12),
       low=st.floats(1.0, 3.0), slab=st.floats(1.2, 2.4), turn=st.floats(0, 90))
def test_overhangs_of_any_shape_bridge_inside_the_part(tmp_path, base, left, right, depth, low, slab, turn):
    """A block with a slab on top that overhangs it by ``left`` and ``right`` mm, turned about z:
    every extrusion stays inside its layer's cross-section with the flow of its kind (_check_part:
    round strands for bridges); a layer has bridges only where its section reaches beyond the layer
    below's or its skin lies over the sparse infill; where the slab overhangs by 2 mm or more, its
    first layer bridges; where it overhangs by more than half a millimetre, that layer alone needs
    support, and by less than the 0.2 mm a layer may step out, none does."""
    prof = shapely.union(shapely.box(0, 0, base, low), shapely.box(-left, low, base + right, low + slab))
    m = mesh.transform(mesh.extrude_polygon(prof, depth), rotate=(90, 0, turn))
    placed = mesh.place_on_bed(m, PRINTER.bed_size)
    out = tmp_path / "overhang.gcode"
    rep = Slicer(placed, PRINTER, PLA, SliceSettings(top_layers=2, bottom_layers=2), None,
                 quiet=True).write(str(out))
    runs = _check_part(placed, out, rep)
    over = [i for i, (z, h) in enumerate(rep.layer_heights) if i > 0 and z - h / 2 > low
            and rep.layer_heights[i - 1][0] - rep.layer_heights[i - 1][1] / 2 < low]
    for i, r in runs.items():
        if any(f == "BRIDGE" for f, _, _ in r):
            z, h = rep.layer_heights[i]
            sec = layers.cross_section(placed, z - h / 2)
            below = layers.cross_section(placed, rep.layer_heights[i - 1][0] - rep.layer_heights[i - 1][1] / 2)
            assert i in over or sec.difference(below).area > 0.5 or i >= rep.layers - 2, i
    if max(left, right) >= 2.0 and over:
        assert any(f == "BRIDGE" for f, _, _ in runs[over[0]])
    # A ledge held on one side only: past h / tan(45) it needs support, at the slab's first layer alone.
    if max(left, right) > 0.5:
        first = next(i for i, (z, h) in enumerate(rep.layer_heights)
                     if layers.cross_section(placed, z - h / 2).area > base * depth + 0.25 * depth)
        assert rep.overhang_layers == [first] and rep.floating_layers == []
    elif max(left, right) < 0.2:
        assert rep.overhang_layers == []


def test_cooling_slows_a_quick_layer_but_not_its_bridges(tmp_path):
    """A small arch's layer over its opening is quicker than PLA's 15 s: its walls and skins are
    slowed, its bridge strands and overhangs keep the bridge speed (strands in the air; PrusaSlicer's
    cooling leaves them alone too)."""
    import dataclasses

    foam = make_foam("cone", {"label": "0.1", "cell": "3"})
    placed = mesh.place_on_bed(mesh.transform(_arch(), scale=0.5), PRINTER.bed_size)
    out = tmp_path / "small-arch.gcode"
    rep = Slicer(placed, PRINTER, PLA, SliceSettings(), foam, quiet=True).write(str(out))
    first = next(i for i, (z, h) in enumerate(rep.layer_heights) if z - h / 2 > 3.0)
    text = "".join(ln for ln in out.read_text().splitlines(keepends=True) if not ln.startswith("M73 "))
    layer = text.split(f";LAYER:{first}\n", 1)[1].split(";LAYER:", 1)[0]
    feeds: dict[str, set] = {}
    feature = None
    for ln in layer.splitlines():
        if ln.startswith(";TYPE:"):
            feature = ln[6:]
        elif ln.startswith("G1 X") and " E" in ln and " F" in ln:
            feeds.setdefault(feature, set()).add(int(ln.rsplit(" F", 1)[1]))
    bridge = int(PRINTER.bridge_speed * 60)
    assert feeds["BRIDGE"] == {bridge} and feeds["OVERHANG"] == {bridge}
    # Everything else slowed, here down to PLA's floor (15 mm/s), and the layer no quicker for it.
    assert {f: max(v) for f, v in feeds.items() if f not in ("BRIDGE", "OVERHANG")} == \
        {f: int(PLA.min_print_speed * 60) for f in ("WALL-INNER", "WALL-OUTER", "SKIN", "FILL")}
    fast = tmp_path / "fast.gcode"
    Slicer(placed, PRINTER, dataclasses.replace(PLA, min_layer_time=0), SliceSettings(), foam,
           quiet=True).write(str(fast))
    with open(out) as fh, open(fast) as fh2:
        assert estimate(fh).per_layer_s[first] > 1.1 * estimate(fh2).per_layer_s[first]


def _start_lines(path) -> list[str]:
    """The lines of a G-code file before its first layer, comments dropped."""
    text = open(path).read().split(";LAYER:0\n")[0]
    return [ln.split(";")[0].strip() for ln in text.splitlines() if ln.split(";")[0].strip()]


@pytest.mark.parametrize("start, bed, want", [
    ("G28\nG1 Z5 F600", 60, ["M190 S60", "M104 S215", "G28", "G1 Z5 F600", "M109 S215"]),
    ("G28\n{purge}", 60, ["M190 S60", "M109 S215", "G28"]),            # it extrudes: hot before it
    ("M140 S{first_layer_bed_temperature}\nG28", 60, ["M104 S215", "M140 S60", "G28", "M109 S215"]),
    ("M109 S{first_layer_nozzle_temperature}\nG28", 60, ["M190 S60", "M109 S215", "G28"]),
    ("G28", 0, ["M104 S215", "G28", "M109 S215"]),                      # no heated bed: no bed line
])
def test_a_start_template_that_does_not_heat_gets_the_first_layers_temperatures(tmp_path, start, bed, want):
    """A printer's own start template without M140/M190 gets M190 S<first layer bed> before it, one
    without M104/M109 M104 S<first layer nozzle> before it and M109 after it (PrusaSlicer's
    autoemit_temperature_commands), or M109 before it where it extrudes (its purge line laid hot);
    a bed of 0 gets none (once: no heating at all, layer 0 printed cold). The default template
    heats by itself and gets nothing more."""
    import dataclasses

    printer = dataclasses.replace(profiles.load_printer("generic-marlin"), start_gcode=start)
    pla = dataclasses.replace(PLA, first_layer_nozzle_temperature=215, bed_temperature=bed)
    part = mesh.place_on_bed(mesh.box_mesh((10, 10, 1)), printer.bed_size)
    out = tmp_path / "t.gcode"
    Slicer(part, printer, pla, SliceSettings(), None, quiet=True).write(str(out))
    lines = _start_lines(out)
    heat = [ln for ln in lines if ln.split()[0] in ("M104", "M109", "M140", "M190")]
    body = [ln for ln in lines if ln in want]
    assert body == want and heat == [ln for ln in want if ln.startswith("M")]
    Slicer(part, profiles.load_printer("generic-marlin"), pla, SliceSettings(), None, quiet=True).write(str(out))
    heat = [ln for ln in _start_lines(out) if ln.split()[0] in ("M104", "M109", "M140", "M190")]
    assert heat == (["M140 S60", "M104 S215", "M190 S60", "M109 S215"] if bed else
                    ["M140 S0", "M104 S215", "M190 S0", "M109 S215"])


def _brim_beads(path, width):
    """The first layer's SKIRT extrusions, each as the bead it lays (a line buffered by width / 2)."""
    return [shapely.LineString(p).buffer(width / 2, quad_segs=4) for f, p, _ in _runs(path)[0] if f == "SKIRT"]


def test_the_brim_goes_around_the_outlines_never_into_a_hole(tmp_path):
    """A frame (a 20 mm hole) with a 4 mm box in the middle of its hole, a ring with a 4 mm hole, and
    a frame whose 16 mm box leaves 2 mm all round: the brim fills no hole (once it grew inwards from
    each hole's edge and filled the small ones: PrusaSlicer's brim_type = outer_only); the box in
    the big hole gets its own brim all round, the box in the narrow one what fits; no brim bead
    overlaps any island's first layer; the brim's bounds are the ones the bed check worked out."""
    w = 0.45
    frame = shapely.box(0, 0, 30, 30).difference(shapely.box(5, 5, 25, 25))
    parts = shapely.MultiPolygon([
        frame, shapely.box(13, 13, 17, 17),
        shapely.Point(45, 15).buffer(6, 32).difference(shapely.Point(45, 15).buffer(2, 32)),
        shapely.box(60, 0, 90, 30).difference(shapely.box(65, 5, 85, 25)), shapely.box(67, 7, 83, 23)])
    m = mesh.extrude_polygon(parts, 0.6)
    placed = mesh.place_on_bed(m, PRINTER.bed_size)
    out = tmp_path / "brim.gcode"
    slicer = Slicer(placed, PRINTER, PLA, SliceSettings(brim_width=3.0, skirt_loops=0), None, quiet=True)
    slicer.write(str(out))
    dx, dy = (placed.bounds[0] - m.bounds[0])[:2]
    section = shells.elephant_foot(layers.cross_section(placed, 0.1), PRINTER.elephant_foot_compensation)
    beads = _brim_beads(out, w)
    brim = shapely.union_all(beads)
    shift = lambda g: shapely.affinity.translate(g, dx, dy)        # noqa: E731
    # Beside the first layer, not on it (but for the sections' simplification, within 0.0125 mm).
    assert not brim.intersects(section.buffer(-0.02))
    # The ring's hole and the big hole away from its box: empty.
    assert not brim.intersects(shift(shapely.Point(45, 15).buffer(1.9)))
    big_hole = shift(shapely.box(5, 5, 25, 25))
    near_box = shift(shapely.box(13, 13, 17, 17).buffer(3.0 + w))
    assert brim.intersection(big_hole).difference(near_box).area < 1e-6
    # The box in the big hole: brim all round, 3 mm wide (loops every bead spacing, as on the bed).
    sp = shells.bead_spacing(w, 0.2)
    reach = w / 2 + (round(3.0 / sp) - 1) * sp + w / 2               # the outermost loop's outer edge
    box = next(p for p in section.geoms if p.within(big_hole))
    assert brim.intersection(near_box).area == pytest.approx(box.buffer(reach).difference(box).area, rel=0.03)
    # The box in the narrow hole: some brim, in the 2 mm between it and the frame.
    narrow = shift(shapely.box(65, 5, 85, 25).difference(shapely.box(67, 7, 83, 23)))
    assert brim.intersection(narrow).area > 0.5 * narrow.area
    # Outside: 3 mm of brim around each outline, within the footprint the bed check grew.
    x0, y0, x1, y1 = brim.bounds
    fx0, fy0, fx1, fy1 = slicer.footprint
    assert x0 >= fx0 - 1e-6 and y0 >= fy0 - 1e-6 and x1 <= fx1 + 1e-6 and y1 <= fy1 + 1e-6
    assert (x0, y0, x1, y1) == pytest.approx((fx0, fy0, fx1, fy1), abs=0.25)    # the first layer's shrink


def _bead_cover(path, layer, h, shrink=1.0):
    """Per feature, the area that layer ``layer``'s extrusions of it cover: each segment's bead, its
    width from its filament per mm (a stadium h high), times ``shrink``; the skirt left out."""
    fil_area = math.pi * PRINTER.filament_diameter ** 2 / 4
    beads: dict = {}
    for feat, pts, de in _runs(path, per_segment=True).get(layer, []):
        if feat == "SKIRT":
            continue
        d = np.hypot(*np.diff(pts, axis=0).T)
        area = de * fil_area / np.maximum(d, 1e-9) / PLA.extrusion_multiplier
        ws = (area - math.pi * h * h / 4) / h + h
        segs = shapely.linestrings(np.stack([pts[:-1], pts[1:]], axis=1))
        beads.setdefault(feat, []).extend(shapely.buffer(segs, ws / 2 * shrink, quad_segs=4))
    return {f: shapely.union_all(b) for f, b in beads.items()}


@pytest.mark.parametrize("inner", [6.5, 5.8])
def test_a_wall_too_thin_for_its_loops_and_infill_is_filled_between_them(tmp_path, inner):
    """A tube 16 mm across with a 1.5 mm wall: the second loop does not fit, and the 0.64 mm between
    the outer loops' beads got foam on sparse layers and skin dabs clipped to 0.29 mm on the others
    (40% and 18% of the wall left bare); a 2.2 mm wall, whose two loops a side leave 0.53 mm
    between them, got the same. Both get one bead of gap fill along the middle, as wide as what
    is left (PrusaSlicer's classic perimeters with gap fill), no infill nor skin: the wall covered
    within 1.5% on every layer, the gap fill beside the loops, not on them."""
    import dataclasses

    ring = shapely.Point(0, 0).buffer(8, 48).difference(shapely.Point(0, 0).buffer(inner, 48))
    m = mesh.extrude_polygon(ring, 3.0)
    placed = mesh.place_on_bed(m, PRINTER.bed_size)
    out = tmp_path / "tube.gcode"
    # Without the MK3S's elephant foot compensation, which leaves the first layer's wall 1.1 mm thick.
    rep = Slicer(placed, dataclasses.replace(PRINTER, elephant_foot_compensation=0.0), PLA,
                 SliceSettings(top_layers=3, bottom_layers=3), make_foam("cone", {"cell": "4", "label": "0.2"}),
                 quiet=True).write(str(out))
    _check_part(placed, out, rep)
    dx, dy = (placed.bounds[0] - m.bounds[0])[:2]
    for i in (0, 7, rep.layers - 1):
        z, h = rep.layer_heights[i]
        section = layers.cross_section(placed, z - h / 2)
        cover = _bead_cover(out, i, h)
        assert set(cover) <= {"WALL-OUTER", "WALL-INNER", "GAP-FILL"} and "GAP-FILL" in cover, (i, set(cover))
        assert section.difference(shapely.union_all(list(cover.values()))).area < 0.015 * section.area, i
        # Beside the loops, not on them: the beads, shrunk by 10% (beads touch as two loops do, their
        # round sides overlapping), do not overlap.
        thin = _bead_cover(out, i, h, shrink=0.9)
        walls = shapely.union_all([g for f, g in thin.items() if f != "GAP-FILL"])
        assert thin["GAP-FILL"].intersection(walls).area < 0.01 * thin["GAP-FILL"].area, i
        gap = shapely.union_all([shapely.LineString(p).buffer(0.05) for f, p, _ in _runs(out)[i] if f == "GAP-FILL"])
        mid = shapely.affinity.translate(shapely.Point(0, 0).buffer(8 - (8 - inner) / 2, 48).exterior, dx, dy)
        assert shapely.LineString(mid.coords).difference(gap).length < 0.05 * mid.length, i    # along the middle


def _first_layer_start(path):
    """Layer 0's moves up to its first extrusion along a path, but those of Z alone: [(kind, moved in
    x/y, de)], kind "travel", "extrude" or "e" (a retraction or a prime)."""
    out = []
    for mv, moved in _motions(path):
        if mv.layer != 0 or (not moved and mv.e == mv.e0):
            continue
        out.append(("travel" if moved and mv.e <= mv.e0 else "extrude" if moved else "e", moved, mv.e - mv.e0))
        if out[-1][0] == "extrude":
            return out
    return out


def test_the_first_layer_retracts_before_its_travel_from_the_start_template(tmp_path):
    """The generic printer's purge line ends at the bed's left edge, 100 mm from the part: the first
    layer retracts before it travels to the skirt, and primes as much before the skirt (once it went
    the whole way unretracted, oozing; PrusaSlicer retracts there too); so does a template that
    leaves the nozzle where it does not say (G28 alone); one that leaves it within
    retract_min_travel of the layer's first point does not retract, as any travel that short."""
    import dataclasses

    generic = profiles.load_printer("generic-marlin")
    part = mesh.place_on_bed(mesh.box_mesh((10, 10, 1)), generic.bed_size)
    out = tmp_path / "t.gcode"
    first = None
    for start, retracts in (("G28\n{purge}", True), ("G28", True), ("near", False)):
        if start == "near":
            start = f"G28\nG1 X{first[0] + 1.0:.3f} Y{first[1]:.3f} F6000"
        printer = dataclasses.replace(generic, start_gcode=start)
        Slicer(part, printer, PLA, SliceSettings(), None, quiet=True).write(str(out))
        steps = _first_layer_start(out)
        kinds = [k for k, _, _ in steps]
        assert kinds.count("travel") == 1 and kinds[-1] == "extrude", kinds
        if retracts:
            assert kinds == ["e", "travel", "e", "extrude"], kinds
            assert steps[0][2] == pytest.approx(-generic.retract_length) and steps[2][2] == pytest.approx(
                generic.retract_length)
        else:
            assert kinds == ["travel", "extrude"], kinds
        if first is None:
            first = next((mv.x, mv.y) for mv, moved in _motions(out) if mv.layer == 0 and moved)
    assert _travels(out)[0][0][2] is False


@pytest.mark.parametrize("relative_e", [False, True])
def test_the_headers_filament_is_every_extrusion_of_the_file(tmp_path, capsys, relative_e):
    """The header's filament (foamslicer's, PrusaSlicer's and Cura's lines, and its weight) counts the
    start template's purge line as well as the layers (once 18 mm short of `foamslicer estimate`'s,
    and of the sum of the file's E), in either E mode."""
    import dataclasses
    import json

    printer = dataclasses.replace(profiles.load_printer("generic-marlin"), relative_e=relative_e)
    part = mesh.place_on_bed(mesh.box_mesh((10, 10, 2)), printer.bed_size)
    out = tmp_path / "t.gcode"
    rep = Slicer(part, printer, PLA, SliceSettings(), None, quiet=True).write(str(out))
    fed = sum(mv.e - mv.e0 for mv, _ in _motions(out))
    purge = sum(mv.e - mv.e0 for mv, _ in _motions(out) if mv.layer < 0)
    assert purge == pytest.approx(18.0)
    header = {}
    for ln in out.read_text().splitlines()[:80]:
        for key in ("; filament used [mm] = ", ";Filament used: ", "; foamslicer: filament_mm = ",
                    "; filament used [g] = "):
            if ln.startswith(key):
                header[key] = float(ln[len(key):].rstrip("m"))
    capsys.readouterr()
    assert main(["estimate", str(out), "--json"]) == 0
    est = json.loads(capsys.readouterr().out)
    assert rep.filament_mm == pytest.approx(fed, abs=1e-3) == pytest.approx(est["filament_mm"], abs=1e-3)
    assert header["; filament used [mm] = "] == pytest.approx(est["filament_mm"], abs=0.006)
    assert header[";Filament used: "] == pytest.approx(est["filament_mm"] / 1000, abs=6e-6)
    assert header["; foamslicer: filament_mm = "] == pytest.approx(est["filament_mm"], abs=0.06)
    grams = est["filament_mm"] * math.pi * printer.filament_diameter ** 2 / 4 * PLA.density / 1000
    assert header["; filament used [g] = "] == pytest.approx(grams, abs=0.006)


@pytest.mark.parametrize("name", ["generic-marlin", "creality-ender3", "prusa-mk3s"])
def test_z_moves_are_no_faster_than_the_printers_max_z_feedrate(tmp_path, name):
    """The generic printer's z_speed (10 mm/s) is twice its M203 Z (5 mm/s), and its default templates
    lifted at 50 and 10 mm/s: every move of Z, layer changes, z-hops (the MK3S's) and the default
    templates' lifts and purge line, is at most max_feedrate z (which the firmware would cap it to
    anyway, against the estimate)."""
    import dataclasses

    printer = profiles.load_printer(name)
    if name == "generic-marlin":
        printer = dataclasses.replace(printer, z_hop=0.4)
    part = mesh.place_on_bed(mesh.box_mesh((10, 10, 1)), printer.bed_size)
    out = tmp_path / "t.gcode"
    Slicer(part, printer, PLA, SliceSettings(), None, quiet=True).write(str(out))
    feeds = [mv.f for mv, _ in _motions(out) if mv.kind in ("G0", "G1") and mv.z != mv.z0]
    assert len(feeds) > 6 and max(feeds) <= printer.max_feedrate[2] * 60
    assert max(feeds) == min(printer.z_speed, printer.max_feedrate[2]) * 60


def test_an_infill_density_too_low_for_any_cell_names_the_least_that_works(tmp_path, capsys):
    """--infill-density 0.001 asks the cone foam for a cell of 1162 mm, more than the 1000 mm a cell
    may be: one line saying so, and the least density that works (it said "cell = 1162.276 is out
    of range (mm, > 0)"), exit 2, no file; that density slices."""
    import re

    stl = tmp_path / "cube.stl"
    mesh.write_stl(str(stl), mesh.box_mesh((10, 10, 2)))
    out = tmp_path / "x.gcode"
    capsys.readouterr()
    assert main(["slice", str(stl), "--infill-density", "0.001", "-q", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and not out.exists()
    assert "--infill-density 0.001 is too low for the cone foam" in err[0] and "at most 1000 mm" in err[0]
    least = re.search(r"the least density is ([0-9.e-]+)", err[0]).group(1)
    assert main(["slice", str(stl), "--infill-density", least, "-q", "-o", str(out)]) == 0
    assert float(re.search(r"; foamslicer: cell = ([0-9.]+)", out.read_text()).group(1)) <= 1000


def test_the_bounds_a_setting_is_refused_with_are_taken():
    """The layer heights and the extrusion width take the bounds their message names (0.02 mm, 5% of
    a 0.4 mm nozzle, was refused as below "0.02..0.32 mm": 0.05 x 0.4 is 0.020000000000000004)."""
    for ok in (dict(layer_height=0.02), dict(layer_height=0.32, first_layer_height=0.02),
               dict(extrusion_width=0.24), dict(extrusion_width=1.2)):
        SliceSettings(**ok).validate(0.4)
    for bad, said in ((dict(layer_height=0.0199), "(0.02..0.32 mm)"), (dict(first_layer_height=0.3201), "0.32 mm"),
                      (dict(extrusion_width=0.239), "(0.24..1.2 mm)")):
        with pytest.raises(UserError, match=re.escape(said)):
            SliceSettings(**bad).validate(0.4)


def test_the_work_sent_with_each_layer_does_not_grow_with_the_layers():
    """The pickled Slicer that travels with each layer to the workers (``layerpool.INLINE_STATE``)
    leaves the layers' heights out, which a worker works out again the same: a part of 4000 layers
    sent 83 KB with each of its layers (over the limit: its warm workers were thrown away), 200
    layers 7 KB."""
    import pickle

    sizes = []
    for height, layer in ((40, 0.2), (200, 0.05)):
        part = mesh.place_on_bed(mesh.box_mesh((40, 40, height)), PRINTER.bed_size)
        slicer = Slicer(part, PRINTER, PLA, SliceSettings(layer_height=layer), None, quiet=True)
        data = pickle.dumps(slicer)
        assert pickle.loads(data).heights == slicer.heights
        sizes.append(len(data))
    assert sizes[1] < sizes[0] + 100 and sizes[1] < 8192


@pytest.mark.parametrize("material", ["ninjaflex85a", "pla"])
def test_no_extrusion_feeds_more_than_the_materials_volumetric_speed(tmp_path, material):
    """NinjaFlex's cap is 1.5 mm³/s and its extrusion multiplier 1.05: the filament fed (E over the
    move's time, times the filament's cross-section), which the hotend has to melt, stays within the
    cap; its speed was set by the bead alone, 5% over. Every extrusion of the layers, of every
    feature, counted (the start template's purge line is the printer profile's own)."""
    mat = profiles.load_material(material)
    part = mesh.place_on_bed(mesh.box_mesh((14, 14, 2)), PRINTER.bed_size)
    out = tmp_path / "v.gcode"
    Slicer(part, PRINTER, mat, SliceSettings(), None, quiet=True).write(str(out))
    area = math.pi * PRINTER.filament_diameter ** 2 / 4
    rates = []
    for mv, moved in _motions(out):
        if moved and mv.e > mv.e0 and mv.kind == "G1" and mv.layer >= 0:
            length = math.hypot(mv.x - mv.x0, mv.y - mv.y0)
            if length > 0.3:                   # numbers rounded to 3 and 5 decimals
                rates.append((mv.e - mv.e0) * area / length * mv.f / 60)
    assert len(rates) > 100
    assert max(rates) <= mat.max_volumetric_speed * 1.005
    if material == "ninjaflex85a":             # the cap binds: some extrusions run at it
        assert max(rates) >= mat.max_volumetric_speed * 0.99


@pytest.mark.parametrize("name, hop", [("generic-marlin", 0.4), ("prusa-mk3s", None)])
def test_every_retracted_travel_is_lifted_by_the_z_hop_the_layer_changes_too(tmp_path, name, hop):
    """With a z-hop, a travel made while retracted goes at the layer's height plus the hop: the one
    from a layer's end to the next layer's seam too, which went at the new layer's bare height (the
    MK3S's 0.2 mm hop no higher than the next layer), dragging over the part just printed."""
    import dataclasses

    printer = profiles.load_printer(name)
    if hop is not None:
        printer = dataclasses.replace(printer, z_hop=hop)
    part = mesh.place_on_bed(mesh.box_mesh((12, 12, 1.6)), printer.bed_size)
    out = tmp_path / "h.gcode"
    Slicer(part, printer, PLA, SliceSettings(), None, quiet=True).write(str(out))
    moves = [(mv, moved) for mv, moved in _motions(out) if mv.layer >= 0]
    layer_z = {}                                        # the height each layer prints at
    for mv, moved in moves:
        if moved and mv.e > mv.e0:
            assert mv.z == pytest.approx(layer_z.setdefault(mv.layer, mv.z))
    retracted, checked = False, 0
    for mv, moved in moves:
        if not moved and mv.e != mv.e0:
            retracted = mv.e < mv.e0
        if moved and mv.kind == "G0" and retracted:
            assert mv.z == pytest.approx(layer_z[mv.layer] + printer.z_hop, abs=1e-6), (mv.layer, mv.x, mv.y)
            checked += 1
    assert checked > len(layer_z)                      # the layer changes' travels among them


def test_a_material_never_retracted_combs_every_travel_that_would_cross_a_hole(tmp_path):
    """NinjaFlex is never retracted: a travel across a foam-filled frame's 8 mm hole would string
    over it, so every travel stays inside the layer's cross-section (combed however long the way
    around: past the 20 mm after which PLA's retract instead), the layer change's too, from where the
    layer below ended (it went straight across). Nor is it lifted: the MK3S's 0.2 mm z-hop goes with
    a retraction (as PrusaSlicer lifts only where it retracts), and no layer starts with a
    0-length prime (``G1 E0``)."""
    nf = profiles.load_material("ninjaflex85a")
    printer = profiles.load_printer("prusa-mk3s")
    assert printer.z_hop > 0 and nf.retract_length == 0
    frame = shapely.box(0, 0, 25, 20).difference(shapely.box(8.5, 6, 16.5, 14))
    placed = mesh.place_on_bed(mesh.extrude_polygon(frame, 8.0), printer.bed_size)
    out = tmp_path / "nf.gcode"
    foam = make_foam("cone", {"theta_star": "55", "theta": "55"}, density=0.2, spacing=0.45)
    rep = Slicer(placed, printer, nf, SliceSettings(), foam, quiet=True).write(str(out))
    sections = {i: layers.cross_section(placed, z - h / 2).buffer(0.05)
                for i, (z, h) in enumerate(rep.layer_heights)}
    layer_z = {i: z for i, (z, _) in enumerate(rep.layer_heights)}
    layer, changes, checked = None, 0, 0
    for mv, moved in _motions(out):
        if mv.layer < 0 or mv.feature == "CUSTOM":       # the start and end templates
            continue
        if moved:
            assert mv.z == pytest.approx(layer_z[mv.layer], abs=1e-6)          # never lifted
        else:
            assert mv.e != mv.e0 or mv.z != mv.z0 or mv.kind not in ("G0", "G1")  # no 0-length prime
        if not moved:
            continue
        ends = shapely.points([(mv.x0, mv.y0), (mv.x, mv.y)])
        if mv.kind == "G0" and sections[mv.layer].covers(ends).all():     # not from the skirt
            seg = shapely.LineString([(mv.x0, mv.y0), (mv.x, mv.y)])
            assert sections[mv.layer].covers(seg), (mv.layer, seg.wkt)
            checked += 1
            changes += mv.layer != layer and mv.layer > 1
        layer = mv.layer
    assert checked > 100 and changes > 30                 # the layer changes' travels among them
    assert rep.combed > 20                                # (25 on this frame)


def test_a_name_with_a_line_break_stays_a_comment(tmp_path):
    """A model file named ``"part\\nM104 S300 ;.stl"`` (and a specimen series named likewise) wrote
    ``M104 S300`` on a line of its own in the header: a command the printer ran before the start
    template (300 °C). Every header value is written on its comment line, its breaks escaped; the
    rest of the file is the same as for a plain name but for that line."""
    name = tmp_path / "part\nM104 S300 ;.stl"
    mesh.write_stl(str(name), mesh.box_mesh((10, 10, 1)))
    plain = tmp_path / "plain.stl"
    mesh.write_stl(str(plain), mesh.box_mesh((10, 10, 1)))
    outs = []
    for src in (name, plain):
        out = tmp_path / f"{src.stem[:4]}.gcode"
        assert main(["slice", str(src), "-o", str(out), "--foam", "none", "-q"]) == 0
        outs.append(out.read_text().splitlines())
    assert not [ln for ln in outs[0] if ln.lstrip().startswith("M104 S300")]
    assert "; foamslicer: model = part\\nM104 S300 ;.stl" in outs[0]
    assert [a for a, b in zip(*outs) if a != b] == ["; foamslicer: model = part\\nM104 S300 ;.stl"]
    assert main(["specimen", "iso527-1ba", "--name", "s\rM104 S301", "--no-log", "-o", str(tmp_path / "sp"),
                 "-q"]) == 0
    text = next((tmp_path / "sp").glob("*.gcode")).read_text()
    assert "M104 S301" not in text.replace("s\\rM104 S301", "") and "\r" not in text


def test_layers_that_print_nothing_are_told(tmp_path, capsys):
    """A 0.1 mm fin between two slabs is thinner than any bead: its layers print nothing, and the
    top slab starts on nothing (PrusaSlicer warns "Empty layer between ..."). Said in one warning
    line, with the first such layer; a part without one gets no such line."""
    def box(lo, hi):
        b = mesh.box_mesh(tuple(h - lo_ for lo_, h in zip(lo, hi)))
        return b.vertices + np.asarray(lo, float), b.faces

    parts = [box((0, 0, 0), (10, 10, 0.6)), box((4.95, 0, 0.6), (5.05, 10, 1.5)), box((0, 0, 1.5), (10, 10, 2.1))]
    verts, faces, base = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + base)
        base += len(v)
    stl = tmp_path / "fin.stl"
    mesh.write_stl(str(stl), mesh.Mesh(np.vstack(verts), np.vstack(faces)))
    assert main(["slice", str(stl), "--layer-height", "0.3", "--foam", "none", "-o", str(tmp_path / "f.gcode")]) == 0
    err = capsys.readouterr().err
    warn = [ln for ln in err.splitlines() if "print nothing" in ln]
    assert warn == ["foamslicer: warning: 3 layers print nothing (first: layer 2, z 0.90 mm): the part is thinner "
                    "than a bead there, and what is above has nothing under it"], err
    mesh.write_stl(str(stl), mesh.box_mesh((10, 10, 2)))
    assert main(["slice", str(stl), "--layer-height", "0.3", "--foam", "none", "-o", str(tmp_path / "b.gcode")]) == 0
    assert "print nothing" not in capsys.readouterr().err


def test_a_model_whose_name_is_not_utf8_is_sliced_and_named_readably(tmp_path):
    """A model named in Latin-1 (``k\\xe9b.stl``, from an old USB stick; Python reads the byte as the
    lone surrogate ``\\udce9``) was sliced, then the header's model line failed to be written (no UTF-8
    for a surrogate: a traceback, no file). The header names it with the byte escaped, as messages do."""
    import subprocess
    import sys

    stl = tmp_path / os.fsdecode(b"k\xe9b.stl")
    mesh.write_stl(str(stl), mesh.box_mesh((10, 10, 2)))
    out = tmp_path / os.fsdecode(b"k\xe9b.gcode")
    assert main(["slice", str(stl), "--foam", "none", "--threads", "1", "-q", "-o", str(out)]) == 0
    assert b"\n; foamslicer: model = k\\xe9b.stl\n" in out.read_bytes()
    r = subprocess.run([sys.executable, "-m", "slicer.cli", "slice", str(stl), "-q", "-o",
                        os.fsdecode(b"n\xe9/x.gcode")], capture_output=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        b"foamslicer: error: n\\xe9/x.gcode: folder " + os.fsencode(tmp_path) + b"/n\\xe9 does not exist "
        b"(create it or choose another output path)"], r.stderr


def test_an_output_name_too_long_is_refused_before_the_slice(tmp_path, monkeypatch, capsys):
    """``-o`` a name over 255 bytes (NAME_MAX): one line and exit 2 before any work (it was a traceback,
    ENAMETOOLONG, once the part was sliced), nothing written."""
    monkeypatch.chdir(tmp_path)
    name = "a" * 250 + ".gcode"
    assert main(["slice", "--threads", "1", "-q", "-o", name]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "foamslicer: error: aaaaaaaaaaaaaaaaaaaa...aaaaaa.gcode: a name of 256 bytes, more than the 255 a file or "
        "folder name may have (NAME_MAX); choose a shorter output name"]
    assert list(tmp_path.iterdir()) == []
