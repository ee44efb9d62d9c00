"""3D beams as solids (seed 003 §4, §6-7): watertight meshes by marching tetrahedra, per-layer sections,
the ``foam minima|mesh|sections`` commands and the ``foam paths`` support warning."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import shapely
from PIL import Image

from slicer import beams, mesh
from slicer.beams import (
    beam_sections,
    beams_mesh,
    check_watertight,
    marching_tetrahedra,
    sections,
)
from slicer.cli import main
from slicer.errors import UserError
from slicer.knearest import KNearestFoam, KNearestSettings


def capsule_volume(r, length):
    return math.pi * r * r * length + 4.0 / 3.0 * math.pi * r ** 3


def euler_characteristic(m):
    f = m.faces
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    return len(np.unique(f)) - len(e) + len(f)


def assert_closed(m):
    assert len(m.faces) > 0
    assert check_watertight(m) == (0, 0)           # every edge in exactly two faces, consistently oriented
    fixed = mesh.repair(m)                          # raises on open, non-manifold or unorientable meshes
    assert not [n for n in fixed.repairs if "duplicate" not in n]
    assert fixed.volume() == pytest.approx(m.volume(), rel=1e-9)


# ---- marching tetrahedra ---------------------------------------------------------

def test_marching_tetrahedra_of_a_sphere_is_a_closed_sphere():
    h, r = 0.1, 1.3
    ax = np.arange(-1.6, 1.6 + 1e-9, h)
    x, y, z = np.meshgrid(ax, ax, ax, indexing="ij")
    m = marching_tetrahedra(np.sqrt(x * x + y * y + z * z) - r, (ax[0],) * 3, h)
    assert_closed(m)
    assert euler_characteristic(m) == 2                                  # genus 0
    assert m.volume() == pytest.approx(4 / 3 * math.pi * r ** 3, rel=0.02)
    assert np.abs(np.linalg.norm(m.vertices, axis=1) - r).max() < 0.05 * h * 3


def test_marching_tetrahedra_needs_an_outside_border():
    with pytest.raises(ValueError):
        marching_tetrahedra(-np.ones((3, 3, 3)), (0, 0, 0), 1.0)


# ---- meshes of beams -------------------------------------------------------------

def test_a_single_beam_is_a_watertight_capsule_of_the_right_volume():
    a, b, r = np.array([[2.0, 2.0, 2.0]]), np.array([[6.0, 5.0, 7.0]]), 0.5
    m = beams_mesh(a, b, r, (0, 0, 0, 10, 10, 10), step=r / 4)
    assert_closed(m)
    assert euler_characteristic(m) == 2
    assert m.volume() == pytest.approx(capsule_volume(r, np.linalg.norm(b - a)), rel=0.02)
    d = np.array([beams.segment_distance(v, a[0], b[0]) for v in m.vertices])
    assert np.abs(d - r).max() < 0.02                                    # vertices on the capsule


def test_a_beam_through_the_box_is_cut_flat_at_its_faces():
    r = 0.5
    m = beams_mesh(np.array([[5.0, 5.0, -3.0]]), np.array([[5.0, 5.0, 13.0]]), r, (0, 0, 0, 10, 10, 10),
                   step=r / 4)
    assert_closed(m)
    assert m.volume() == pytest.approx(math.pi * r * r * 10.0, rel=0.02)
    lo, hi = m.bounds
    assert lo[2] == pytest.approx(0.0, abs=0.02) and hi[2] == pytest.approx(10.0, abs=0.02)


def test_foam_beams_in_a_box_and_inside_a_model_are_watertight():
    foam = KNearestFoam(KNearestSettings(dim=3, stretch=2.0, levels=0, seed=4))
    box, r = (0.0, 0.0, 0.0, 8.0, 8.0, 8.0), 0.3
    e = foam.beams(box, pad=r)
    assert len(e) > 100
    m = beams_mesh(e.a, e.b, r, box)
    assert_closed(m)
    lo, hi = m.bounds
    assert np.all(lo >= -1e-9) and np.all(hi <= 8.0 + 1e-9) and hi.max() > 8.0 - 1e-9
    # Inside a cylinder of radius 3.5 about (4, 4): clipped by the model, still closed.
    cyl = mesh.extrude_polygon(shapely.Point(4, 4).buffer(3.5, quad_segs=32), 8.0)
    mc = beams_mesh(e.a, e.b, r, box, model=cyl)
    assert_closed(mc)
    rad = np.hypot(mc.vertices[:, 0] - 4, mc.vertices[:, 1] - 4)
    assert rad.max() < 3.5 + 0.02 and 0.1 * m.volume() < mc.volume() < m.volume()
    # The mesh's volume agrees with the sections' areas integrated over z (two independent routes).
    zs = np.arange(0.05, 8.0, 0.1)
    vol = sum(sections(e.a, e.b, r, z, clip=shapely.box(*box[:2], *box[3:5])).area for z in zs) * 0.1
    assert m.volume() == pytest.approx(vol, rel=0.03)


# ---- cross-sections --------------------------------------------------------------

@pytest.mark.parametrize("step", [1e-3, 1e-6, 1e-320])
def test_a_grid_of_too_many_samples_is_refused_before_any_allocation(step):
    """1e-6 mm over 5 mm is 5e6 cells an axis: 1.25e20 samples, which wrapped in int64 past the check (then
    numpy's 'array is too big'); 1e-320, an infinite count."""
    a, b = np.array([[1.0, 1.0, 1.0]]), np.array([[4.0, 4.0, 4.0]])
    with pytest.raises(UserError, match="distance grid .* samples, more than 60,000,000"):
        beams_mesh(a, b, 0.25, (0, 0, 0, 5, 5, 5), step=step)


def test_sections_of_single_beams_have_the_analytic_areas():
    r = 0.5
    vert = sections(np.array([[5, 5, -3.0]]), np.array([[5, 5, 13.0]]), r, 4.0)
    assert vert.area == pytest.approx(math.pi * r * r, rel=0.01)
    horiz = sections(np.array([[1, 5, 4.0]]), np.array([[9, 5, 4.0]]), r, 4.0)
    assert horiz.area == pytest.approx(2 * r * 8 + math.pi * r * r, rel=0.01)       # a stadium
    a, b = np.array([[2.0, 2.0, 2.0]]), np.array([[6.0, 5.0, 7.0]])
    uz = (b - a)[0, 2] / np.linalg.norm(b - a)
    assert sections(a, b, r, 4.5).area == pytest.approx(math.pi * r * r / uz, rel=0.01)     # an ellipse
    assert sections(a, b, r, 7.6).is_empty and sections(a, b, r, 1.4).is_empty


def test_sections_contain_exactly_the_points_within_the_radius():
    rng = np.random.default_rng(5)
    a, b = rng.uniform(0, 6, (40, 3)), rng.uniform(0, 6, (40, 3))
    r, z = 0.4, 3.0
    geom = sections(a, b, r, z)
    p = rng.uniform(-0.5, 6.5, (4000, 2))
    dist = np.min([beams.segment_distance(np.c_[p, np.full(len(p), z)], pa, pb) for pa, pb in zip(a, b)], axis=0)
    inside = shapely.contains_xy(geom, p[:, 0], p[:, 1])
    clear = np.abs(dist - r) > 0.01 * r                 # away from the polygonized boundary
    assert np.array_equal(inside[clear], dist[clear] < r)
    assert len(beam_sections(a, b, r, z)) == int(((np.minimum(a[:, 2], b[:, 2]) - r < z)
                                                  & (np.maximum(a[:, 2], b[:, 2]) + r > z)).sum())


def test_section_png_fills_the_section(tmp_path):
    geom = shapely.box(1, 1, 9, 9).difference(shapely.box(3, 3, 7, 7)).union(shapely.box(4, 4, 6, 6))
    w, h = beams.section_png(tmp_path / "s.png", geom, (0, 0, 10, 10), px_per_mm=10)
    img = np.asarray(Image.open(tmp_path / "s.png"))
    assert (w, h) == (100, 100) and img.shape == (100, 100)
    assert (img > 0).sum() == pytest.approx(geom.area * 100, rel=0.03)
    assert img[50, 50] == 255 and img[35, 35] == 0 and img[5, 5] == 0      # the island in the hole stays


# ---- commands --------------------------------------------------------------------

def test_foam_minima_command_prints_counts_and_trims(capsys):
    args = ["foam", "minima", "--foam", "knearest", "--foam-param", "dim=3", "--levels", "0",
            "--box", "0,0,16,16", "--z", "0,16", "-q"]
    assert main(args) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["nodes"] == 512 and rep["theta_star"] == 0 and rep["trimmed"] == 0
    assert main(args + ["--trim", "iterate", "--theta-star", "30"]) == 0
    rep2 = json.loads(capsys.readouterr().out)
    assert rep2["theta_star"] == 30 and rep2["trimmed"] >= rep2["unsupported"] >= rep["local_minima"]


def test_foam_mesh_and_sections_commands(tmp_path, capsys):
    common = ["--foam", "knearest", "--foam-param", "dim=3", "--levels", "0", "--box", "0,0,6,6", "-q"]
    stl = tmp_path / "beams.stl"
    assert main(["foam", "mesh", *common, "--z", "0,6", "--radius", "0.3", "--out", str(stl)]) == 0
    m = mesh.load_mesh(stl)
    assert check_watertight(mesh.repair(m)) == (0, 0) and m.volume() > 0
    out = tmp_path / "layers"
    assert main(["foam", "sections", *common, "--z", "0.5:2.5:0.5", "--radius", "0.3", "--out", str(out),
                 "--px-per-mm", "20"]) == 0
    gj = json.loads((out / "sections.geojson").read_text())
    assert [f["properties"]["z"] for f in gj["features"]] == [0.5, 1.0, 1.5, 2.0, 2.5]
    assert gj["foamslicer"]["radius"] == 0.3
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == [f"layer_{i:04d}.png" for i in range(5)]
    img = np.asarray(Image.open(out / "layer_0002.png"))
    area = shapely.geometry.shape(gj["features"][2]["geometry"]).area
    assert img.shape == (120, 120) and (img > 0).sum() == pytest.approx(area * 400, rel=0.05)


SECTIONS = [sys.executable, "-m", "slicer.cli", "foam", "sections", "--foam", "knearest", "--foam-param", "dim=3",
            "--levels", "0", "-q"]


def _sections(out, box, z, **kw):
    return subprocess.run([*SECTIONS, "--box", box, "--z", z, "-o", str(out)], capture_output=True, text=True,
                          check=False, **kw)


def test_foam_sections_replaces_an_earlier_runs_folder_whole_and_refuses_one_with_other_files(tmp_path):
    """A run of fewer layers leaves no stale layer beside its sections.geojson (an SLA stack read from the
    folder would print them); a folder holding files foam sections did not write is refused, untouched."""
    out = tmp_path / "sec"
    assert _sections(out, "0,0,5,5", "0:2:0.5").returncode == 0
    assert len(list(out.glob("layer_*.png"))) == 5
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask             # a new folder's, not mkdtemp's 0o700
    out.chmod(0o750)
    p = _sections(out, "0,0,5,5", "1")
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in out.iterdir()) == ["layer_0000.png", "sections.geojson"]
    assert len(json.loads((out / "sections.geojson").read_text())["features"]) == 1
    assert out.stat().st_mode & 0o777 == 0o750                     # the folder it replaced had these
    assert sorted(f.name for f in tmp_path.iterdir()) == ["sec"]    # no temporary folder left beside it
    (out / "notes.txt").write_text("mine")
    p = _sections(out, "0,0,5,5", "0:2:0.5")
    assert p.returncode == 2 and p.stderr.count("\n") == 1
    assert "holds notes.txt, which foam sections did not write" in p.stderr
    assert sorted(f.name for f in out.iterdir()) == ["layer_0000.png", "notes.txt", "sections.geojson"]


def test_an_interrupted_foam_sections_leaves_the_old_folder_as_it_was(tmp_path):
    """SIGTERM half-way: the layers were being written in a temporary folder beside -o, which is removed; the
    earlier run's folder is left whole (before, 46 new PNGs over it and no sections.geojson)."""
    out = tmp_path / "secs"
    assert _sections(out, "0,0,5,5", "0:1:0.5").returncode == 0
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    p = subprocess.Popen([*SECTIONS, "--box", "0,0,10,10", "--z", "0.1:10:0.1", "-o", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".foamslicer-*.part/layer_0003.png")) and p.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
    assert sorted(f.name for f in tmp_path.iterdir()) == ["secs"]


def test_commands_refuse_2d_foams_and_bad_radius_in_one_line(tmp_path):
    cases = [["foam", "minima", "--foam", "knearest", "--box", "0,0,5,5", "--z", "0,5"],
             ["foam", "mesh", "--foam", "knearest", "--foam-param", "dim=3", "--box", "0,0,5,5", "--z", "0,5",
              "--radius", "-1", "--out", str(tmp_path / "x.stl")],
             ["foam", "sections", "--foam", "knearest", "--foam-param", "dim=3", "--box", "0,0,5,5", "--z", "1",
              "--radius", "0.3", "--out", str(tmp_path / "missing" / "deeper")],
             ["foam", "mesh", "--foam", "knearest", "--foam-param", "dim=3", "--box", "0,0,5,5", "--z", "0,5",
              "--out", str(tmp_path / "x.obj")],
             ["foam", "mesh", "--foam", "knearest", "--foam-param", "dim=3", "--box", "0,0,5,5", "--z", "0,5",
              "--out", str(tmp_path / "x.stl"), "--step", "1e-6"],
             ["foam", "sections", "--foam", "knearest", "--foam-param", "dim=3", "--box", "0,0,5,5", "--z", "1",
              "--out", ""]]
    for argv in cases:
        p = subprocess.run([sys.executable, "-m", "slicer.cli", *argv], capture_output=True, text=True, check=False)
        assert p.returncode == 2, argv
        assert p.stderr.count("\n") == 1 and p.stderr.startswith("foamslicer: error:")
    assert not (tmp_path / "x.stl").exists() and not (tmp_path / "x.obj").exists()


def test_foam_paths_warns_when_a_z_varying_field_leaves_beams_unsupported(tmp_path):
    out = tmp_path / "p.geojson"
    base = [sys.executable, "-m", "slicer.cli", "foam", "paths", "--foam", "knearest", "--foam-param", "stretch=4",
            "--box", "0,0,20,20", "--z", "0.2:0.8:0.2", "--out", str(out), "-q"]
    p = subprocess.run(base[:-1] + ["--field", "angle=linear from=0,0,0 to=0,0,2 values=0,90"],
                       capture_output=True, text=True, check=False)
    assert p.returncode == 0 and "unsupported" in p.stderr and "theta*" in p.stderr
    assert out.exists()
    p = subprocess.run(base, capture_output=True, text=True, check=False)
    assert p.returncode == 0 and "unsupported" not in p.stderr


def test_foam_connectivity_of_a_3d_foam_runs_the_sweep(capsys):
    argv = ["foam", "connectivity", "--foam", "knearest", "--foam-param", "dim=3", "--k", "2", "--levels", "0",
            "--foam-param", "seed=5", "--foam-param", "stretch=1", "--box", "0,0,24,24", "--z", "0,24", "-q"]
    assert main(argv) == 0
    rep = json.loads(capsys.readouterr().out)
    whole = KNearestFoam(KNearestSettings(dim=3, k=2, levels=0, seed=5)).connectivity(box=(0, 0, 0, 24, 24, 24))
    assert rep == {"z": [0.0, 24.0], "components": whole.components, "detached": len(whole.detached),
                   "detached_beams": whole.detached_beams, "beams": whole.beams}
    assert rep["detached"] > 0


def test_foam_connectivity_of_a_3d_foam_needs_a_height_range(tmp_path):
    """One height is a box of no height: refused in one line (as foam minima and mesh), not an empty result."""
    for z in ("5", "5,5"):
        p = subprocess.run([sys.executable, "-m", "slicer.cli", "foam", "connectivity", "--foam", "knearest",
                            "--foam-param", "dim=3", "--box", "0,0,10,10", "--z", z],
                           capture_output=True, text=True, check=False, cwd=tmp_path)
        assert p.returncode == 2, (z, p.stdout, p.stderr)
        assert p.stdout == "" and p.stderr.count("\n") == 1
        assert p.stderr.startswith("foamslicer: error: foam connectivity: give a height range, e.g. --z 0,20")
