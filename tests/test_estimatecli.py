"""``foamslicer estimate``: any slicer's real G-code, the report's figures against the estimator, the
files' own statements and PrusaSlicer's estimate, the picture, and one-line errors."""

import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import shapely
from gcode_samples import BGCODE, cura, orca
from PIL import Image
from prusaslicer import prusa_estimate, slice_mesh

from slicer.cli import main
from slicer.estimate import estimate
from slicer.estimatecli import estimate_file, json_report
from slicer.gcode import planner_limits
from slicer.gcodeview import COLORS
from slicer.mesh import box_mesh, extrude_polygon
from slicer.profiles import load_material, load_printer


def run(*argv):
    return subprocess.run([sys.executable, "-m", "slicer.cli", "estimate", *argv], capture_output=True, text=True,
                          timeout=300)


def report(path, *options):
    r = run(str(path), "--json", *options)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def mk3s_gcode(tmp_path_factory):
    """The demo part sliced by foamslicer for the MK3S (classic jerk), as a user would."""
    out = tmp_path_factory.mktemp("est") / "demo.gcode"
    assert main(["slice", "-o", str(out), "--printer", "prusa-mk3s", "--quiet"]) == 0
    return out


def test_foamslicer_file_is_estimated_for_the_printer_it_was_sliced_for(mk3s_gcode):
    rep = report(mk3s_gcode)
    header = dict(ln[len("; foamslicer: "):].split(" = ", 1) for ln in mk3s_gcode.read_text().splitlines()[:80]
                  if ln.startswith("; foamslicer: ") and " = " in ln)
    assert "Prusa i3 MK3S profile (the file was sliced for it): classic jerk 8/8" in rep["limits"]
    # The same estimate as the slicer's own header, which the slicer made with the same profile.
    assert rep["total_s"] == pytest.approx(float(header["estimated_time_s"]), abs=0.6)
    assert rep["stated_s"] == pytest.approx(float(header["estimated_time_s"]), abs=0.6)
    assert rep["generator"].startswith("foamslicer ")
    # All the file's filament, the MK3S start template's intro line (E12.5) too, as the header counts it.
    assert rep["filament_mm"] == pytest.approx(float(header["filament_mm"]), abs=0.06)
    assert rep["filament_g"] / rep["filament_mm"] == pytest.approx(
        float(header["filament_g"]) / float(header["filament_mm"]), rel=2e-3)
    assert rep["feature_kinds"]["FILL"] == "foam" and rep["feature_kinds"]["WALL-OUTER"] == "outer wall"
    # Under junction deviation (a generic Marlin 2) the same file is estimated otherwise, as the
    # estimator itself says for that profile.
    generic = report(mk3s_gcode, "--printer", "generic-marlin")
    with open(mk3s_gcode) as fh:
        assert generic["total_s"] == pytest.approx(estimate(fh, planner_limits(load_printer("generic-marlin"))).total_s)
    assert generic["total_s"] != pytest.approx(rep["total_s"], rel=0.01)


def test_a_file_sliced_for_a_printer_without_a_bundled_profile_says_so(mk3s_gcode, tmp_path):
    """A file whose header names a printer no bundled profile is (the user's own profile) is planned
    with its own M201-M205, and the notes say why the figure is not that printer's."""
    own = tmp_path / "own.gcode"
    own.write_text(mk3s_gcode.read_text().replace("; foamslicer: printer = Prusa i3 MK3S",
                                                  "; foamslicer: printer = My Printer", 1))
    rep = report(own)
    assert "sliced for it" not in rep["limits"]
    assert any("sliced for the printer 'My Printer', which is no bundled profile" in n for n in rep["notes"])
    assert not any("which is no bundled profile" in n for n in report(mk3s_gcode)["notes"])


def test_the_parts_add_up_to_the_whole(mk3s_gcode):
    rep = report(mk3s_gcode)
    n = int(dict(ln[len("; foamslicer: "):].split(" = ", 1) for ln in mk3s_gcode.read_text().splitlines()[:80]
                 if ln.startswith("; foamslicer: layers = "))["layers"])
    assert len(rep["per_layer_s"]) == n
    assert sum(rep["per_feature_s"].values()) == pytest.approx(rep["total_s"], abs=0.01)
    # Per layer and feature: summed over the features, each layer's time; over the layers, each
    # feature's time (what comes before the first layer has no layer); the JSON's figures are rounded
    # to the millisecond.
    r = n * 5e-4
    by = rep["per_layer_feature_s"]
    assert all(len(v) == n for v in by.values())
    np.testing.assert_allclose(np.sum(list(by.values()), axis=0), rep["per_layer_s"], atol=len(by) * 5e-4)
    for f, secs in rep["per_feature_s"].items():
        assert sum(by.get(f, [0.0])) <= secs + r
    assert sum(by["FILL"]) == pytest.approx(rep["per_feature_s"]["FILL"], abs=r)
    # The foam layers are between the bottom and top solid layers: foam time there, none below.
    assert by["FILL"][0] == 0 and by["FILL"][n // 2] > 5
    assert by["SKIN"][0] > 5 and by["SKIN"][n // 2] == 0


def test_prusaslicer_gcode_against_its_own_estimate(tmp_path):
    """On PrusaSlicer's G-code (Marlin 2, limits in the file) for a classic-jerk printer, the
    command's total is within 10% of what the file says (issue 3's bar; the estimator's own tests
    hold it to 2%), and it names PrusaSlicer as the file's author."""
    g = slice_mesh(box_mesh((20, 20, 10)), tmp_path, "box", "--fill-density", "20%")
    rep = report(g, "--printer", "prusa-mk3s", "--material", "pla")
    theirs = prusa_estimate(g)
    assert rep["stated_s"] == pytest.approx(theirs)
    assert rep["total_s"] == pytest.approx(theirs, rel=0.10)
    assert rep["generator"].startswith("PrusaSlicer ") and "on " not in rep["generator"]
    assert rep["sets_limits"] and {"infill", "outer wall", "inner wall"} <= set(rep["feature_kinds"].values())
    cm3 = rep["filament_mm"] * np.pi * 1.75 ** 2 / 4 / 1000
    assert rep["filament_cm3"] == pytest.approx(cm3, abs=1e-3)
    assert rep["filament_g"] == pytest.approx(cm3 * 1.24, rel=1e-3)
    text = run(str(g), "--printer", "prusa-mk3s")
    assert text.returncode == 0
    lines = text.stdout.splitlines()
    assert lines[0].startswith("box.gcode: estimated ")
    assert any(ln.strip().startswith("the file says ") and "(PrusaSlicer " in ln for ln in lines)
    assert any(ln.strip().startswith("Internal infill") and "infill" in ln for ln in lines)


def test_a_postprocessed_files_sparse_infill_is_foam(tmp_path):
    g = slice_mesh(box_mesh((20, 20, 6)), tmp_path, "box", "--fill-density", "20%")
    before = report(g)
    generic_before = report(g, "--printer", "generic-marlin")["total_s"]
    assert before["feature_kinds"]["Internal infill"] == "infill"
    assert main(["postprocess", str(g), "--cell", "3", "--quiet"]) == 0
    after = report(g)
    assert after["feature_kinds"]["Internal infill"] == "foam"
    # postprocess moved the file's own figure by what the foam added (to the second it is written in),
    # planned with the firmware the file names, as this command plans it without --printer (with the
    # file's jerk, as PrusaSlicer does): not with Marlin 2.1's defaults (the generic Marlin profile's).
    assert after["stated_s"] - before["stated_s"] == pytest.approx(after["total_s"] - before["total_s"], abs=1.0)
    generic_after = report(g, "--printer", "generic-marlin")["total_s"]
    assert abs(after["stated_s"] - before["stated_s"] - (generic_after - generic_before)) > 2.0


def test_cura_and_orca_statements_are_read(tmp_path):
    c = tmp_path / "cura.gcode"
    c.write_text(cura(rel=False))
    rep = report(c)
    assert rep["stated_s"] == 900 and rep["generator"].startswith("Cura")
    assert len(rep["per_layer_s"]) == 8 and not rep["sets_limits"]
    assert any("sets no machine limits" in n for n in rep["notes"])
    assert any(n.endswith("give --printer for your printer's own limits") for n in rep["notes"])   # whole
    o = tmp_path / "orca.gcode"
    o.write_text(orca(rel=True))
    rep = report(o)
    assert rep["stated_s"] == 5 * 60 + 31 and rep["generator"].startswith("OrcaSlicer")


def test_layers_lines_and_notes(mk3s_gcode, tmp_path):
    r = run(str(mk3s_gcode), "--layers", "--printer", "generic-marlin")
    assert r.returncode == 0
    rows = [ln.split() for ln in r.stdout.splitlines() if ln[:7].strip().isdigit()]
    assert [int(x[0]) for x in rows] == list(range(len(rows))) and len(rows) > 50
    assert "the file says" in r.stdout and "this estimate is" in r.stdout
    # A file that sets jerk (M205 X/Y, no J), without a profile: planned with classic jerk, and the note says so.
    plain = tmp_path / "nohead.gcode"
    plain.write_text("".join(ln for ln in mk3s_gcode.read_text().splitlines(keepends=True)
                             if not ln.startswith("; foamslicer: printer")))
    r = run(str(plain))
    assert r.returncode == 0 and "Marlin 2.1's defaults" in r.stdout
    assert "note: junctions planned with classic jerk" in r.stdout and "CLASSIC_JERK" in r.stdout


def test_plot_draws_a_bar_per_layer_by_feature(mk3s_gcode, tmp_path):
    out = tmp_path / "times.png"
    r = run(str(mk3s_gcode), "--plot", str(out))
    assert r.returncode == 0 and f"wrote {out}" in r.stderr
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape == (420, 900, 3)
    colours = {tuple(c) for c in img.reshape(-1, 3)}
    for kind in ("foam", "outer wall", "inner wall", "top/bottom"):
        assert COLORS[kind] in colours, kind
    assert COLORS["infill"] not in colours                              # foamslicer's FILL is foam
    # The first layer is the tallest bar (first-layer speed): its column holds the highest coloured pixel
    # (of the plot's area; after the first bar, <0, the start G-code's time before layer 0).
    painted = np.zeros(img.shape[:2], bool)
    for kind in ("foam", "outer wall", "inner wall", "top/bottom", "skirt/brim"):
        painted |= (img == COLORS[kind]).all(axis=2)
    painted[420 - 58:] = False
    painted[:, :64 + int(836 / (1 + len(report(mk3s_gcode)["per_layer_s"]))) + 1] = False
    cols = np.flatnonzero(painted.any(axis=0))
    top_row = {c: np.flatnonzero(painted[:, c])[0] for c in cols}
    first = cols[cols < cols[0] + 5]
    assert min(top_row[c] for c in first) == min(top_row.values())


@pytest.mark.parametrize("case", ["missing", "folder", "binary", "no moves", "jpg", "printer", "empty printer",
                                  "empty material"])
def test_bad_input_is_one_line_and_exit_2(tmp_path, case, mk3s_gcode):
    """An empty --printer or --material is refused as ``slice`` refuses it (README), not taken for the default."""
    path, extra = tmp_path / "x.gcode", []
    if case == "folder":
        path = tmp_path
    elif case == "binary":
        path.write_bytes(BGCODE)
    elif case == "no moves":
        path.write_text("; just a comment\nM104 S200\n")
    elif case in ("jpg", "printer"):
        path = mk3s_gcode
        extra = ["--plot", str(tmp_path / "t.jpg")] if case == "jpg" else ["--printer", "no-such-printer"]
    elif case.startswith("empty"):
        path, extra = mk3s_gcode, [f"--{case.split()[1]}", ""]
    r = run(str(path), *extra)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert r.stdout == "" and not os.path.exists(tmp_path / "t.jpg")
    if case == "jpg":                                   # the option the user gave, not another's
        assert r.stderr.startswith(f"foamslicer: error: --plot {tmp_path / 't.jpg'}: ")


@pytest.mark.parametrize("options", [["estimate", "GCODE", "-q", "--layers"], ["estimate", "GCODE", "-q", "--json"],
                                     ["lab", "specimens", "--db", "DB"]])
def test_a_reader_that_stops_early_ends_it_quietly(mk3s_gcode, tmp_path, options):
    """``foamslicer estimate f.gcode | head -3``: the reader gone before the report is written (here
    before it starts), the command ends as cat does, without a traceback; so does any other command
    that prints (``foamslicer lab specimens | head -2`` once ended in a BrokenPipeError's traceback)."""
    from printer.lab import LabLog

    db = tmp_path / "lab.sqlite"
    with LabLog(db) as log:              # 2000 lines: more than the pipe holds
        log.add_specimens([{"label": f"s/S{k}", "short_label": f"S{k}", "series": "s", "kind": "sheet",
                            "test_mode": "tension", "gauge_length_mm": 50, "width_mm": 10, "thickness_mm": 3,
                            "area_mm2": 30, "foam": {"foam": "cone"}} for k in range(2000)])
    read, write = os.pipe()
    os.close(read)
    try:
        r = subprocess.run([sys.executable, "-m", "slicer.cli", *[{"GCODE": str(mk3s_gcode), "DB": str(db)}.get(o, o) for o in options]],
                           stdout=write, stderr=subprocess.PIPE, text=True, timeout=300)
    finally:
        os.close(write)
    assert r.returncode == 141 and r.stderr == ""


def test_json_is_strict(tmp_path):
    """--json writes strict JSON: no Infinity or NaN, which no JSON reader need take; a report holding
    one (the estimator's bug) is refused, naming the figure, rather than written."""
    c = tmp_path / "cura.gcode"
    c.write_text(cura(rel=False))
    rep = estimate_file(str(c))

    def strict(text):
        return json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in the JSON"))

    assert strict(json_report([rep]))["total_s"] == round(rep.total_s, 3)
    assert len(strict(json_report([rep, rep]))) == 2
    for bad in (dataclasses.replace(rep, total_s=math.inf),
                dataclasses.replace(rep, per_layer_s=[*rep.per_layer_s[:-1], math.nan])):
        with pytest.raises(ValueError, match="cura.gcode.*JSON cannot hold"):
            json_report([bad])


def test_material_density_gives_the_weight(mk3s_gcode):
    pla, petg = load_material("pla"), load_material("petg")
    a = report(mk3s_gcode, "--material", "pla")
    b = report(mk3s_gcode, "--material", "petg")
    assert b["filament_g"] / a["filament_g"] == pytest.approx(petg.density / pla.density, rel=1e-3)


def test_several_files_are_each_reported_then_compared(mk3s_gcode, tmp_path):
    """A lab's question, foam against rectilinear: each file's report, then each total against the
    first's; --json gives a list; a missing second file prints nothing and exits 2."""
    rect = tmp_path / "rect.gcode"
    assert main(["slice", "-o", str(rect), "--printer", "prusa-mk3s", "--foam", "none", "--quiet"]) == 0
    both = run(str(rect), str(mk3s_gcode), "--json")
    assert both.returncode == 0
    docs = json.loads(both.stdout)
    assert [os.path.basename(d["path"]) for d in docs] == ["rect.gcode", mk3s_gcode.name]
    assert docs[1] == report(mk3s_gcode)
    text = run(str(rect), str(mk3s_gcode))
    assert text.returncode == 0 and text.stdout.count(": estimated ") == 2
    last = text.stdout.strip().splitlines()
    assert last[-2].startswith("against rect.gcode (")
    ratio = float(last[-1].split(", ")[1].split(" x")[0])
    assert ratio == pytest.approx(docs[1]["total_s"] / docs[0]["total_s"], abs=1e-3)
    bad = run(str(rect), str(tmp_path / "missing.gcode"))
    assert bad.returncode == 2 and bad.stdout == "" and "not found" in bad.stderr
    plot = run(str(rect), str(mk3s_gcode), "--plot", str(tmp_path / "p.png"))
    assert plot.returncode == 2 and "give one G-code file" in plot.stderr and not (tmp_path / "p.png").exists()


@pytest.mark.parametrize("options", [[], ["--json"]])
def test_a_full_standard_output_is_one_line_and_exit_1(mk3s_gcode, options):
    """``foamslicer estimate f.gcode > /dev/full``: the report cannot be written; one line says so, exit
    code 1 (a traceback of OSError once)."""
    with open("/dev/full", "w") as full:
        r = subprocess.run([sys.executable, "-m", "slicer.cli", "estimate", str(mk3s_gcode), "-q", *options],
                           stdout=full, stderr=subprocess.PIPE, text=True, timeout=300)
    assert r.returncode == 1 and r.stderr == "foamslicer: error: cannot write the standard output: " \
        "No space left on device\n", r.stderr


# PrusaSlicer's files estimated without --printer: the firmware's limits and kind from the file, as
# PrusaSlicer's own estimate takes them. Its figure is within 1% on these; 3% is the bar (the tester's
# files were 13-31% over with junction deviation, 21.6% under without the settings' limits, 14.2%
# under with RepRapFirmware's M203 read in mm/s).
ACCELERATION_200 = tuple(a for axis in ("x", "y", "extruding", "travel")
                         for a in (f"--machine-max-acceleration-{axis}", "200"))


@pytest.mark.parametrize("flavor", ["marlin2", "marlin"])
def test_prusaslicer_jerk_file_is_planned_with_classic_jerk(tmp_path, flavor):
    """``M205 X10 Y10`` and no J (Marlin 2), or ``gcode_flavor = marlin`` (Marlin 1: jerk only)."""
    g = slice_mesh(extrude_polygon(shapely.Point(0, 0).buffer(12, 128), 8), tmp_path, "cyl",
                   "--gcode-flavor", flavor, *ACCELERATION_200)
    rep = report(g)
    assert rep["total_s"] == pytest.approx(prusa_estimate(g), rel=0.03)
    assert "classic jerk 10/10 mm/s, 200 mm/s²" in rep["limits"]
    why = "junctions planned with classic jerk" if flavor == "marlin2" else "gcode_flavor = marlin"
    assert any(why in n for n in rep["notes"]) and not any("sets no machine limits" in n for n in rep["notes"])
    # --printer says what the firmware is: its junction deviation, then the file's M201-M205.
    lim = planner_limits(load_printer("generic-marlin"))
    assert report(g, "--printer", "generic-marlin")["total_s"] == pytest.approx(estimate(g.read_text().splitlines(True), lim).total_s,
                                                                                abs=1e-3)


def test_time_estimate_only_limits_are_the_settings_at_the_files_end(tmp_path):
    """``--machine-limits-usage time_estimate_only``: no M201-M205 lines, the limits in the settings."""
    g = slice_mesh(box_mesh((20, 20, 10)), tmp_path, "box", "--machine-limits-usage", "time_estimate_only",
                   *(a.replace("200", "300") for a in ACCELERATION_200))
    text = g.read_text()
    assert "\nM201 " not in text and "; machine_max_acceleration_x = 300" in text
    rep = report(g)
    assert rep["total_s"] == pytest.approx(prusa_estimate(g), rel=0.03)
    assert rep["limits"].startswith("the slicer's machine limits in the file (marlin2): classic jerk")
    assert any("machine_limits_usage = time_estimate_only" in n for n in rep["notes"])


def test_reprapfirmware_file_reads_its_units(tmp_path):
    """RepRapFirmware's ``M203 X2400 Y2400 ; mm / min`` and ``M566`` jerk are in mm/min."""
    g = slice_mesh(box_mesh((20, 20, 10)), tmp_path, "box", "--gcode-flavor", "reprapfirmware",
                   "--machine-max-feedrate-x", "40", "--machine-max-feedrate-y", "40")
    assert "\nM203 X2400 Y2400 " in g.read_text() and "\nM566 " in g.read_text()
    rep = report(g)
    assert rep["total_s"] == pytest.approx(prusa_estimate(g), rel=0.03)
    assert any("M203 and M566 (jerk) read in mm/min" in n for n in rep["notes"])


def _fed(fifo, data: bytes):
    """A thread writing ``data`` into the named pipe ``fifo`` once a reader opens it (a reader that closes
    it early ends it too)."""
    import contextlib
    import threading

    def write():
        with contextlib.suppress(BrokenPipeError), open(fifo, "wb") as fh:
            fh.write(data)
    t = threading.Thread(target=write, daemon=True)
    t.start()
    return t


def test_a_pipe_is_estimated_as_its_file(tmp_path):
    """``estimate <(cat f.gcode)``, ``cat f.gcode | foamslicer estimate /dev/stdin``, a named pipe: the
    same report as the file's (a first open that checked the head took its first 64 KiB, with the
    file's own time, and the settings at its end were read from a second open that found nothing: the
    estimate was of the rest, with Marlin's defaults; a named pipe's second open waited for ever)."""
    g = slice_mesh(box_mesh((30, 30, 10)), tmp_path, "box", "--machine-limits-usage", "time_estimate_only",
                   "--fill-density", "20%")
    data = g.read_bytes()
    assert len(data) > 65536
    want = report(g)
    assert want["stated_s"] and want["limits"].startswith("the slicer's machine limits in the file")
    r = subprocess.run([sys.executable, "-m", "slicer.cli", "estimate", "/dev/stdin", "--json"], input=data,
                       capture_output=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {**want, "path": "/dev/stdin"}
    fifo = tmp_path / "fifo.gcode"
    os.mkfifo(fifo)
    writer = _fed(fifo, data)
    r = subprocess.run([sys.executable, "-m", "slicer.cli", "estimate", str(fifo), "--json"], capture_output=True,
                       text=True, timeout=120)
    writer.join(timeout=10)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {**want, "path": str(fifo)}


def test_plot_of_a_cura_raft_file_has_a_bar_for_the_time_before_layer_0(tmp_path):
    """Cura numbers a raft's layers below 0, which the estimate's layers leave out (the text says it:
    "11m 9s before the first"); the plot's first bar, ``<0``, holds that time, by feature (the raft is
    support), so the bars add up to the title's total: before, they were 20% of it."""
    from slicer.estimatecli import render_plot

    g = os.path.join(os.path.dirname(__file__), "data", "cura-ender3-raft.gcode")
    rep = estimate_file(g)
    before = rep.total_s - sum(rep.per_layer_s)
    assert before > 0.7 * rep.total_s                       # the raft: most of the print
    out = tmp_path / "raft.png"
    render_plot(rep, str(out))
    img = np.asarray(Image.open(out).convert("RGB"))[28:420 - 58, 64:900 - 16]    # the plot's area
    painted = np.zeros(img.shape[:2], bool)
    for colour in COLORS.values():
        painted |= (img == colour).all(axis=2)
    bar = img.shape[1] / (1 + len(rep.per_layer_s))
    heights = [painted[:, int((i + 0.5) * bar)].sum() for i in range(1 + len(rep.per_layer_s))]
    assert heights[0] / sum(heights) == pytest.approx(before / rep.total_s, abs=0.03)
    assert (img[:, :int(bar) - 1] == COLORS["support"]).all(axis=2).any()
