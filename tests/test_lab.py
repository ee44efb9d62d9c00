"""The lab workflow end to end through the CLI: specimens, imports in every format, fits, reports, and
bad input that leaves the database byte-for-byte unchanged."""

import csv
import hashlib
import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import synth_exports as sx

from printer.joblog import JobLog
from printer.lab import LabLog
from slicer.cli import main

TRUTH = {"S1": 900.0, "S2": 1100.0}
GAUGE, AREA = 25.0, 5.0 * 2.0            # ISO 527-2 1BA: L0 25 mm, 5 x 2 mm


@pytest.fixture(scope="module")
def series(tmp_path_factory):
    d = tmp_path_factory.mktemp("lab")
    db = d / "lab.sqlite"
    rc = main(["specimen", "iso527-1ba", "--foam", "knearest", "--series", "cell=2:3:2", "--name", "sweep",
               "-o", str(d / "out"), "--db", str(db), "-q"])
    assert rc == 0
    return d, db


def _state(db):
    """Bytes of the database and of any WAL/SHM beside it."""
    h = hashlib.sha256()
    for suffix in ("", "-wal", "-shm"):
        p = db.parent / (db.name + suffix)
        h.update(suffix.encode() + (p.read_bytes() if p.exists() else b"<none>"))
    return h.hexdigest()


def _run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_specimens_are_registered_with_headers_and_null_predictions(series):
    _, db = series
    with LabLog(db) as log:
        specs = log.specimens("sweep")
        assert [s["label"] for s in specs] == ["sweep/S1", "sweep/S2"]
        assert [s["series_value"] for s in specs] == [2.0, 3.0]
        assert specs[0]["gauge_length_mm"] == GAUGE and specs[0]["area_mm2"] == AREA
        for s in specs:
            text = Path(s["gcode_path"]).read_text()
            assert f"; foamslicer: specimen_label = {s['label']}" in text
            assert f"; foamslicer: cell = {s['series_value']:g}" in text
            assert "; foamslicer: engraved = S" in text
            assert "; foamslicer: infill_anchor_max = 0.0" in text     # the foam alone, the same along a series
            assert hashlib.sha256(text.encode()).hexdigest() == s["gcode_sha256"]
            p = log.prediction(s["id"])
            assert p["model"] is None and p["modulus_mpa"] is None and "no material model" in p["note"]


def test_imports_fits_and_report(series, capsys, tmp_path):
    _, db = series
    with LabLog(db) as log:
        s1, s2 = log.specimens("sweep")
    # a print job of S2's G-code in the job log: import by job id
    with JobLog(db) as jl:
        job = jl.start(file_path=s2["gcode_path"], file_sha256=s2["gcode_sha256"], port="/dev/null", baud=115200,
                       lines_total=10, foam={})
        jl.finish(job, "done", "all lines confirmed", lines_confirmed=10, last_line=12)
    files = []
    for i, (who, fmt, label) in enumerate([(["--specimen", "S1"], "bluehill", "S1"),
                                           (["--specimen", "sweep/S1"], "mts", "S1"),
                                           (["--sha", s1["gcode_sha256"][:12]], "generic", "S1"),
                                           (["--job", str(job)], "comma", "S2"),
                                           (["--sha", s2["gcode_sha256"]], "imperial", "S2")]):
        t, ext, force = sx.curve(E=TRUTH[label], gauge=GAUGE, area=AREA, seed=20 + i)
        p = tmp_path / f"{i}.csv"
        if fmt == "bluehill":
            sx.bluehill(p, t, ext, force, label=label)
        elif fmt == "mts":
            sx.mts(p, t, ext, force)
        else:
            sx.generic(p, t, ext, force, imperial=fmt == "imperial", decimal_comma=fmt == "comma")
        rc, out, err = _run(capsys, "lab", "import", str(p), *who, "--db", str(db))
        assert rc == 0, err
        res = json.loads(out)
        assert res["specimen"] == f"sweep/{label}"
        assert res["modulus_mpa"] == pytest.approx(TRUTH[label], rel=0.01)
        assert res["job"] == (job if who[0] == "--job" else None)
        # S1 was never printed: a note (not an error); S2's print finished
        assert ("no print of sweep/S1's G-code" in err) == (label == "S1") and err.count("\n") == (label == "S1")
        files.append(res["test"])
    with LabLog(db) as log:
        assert log.conn.execute("SELECT specimen_id FROM lab_prints WHERE job_id=?", (job,)).fetchone()[0] == s2["id"]
    # refit on a user strain window: a new fit row per test, the latest counts
    rc, out, _ = _run(capsys, "lab", "fit", "--series", "sweep", "--strain", "0.006:0.016", "--db", str(db))
    assert rc == 0 and len(out.splitlines()) == 5
    assert all(json.loads(ln)["method"] == "strain" for ln in out.splitlines())
    rc, out, err = _run(capsys, "lab", "report", "sweep", "-o", str(tmp_path / "rep"), "--db", str(db))
    assert rc == 0, err
    rep = tmp_path / "rep"
    for name in ("sweep-specimens.csv", "sweep-tests.csv", "sweep.md", "sweep-curves.png", "sweep-ratios.png"):
        assert (rep / name).stat().st_size > 0
    rows = list(csv.DictReader((rep / "sweep-specimens.csv").read_text().splitlines()))
    assert [r["tests"] for r in rows] == ["3", "2"]                       # repeat tests grouped
    e1, e2 = float(rows[0]["modulus_mpa_mean"]), float(rows[1]["modulus_mpa_mean"])
    assert e1 == pytest.approx(900, rel=0.01) and e2 == pytest.approx(1100, rel=0.01)
    assert float(rows[0]["modulus_mpa_sd"]) > 0
    assert float(rows[0]["ratio"]) == pytest.approx(e1 / ((e1 + e2) / 2), rel=1e-3)
    assert rows[0]["predicted_ratio"] == ""
    md = (rep / "sweep.md").read_text()
    assert "| sweep/S1 |" in md and "No predictions" in md
    from PIL import Image

    assert Image.open(rep / "sweep-curves.png").size == (900, 600)
    # the tests table names the print job of the test imported with --job, none for the others
    tests = list(csv.DictReader((rep / "sweep-tests.csv").read_text().splitlines()))
    assert [r["job"] for r in tests] == ["", "", "", str(job), ""] and [r["test"] for r in tests] == [
        str(t) for t in files]
    assert "| test | job | label |" in md and f"| {files[3]} | {job} | sweep/S2 |" in md


BAD = {
    "missing column": ('"Time","Extension"\n"(s)","(mm)"\n0,0\n1,1\n2,2\n3,3\n4,4\n',
                       ":1: no load or force column"),
    "wrong units": ('"Time","Extension","Load"\n"(s)","(N)","(N)"\n0,0,0\n1,1,1\n2,2,2\n3,3,3\n4,4,4\n',
                    ":2: unit 'N' of the extension column"),
    "non-numeric": ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n0,0,0\n1,0.1,1\n2,0.2,2\n3,0.3,oops\n4,.4,4\n',
                    ":6: 'oops' in the force column is not a number"),
    "extra field": ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n0,0,0\n1,0.1,1\n2,0.2,2,99\n3,0.3,3\n4,.4,4\n',
                    ":5: 4 fields, the header has 3"),
    "results table": ('"Specimen label","Modulus","Maximum Load","Tensile strain at Break"\n"","(MPa)","(N)","(%)"\n'
                      + "".join(f'"S{k}","1200","150","3"\n' for k in range(12)), ":1: a results table"),
    "never stretches": ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n' + "".join(f"{i},0.5,10\n" for i in range(50)),
                        ": the extension is 0.5 mm in every row"),
    "side by side": ('"Time","Extension","Load","Time","Extension","Load"\n"(s)","(mm)","(N)","(s)","(mm)","(N)"\n'
                     + "".join(f"{i},{i / 10},{i},{i},{i / 10},{2 * i}\n" for i in range(50)),
                     ":1: the columns time, extension, load repeat"),
    "ambiguous thousands": ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n'
                            + "".join(f'"{i}","{i}","{i},500"\n' for i in range(1, 50)),
                            ":3: '1,500' in the force column may be 1.5 or 1500"),
    "stress in mPa": ('"Time","Extension","Load","Stress"\n"(s)","(mm)","(N)","(mPa)"\n0,0,0,0\n',
                      ":2: unit 'mPa' of the stress column"),
}


@pytest.mark.parametrize("case", list(BAD) + ["unknown specimen", "unknown job", "unknown sha", "bad window",
                                              "negative modulus", "format mismatch"])
def test_bad_input_exits_2_and_leaves_the_database_unchanged(series, capsys, tmp_path, case):
    _, db = series
    p = tmp_path / "bad.csv"
    if case in BAD:
        p.write_text(BAD[case][0])
        who, expect = ["--specimen", "S1"], [str(p), BAD[case][1]]
    else:
        t, ext, force = sx.curve(gauge=GAUGE, area=AREA)
        sx.bluehill(p, t, ext, -force if case == "negative modulus" else force)
        who, expect = {"unknown specimen": (["--specimen", "S9"], ["no specimen S9"]),
                       "unknown job": (["--job", "999"], ["no print job 999"]),
                       "unknown sha": (["--sha", "0123456789abcdef"], ["no specimen whose G-code"]),
                       "bad window": (["--specimen", "S1", "--strain", "0.5:0.6"], ["only 0 samples"]),
                       "negative modulus": (["--specimen", "S1"], ["MPa, not positive"]),
                       "format mismatch": (["--specimen", "S1", "--format", "mts"],
                                           [f"{p}:7: --format mts", "looks like a bluehill export"])}[case]
    before = _state(db)
    rc, out, err = _run(capsys, "lab", "import", str(p), *who, "--db", str(db))
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("foamslicer: error: ")
    for e in expect:
        assert e in err
    assert _state(db) == before


def test_unknown_series_and_missing_log(series, capsys, tmp_path):
    _, db = series
    before = _state(db)
    rc, _, err = _run(capsys, "lab", "report", "nope", "-o", str(tmp_path / "r"), "--db", str(db))
    assert rc == 2 and "no series nope" in err and "sweep" in err
    for argv in (["specimens", "--series", "nope"], ["specimens", "--series", ""], ["fit", "--series", "nope"]):
        rc, out, err = _run(capsys, "lab", *argv, "--db", str(db))
        assert rc == 2 and out == "" and err.count("\n") == 1
        assert f"no series {argv[-1]} in the lab log" in err and "(series: sweep)" in err
    assert _state(db) == before
    rc, _, err = _run(capsys, "lab", "import", "x.csv", "--specimen", "S1", "--db", str(tmp_path / "none.sqlite"))
    assert rc == 2 and not (tmp_path / "none.sqlite").exists()


def test_specimens_list_shows_the_swept_value_or_a_dash(series, capsys, tmp_path):
    _, db = series
    rc, out, _ = _run(capsys, "lab", "specimens", "--series", "sweep", "--db", str(db))
    assert rc == 0 and [ln.split("\t")[2] for ln in out.splitlines()] == ["cell=2", "cell=3"]
    plain = tmp_path / "plain.sqlite"
    assert main(["specimen", "iso527-1ba", "-o", str(tmp_path / "o"), "--db", str(plain), "-q"]) == 0
    capsys.readouterr()
    rc, out, _ = _run(capsys, "lab", "specimens", "--db", str(plain))
    assert rc == 0 and out.split("\t")[:4] == ["iso527-1ba/S1", "iso527-1ba", "-", "0 tests"]


def test_thin_specimen_header_says_nothing_is_engraved(tmp_path, capsys):
    """Too thin for a cut 2 layers deep: the G-code is the --no-engrave one, header line included."""
    texts = []
    for name, extra in (("a", []), ("b", ["--no-engrave"])):
        assert main(["specimen", "iso527-1ba", "--thickness", "1.0", "-o", str(tmp_path / name), "--no-log", "-q",
                     *extra]) == 0
        texts.append((tmp_path / name / "iso527-1ba-S1.gcode").read_text())
    assert "; foamslicer: engraved = \n" in texts[0] and "thickness_mm = 1\n" in texts[0]
    assert texts[0] == texts[1]


@pytest.mark.parametrize("argv, expect", [
    (["--thickness", "0"], "--thickness 0: out of range (0.4..50 mm)"),
    (["--name", ""], "--name '': a series name may not be empty"),
    (["--name", "a/b"], "may not contain '/'"),
    (["--series", "density=0:1:3"], "error: specimen iso527-1ba-density/S2 (density = 0.5): cone foam: --cell 2 at "
                                     "density 0.5 (cells 4x finer) asks for 228% fill, more than the beads can hold "
                                     "(they would lie on each other): use --cell 4.554 or more, or a density below "
                                     "0.166"),
    # the swept value is the constant parameter, which a field that varies overrides at every site
    (["--series", "mu=0.3:0.6:2", "--field", "mu=linear from=0,0,0 to=75,0,0 values=0.3,0.6"],
     "error: --series sweeps mu, which the field mu (linear x 0..75 mm: 0.3..0.6) sets everywhere: the specimens "
     "would all print alike"),
    (["--foam", "knearest", "--series", "stretch=1:2:2", "--field", "stretch=linear from=0,0,0 to=75,0,0 values=1,2"],
     "--series sweeps stretch, which the field stretch (linear x 0..75 mm: 1..2) sets everywhere"),
])
def test_bad_specimen_options_refused_before_writing(series, capsys, tmp_path, argv, expect):
    _, db = series
    before = _state(db)
    rc, out, err = _run(capsys, "specimen", "iso527-1ba", *argv, "-o", str(tmp_path / "o"), "--db", str(db), "-q")
    assert rc == 2 and out == "" and err.count("\n") == 1 and expect in err
    assert not (tmp_path / "o").exists() and _state(db) == before


def test_a_theta_series_under_a_theta_field_moves_the_tandem(capsys, tmp_path):
    """The cone foam's constant theta sets the apex of the theta-mu tandem that a theta field moves mu
    along (docs/fields.md): a theta series still changes the print, and is not refused."""
    rc = main(["specimen", "iso527-1ba", "--thickness", "0.6", "--top-layers", "0", "--bottom-layers", "0",
               "--series", "theta=50:60:2", "--field", "theta=linear from=0,0,0 to=75,0,0 values=50,60",
               "-o", str(tmp_path / "o"), "--no-log", "-q"])
    assert rc == 0
    moves = [[ln for ln in (tmp_path / "o" / f"iso527-1ba-theta-S{i}.gcode").read_text().splitlines()
              if not ln.startswith(";")] for i in (1, 2)]
    assert moves[0] != moves[1]


def test_series_name_taken_refused_before_writing(series, capsys, tmp_path):
    _, db = series
    before = _state(db)
    rc, _, err = _run(capsys, "specimen", "iso527-1ba", "--foam", "knearest", "--name", "sweep", "--series",
                      "cell=2:3:2", "-o", str(tmp_path / "o"), "--db", str(db), "-q")
    assert rc == 2 and "already in the lab log" in err
    assert not (tmp_path / "o").exists() and _state(db) == before


def test_migration_2_applies_to_a_version_1_database(tmp_path):
    from printer import db as dbmod

    p = tmp_path / "old.sqlite"
    c = sqlite3.connect(p)
    for stmt in dbmod._statements(dbmod.MIGRATIONS[0]):
        c.execute(stmt)
    c.execute("PRAGMA user_version = 1")
    c.commit()
    c.close()
    conn = dbmod.connect(p)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == len(dbmod.MIGRATIONS)
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"lab_specimens", "lab_prints", "lab_tests", "lab_fits", "lab_predictions", "print_jobs"} <= tables
    conn.close()


def test_specimen_gcode_is_the_same_for_any_threads(tmp_path, capsys):
    """--threads plans each specimen's layers in worker processes; the files are the same bytes."""
    digests = []
    for t in ("1", "2"):
        rc = main(["specimen", "iso527-1ba", "--series", "mu=0.4:0.8:2", "-o", str(tmp_path / t), "--no-log", "-q",
                   "--threads", t])
        assert rc == 0
        digests.append([json.loads(line)["sha256"] for line in capsys.readouterr().out.splitlines()])
    assert len(digests[0]) == 2 and digests[0] == digests[1]


# --------------------------------------------------------------------------
# stress-strain exports, duplicate imports, report folders

@pytest.fixture(scope="module")
def lab2(tmp_path_factory):
    """A lab log of its own (two specimens, series 'dup'): these tests add tests to it."""
    d = tmp_path_factory.mktemp("lab2")
    db = d / "lab.sqlite"
    assert main(["specimen", "iso527-1ba", "--series", "mu=0.4:0.6:2", "--name", "dup", "-o", str(d / "out"),
                 "--db", str(db), "-q"]) == 0
    return d, db


def _stress_strain(path, seed, bluehill=False):
    """An export with strain (%) and stress (MPa) but no extension or load: generic, or Bluehill's
    'Tensile strain'/'Tensile stress' columns."""
    t, ext, force = sx.curve(E=1000.0, gauge=GAUGE, area=AREA, seed=seed)
    rows = list(zip(t, ext / GAUGE * 100, force / AREA))
    if bluehill:
        lines = ['"Results Table 1"', '"Specimen label","S2"', "",
                 '"Time","Tensile strain (Extension)","Tensile stress"', '"(s)","(%)","(MPa)"']
        lines += [f'"{a:.5f}","{b:.5f}","{c:.5f}"' for a, b, c in rows]
    else:
        lines = ["Time (s),Strain (%),Stress (MPa)"] + [f"{a:.4f},{b:.6f},{c:.6f}" for a, b, c in rows]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path, len(rows)


def _n_tests(db, label):
    with LabLog(db) as log:
        return len(log.tests(log.specimen(label=label)["id"]))


@pytest.mark.parametrize("bluehill", [False, True])
def test_a_stress_strain_export_imports_once_and_prints_its_points(lab2, capsys, tmp_path, bluehill):
    """No load column: the JSON line counts the stress samples (it crashed after the commit, so each
    retry stored another copy)."""
    _, db = lab2
    p, n = _stress_strain(tmp_path / "ss.csv", seed=40 + bluehill, bluehill=bluehill)
    before = _n_tests(db, "dup/S2")
    rc, out, err = _run(capsys, "lab", "import", str(p), "--specimen", "dup/S2", "--db", str(db))
    assert rc == 0, err
    res = json.loads(out)
    assert res["points"] == n and res["format"] == ("bluehill" if bluehill else "generic")
    assert res["modulus_mpa"] == pytest.approx(1000.0, rel=0.01)
    assert _n_tests(db, "dup/S2") == before + 1
    with LabLog(db) as log:
        assert log.conn.execute("SELECT n_points FROM lab_tests WHERE id=?", (res["test"],)).fetchone()[0] == n


def test_the_same_export_twice_is_refused_for_any_specimen(lab2, capsys, tmp_path):
    """A second import of the same bytes would be a second 'repeat test' (or, for another specimen,
    a mixed-up file): one line naming the file and the test it is, exit 2, nothing stored."""
    _, db = lab2
    t, ext, force = sx.curve(E=TRUTH["S1"], gauge=GAUGE, area=AREA, seed=50)
    p = sx.bluehill(tmp_path / "run1.csv", t, ext, force)
    rc, out, err = _run(capsys, "lab", "import", str(p), "--specimen", "dup/S1", "--db", str(db))
    assert rc == 0, err
    tid = json.loads(out)["test"]
    copy = tmp_path / "renamed.csv"
    copy.write_bytes(p.read_bytes())
    before = _state(db)
    for path, who, expect in [(p, ["dup/S1"], [f"{p} is already test {tid} of dup/S1", "nothing stored"]),
                              (p, ["dup/S1", "--no-fit"], [f"{p} is already test {tid} of dup/S1"]),
                              (p, ["dup/S1", "--strain", "0.5:0.6"], [f"already test {tid}"]),   # before the fit
                              (copy, ["S1"], [f"{copy} is already test {tid} of dup/S1", f"from {p}"]),
                              (p, ["dup/S2"], [f"{p} is already test {tid}, of specimen dup/S1", "not dup/S2"])]:
        rc, out, err = _run(capsys, "lab", "import", str(path), "--specimen", *who, "--db", str(db))
        assert rc == 2 and out == ""
        assert err.count("\n") == 1 and err.startswith("foamslicer: error: ")
        for e in expect:
            assert e in err
        assert _state(db) == before
    # the refusal is in LabLog itself too (inside the import's transaction), not only in the CLI
    from printer.tensile import read_export
    from slicer.errors import UserError

    with LabLog(db) as log, pytest.raises(UserError, match=f"already test {tid}"):
        log.import_test(log.specimen(label="dup/S2"), read_export(str(copy)), None)
    assert _state(db) == before


def _report_files(d):
    return sorted(p.name for p in Path(d).rglob("*")) if Path(d).is_dir() else []


@pytest.mark.parametrize("case", ["a file", "under a file", "unwritable", "name taken by a folder"])
def test_report_into_no_folder_is_one_line_and_writes_nothing(lab2, capsys, tmp_path, case):
    _, db = lab2
    f = tmp_path / "raw.gcode"
    f.write_text("G28\n")
    if case == "name taken by a folder":
        out = tmp_path / "rep"
        (out / "dup.md").mkdir(parents=True)
        expect = f"{out / 'dup.md'} is a folder"
    else:
        out, expect = {"a file": (f, f"-o {f}: not a folder"),
                       "under a file": (f / "rep", f"{f} is a file, not a folder"),
                       "unwritable": (Path("/proc/foamslicer-report"), "cannot create the folder")}[case]
    if case == "unwritable" and not Path("/proc/self").exists():
        pytest.skip("needs Linux's /proc")
    listing = _report_files(tmp_path)
    rc, stdout, err = _run(capsys, "lab", "report", "dup", "-o", str(out), "--db", str(db))
    assert rc == 2 and stdout == ""
    assert err.count("\n") == 1 and err.startswith("foamslicer: error: ") and expect in err
    assert _report_files(tmp_path) == listing and f.read_text() == "G28\n"


def test_a_report_is_written_whole_or_not_at_all(lab2, capsys, tmp_path, monkeypatch):
    """The disk fills while the last picture is written: the folder keeps the previous report, and
    a new folder is not left behind."""
    from printer import labplots
    from slicer.errors import OutputFailed

    _, db = lab2
    t, ext, force = sx.curve(E=TRUTH["S2"], gauge=GAUGE, area=AREA, seed=60)
    p = sx.mts(tmp_path / "run.csv", t, ext, force)
    assert _run(capsys, "lab", "import", str(p), "--specimen", "dup/S2", "--db", str(db))[0] == 0
    rep = tmp_path / "rep"
    assert _run(capsys, "lab", "report", "dup", "-o", str(rep), "--db", str(db))[0] == 0
    old = {q.name: q.read_bytes() for q in rep.iterdir()}
    assert len(old) == 5
    t, ext, force = sx.curve(E=TRUTH["S1"], gauge=GAUGE, area=AREA, seed=61)
    p = sx.mts(tmp_path / "run2.csv", t, ext, force)
    assert _run(capsys, "lab", "import", str(p), "--specimen", "dup/S1", "--db", str(db))[0] == 0

    def full(path, *a, **k):
        Path(path).write_bytes(b"\x89PNG half")
        raise OutputFailed(f"{path}: No space left on device while writing; nothing was written")

    monkeypatch.setattr(labplots, "ratios_png", full)
    for out in (rep, tmp_path / "new" / "rep"):
        rc, stdout, err = _run(capsys, "lab", "report", "dup", "-o", str(out), "--db", str(db))
        assert rc == 1 and stdout == "" and err.count("\n") == 1 and "No space left" in err
    assert {q.name: q.read_bytes() for q in rep.iterdir()} == old
    assert not (tmp_path / "new").exists()
    monkeypatch.undo()
    rc, _, err = _run(capsys, "lab", "report", "dup", "-o", str(rep), "--db", str(db))
    assert rc == 0, err
    assert sorted(q.name for q in rep.iterdir()) == sorted(old) and (rep / "dup-tests.csv").read_bytes() != old[
        "dup-tests.csv"]


def test_specimens_under_a_file_refused_before_writing(capsys, tmp_path):
    f = tmp_path / "raw.gcode"
    f.write_text("G28\n")
    rc, out, err = _run(capsys, "specimen", "iso527-1ba", "-o", str(f / "o"), "--no-log", "-q")
    assert rc == 2 and out == "" and err.count("\n") == 1 and f"{f} is a file, not a folder" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw.gcode"]


# --------------------------------------------------------------------------
# deleting tests, counts and spreads, curves in one unit

@pytest.fixture(scope="module")
def fix_template(tmp_path_factory):
    d = tmp_path_factory.mktemp("lab3")
    db = d / "lab.sqlite"
    assert main(["specimen", "iso527-1ba", "--series", "mu=0.4:0.6:2", "--name", "fix", "-o", str(d / "out"),
                 "--db", str(db), "-q"]) == 0
    return db


@pytest.fixture
def fix_db(fix_template, tmp_path):
    """A fresh copy (SQLite's backup) of a lab log with the specimens fix/S1 and fix/S2 and no tests."""
    db = tmp_path / "lab.sqlite"
    src, dst = sqlite3.connect(fix_template), sqlite3.connect(db)
    src.backup(dst)
    src.close()
    dst.close()
    return db


def _count(db, table):
    c = sqlite3.connect(db)
    try:
        return c.execute(f"SELECT count(*) FROM {table}").fetchone()[0]
    finally:
        c.close()


def test_a_test_on_the_wrong_specimen_is_deleted_and_imported_again(fix_db, capsys, tmp_path):
    db = fix_db
    t, ext, force = sx.curve(E=1000.0, gauge=GAUGE, area=AREA, seed=70)
    p = sx.bluehill(tmp_path / "run.csv", t, ext, force)
    rc, out, err = _run(capsys, "lab", "import", str(p), "--specimen", "fix/S1", "--db", str(db))   # wrong one
    assert rc == 0, err
    tid = json.loads(out)["test"]
    assert _run(capsys, "lab", "fit", "--test", str(tid), "--strain", "0.006:0.016", "--db", str(db))[0] == 0
    rc, _, err = _run(capsys, "lab", "import", str(p), "--specimen", "fix/S2", "--db", str(db))
    assert rc == 2 and f"already test {tid}, of specimen fix/S1" in err
    before = _state(db)
    for ids in (["999"], [str(tid), "999"]):                  # an unknown id: one line, nothing deleted
        rc, out, err = _run(capsys, "lab", "delete", *ids, "--db", str(db))
        assert rc == 2 and out == "" and err.count("\n") == 1 and "no test 999 in the lab log" in err
        assert "nothing deleted" in err and _state(db) == before
    rc, out, err = _run(capsys, "lab", "delete", str(tid), "--db", str(db))
    assert rc == 0, err
    assert json.loads(out) == {"deleted": tid, "specimen": "fix/S1", "job": None, "source": str(p.resolve()),
                               "fits": 2}
    assert _count(db, "lab_tests") == 0 and _count(db, "lab_fits") == 0
    rc, out, err = _run(capsys, "lab", "import", str(p), "--specimen", "fix/S2", "--db", str(db))
    assert rc == 0, err
    assert json.loads(out)["specimen"] == "fix/S2"
    # the freed id is never given again (AUTOINCREMENT, migration 3): the correction run twice
    # deletes nothing, where it used to delete the good test that had taken id tid
    assert json.loads(out)["test"] == tid + 1
    with LabLog(db) as log:
        assert log.latest_fit(tid + 1)["id"] > 2                 # nor a fit's id (test tid had fits 1, 2)
    before = _state(db)
    rc, out, err = _run(capsys, "lab", "delete", str(tid), "--db", str(db))
    assert rc == 2 and out == "" and f"no test {tid} in the lab log" in err and _state(db) == before


def test_a_schema_2_lab_log_upgrades_in_place_keeping_its_rows_and_ids(tmp_path, capsys, monkeypatch):
    """A lab log written by this code at schema 2 (migrations 1 and 2 alone): tests 1 and 3 (2 was
    deleted) with fits. Migrations 3 (AUTOINCREMENT ids) and 4 (lab_tests.job_id) bring it up to date
    in place: every row kept with its id, the foreign keys and indexes kept, the sequence at the
    highest id, so that once test 3 is deleted the next import is test 4, not 3 again."""
    from printer import db as dbmod

    db = tmp_path / "old.sqlite"
    monkeypatch.setattr(dbmod, "MIGRATIONS", dbmod.MIGRATIONS[:2])
    with LabLog(db, write=True) as log:
        log.add_specimens([{"label": "old/S1", "short_label": "S1", "series": "old", "kind": "iso527-1ba",
                            "test_mode": "tension", "gauge_length_mm": GAUGE, "width_mm": 5.0, "thickness_mm": 2.0,
                            "area_mm2": AREA, "foam": {"foam": "cone", "mu": 0.4}, "series_param": None,
                            "series_value": None, "gcode_path": None, "gcode_sha256": None, "stl_path": None}])
        assert log.conn.execute("PRAGMA user_version").fetchone()[0] == 2
        data = json.dumps({"time": [0, 1, 2], "extension": [0, 0.1, 0.2], "force": [0, 10, 20]})
        for i in (1, 2, 3):             # as the old import wrote them (no job_id column)
            log.conn.execute("INSERT INTO lab_tests (specimen_id, source_path, source_sha256, format, imported_at,"
                             " columns, meta, n_points, data) VALUES (1, ?, ?, 'generic', ?, '{}', '{}', 3, ?)",
                             (f"/lab/r{i}.csv", f"{i}" * 64, 1000.0 + i, data))
            for j in range(2):
                log.conn.execute("INSERT INTO lab_fits (test_id, method, modulus_mpa, intercept_mpa, strain_lo,"
                                 " strain_hi, n_points, r2, rms_mpa, fitted_at) VALUES (?, 'auto', ?, 0, 0, 0.01,"
                                 " 3, 1, 0, ?)", (i, 900.0 + 10 * i + j, 2000.0 + i))
        log.conn.execute("DELETE FROM lab_fits WHERE test_id=2")
        log.conn.execute("DELETE FROM lab_tests WHERE id=2")
    old = sqlite3.connect(db)
    tests_before = old.execute("SELECT * FROM lab_tests ORDER BY id").fetchall()
    fits_before = old.execute("SELECT * FROM lab_fits ORDER BY id").fetchall()
    old.close()
    assert [t[0] for t in tests_before] == [1, 3] and [f[0] for f in fits_before] == [1, 2, 5, 6]
    monkeypatch.undo()

    rc, out, err = _run(capsys, "lab", "specimens", "--db", str(db))          # opening it upgrades it
    assert rc == 0 and "old/S1" in out and "2 tests" in out, err
    c = sqlite3.connect(db)
    assert c.execute("PRAGMA user_version").fetchone()[0] == len(dbmod.MIGRATIONS) == 4
    assert [t[:-1] for t in c.execute("SELECT * FROM lab_tests ORDER BY id")] == tests_before     # job_id last
    assert [t[-1] for t in c.execute("SELECT * FROM lab_tests")] == [None, None]
    assert c.execute("SELECT * FROM lab_fits ORDER BY id").fetchall() == fits_before
    assert dict(c.execute("SELECT name, seq FROM sqlite_sequence")) == {"lab_tests": 3, "lab_fits": 6}
    for table in ("lab_tests", "lab_fits"):
        assert "AUTOINCREMENT" in c.execute("SELECT sql FROM sqlite_master WHERE name=?", (table,)).fetchone()[0]
    assert {(r[2], r[3], r[4]) for r in c.execute("PRAGMA foreign_key_list(lab_fits)")} == {("lab_tests", "test_id",
                                                                                              "id")}
    assert {(r[2], r[3]) for r in c.execute("PRAGMA foreign_key_list(lab_tests)")} == {
        ("lab_specimens", "specimen_id"), ("print_jobs", "job_id")}
    indexes = {r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type='index'")}
    assert {"lab_tests_specimen", "lab_fits_test", "lab_tests_job"} <= indexes
    assert c.execute("PRAGMA foreign_key_check").fetchall() == []
    c.close()
    rc, out, err = _run(capsys, "lab", "delete", "3", "--db", str(db))
    assert rc == 0 and json.loads(out)["deleted"] == 3, err
    t, ext, force = sx.curve(E=1000.0, gauge=GAUGE, area=AREA, seed=77)
    rc, out, err = _run(capsys, "lab", "import", str(sx.mts(tmp_path / "new.csv", t, ext, force)),
                        "--specimen", "old/S1", "--db", str(db))
    assert rc == 0 and json.loads(out)["test"] == 4, err                       # not 3 again
    with LabLog(db) as log:
        assert log.latest_fit(4)["id"] == 7


@pytest.fixture(scope="module")
def thin_template(tmp_path_factory):
    """A lab log with the series thin (two 0.4 mm thick 1BA specimens, cell 2 and 3, their mu graded
    along x): quick to print on the emulator."""
    d = tmp_path_factory.mktemp("thin")
    db = d / "lab.sqlite"
    assert main(["specimen", "iso527-1ba", "--thickness", "0.4", "--series", "cell=2:3:2", "--name", "thin",
                 "--field", "mu=linear from=0,0,0 to=75,0,0 values=0.4,0.8", "-o", str(d / "out"),
                 "--db", str(db), "-q"]) == 0
    return db


@pytest.fixture
def thin_db(thin_template, tmp_path):
    """A fresh copy of thin_template's log, and of its G-code (the tests print and edit it)."""
    db = tmp_path / "lab.sqlite"
    src, dst = sqlite3.connect(thin_template), sqlite3.connect(db)
    src.backup(dst)
    src.close()
    dst.close()
    with LabLog(db, write=True) as log:
        for s in log.specimens("thin"):
            g = tmp_path / Path(s["gcode_path"]).name
            g.write_bytes(Path(s["gcode_path"]).read_bytes())
            log.conn.execute("UPDATE lab_specimens SET gcode_path=? WHERE id=?", (str(g), s["id"]))
    return db


def _print(db, gcode, emu, resume_of=None):
    """Print ``gcode`` (or resume job ``resume_of``) on the emulator, logged in ``db``: the job's row."""
    from printer.job import PrintJob
    from printer.protocol import Config

    with JobLog(db) as jl:
        r = PrintJob(str(gcode) if gcode else None, emu.port, 500_000, log=jl, resume_of=resume_of,
                     config=Config(connect_timeout=0.5, response_timeout=0.5)).run()
        return jl.get(r.job_id)


def _export(tmp_path, name, seed, E=1000.0):
    t, ext, force = sx.curve(E=E, gauge=GAUGE, area=5.0 * 0.4, seed=seed)
    return str(sx.mts(tmp_path / name, t, ext, force))


def test_import_by_a_job_that_did_not_print_the_specimen_whole_is_refused(thin_db, capsys, tmp_path):
    """A job reset mid-print, or cancelled before any line went out, did not print the specimen the
    log describes: --job refuses it in one line naming the outcome and where it stopped, and how to
    import regardless; nothing is stored. Once a resume of it finished, the part is whole and --job
    takes the old job too; the test keeps the job given."""
    from marlin_emulator import EmulatorProcess, Faults

    db = thin_db
    with LabLog(db) as log:
        s1 = log.specimen(label="thin/S1")
    with EmulatorProcess(baud=500_000, faults=Faults(reset_at=300), heat_rate=5000.0) as emu:
        first = _print(db, s1["gcode_path"], emu)
        assert first["outcome"] == "reset" and 0 < first["lines_confirmed"] < first["lines_total"]
        with JobLog(db) as jl:                # as print logs a SIGTERM while connecting
            cancelled = jl.start(file_path=s1["gcode_path"], file_sha256=s1["gcode_sha256"], port=emu.port,
                                 baud=500_000, lines_total=first["lines_total"], foam={})
            jl.finish(cancelled, "cancelled", "cancelled by SIGTERM while connecting: no line of the file was sent")
        before = _state(db)
        for job, why in ((first["id"], (f"(reset: stopped after file line {first['last_line']}, "
                                        f"{first['lines_confirmed']} of the file's {first['lines_total']} commands "
                                        "confirmed)")),
                         (cancelled, "(cancelled: no line of the file was confirmed)")):
            rc, out, err = _run(capsys, "lab", "import", _export(tmp_path, f"r{job}.csv", 90 + job), "--job", str(job),
                                "--db", str(db))
            assert rc == 2 and out == "" and err.count("\n") == 1, err
            assert f"print job {job} in {db} did not finish {why}" in err
            assert "specimen thin/S1 is not whole; nothing stored" in err and "--specimen thin/S1" in err
            assert _state(db) == before
        second = _print(db, None, emu, resume_of=first["id"])
    assert second["outcome"] == "done", second["message"]
    for i, job in enumerate((first["id"], second["id"])):      # finished by its resume: whole
        rc, out, err = _run(capsys, "lab", "import", _export(tmp_path, f"ok{i}.csv", 95 + i), "--job", str(job),
                            "--db", str(db))
        assert rc == 0 and err == "", err
        res = json.loads(out)
        assert res["specimen"] == "thin/S1" and res["job"] == job
        with LabLog(db) as log:
            assert log.conn.execute("SELECT job_id FROM lab_tests WHERE id=?", (res["test"],)).fetchone()[0] == job
    rc, out, err = _run(capsys, "lab", "import", _export(tmp_path, "r.csv", 97), "--specimen", "thin/S1",
                        "--db", str(db))
    assert rc == 0 and err == "" and json.loads(out)["job"] is None, err     # printed whole: no note


def test_an_edited_specimen_printed_says_so_and_a_specimen_never_printed_is_noted(thin_db, capsys, tmp_path):
    """S1's G-code edited after 'foamslicer specimen' (a temperature), then printed: --job names the
    specimen its header names and says the file differs from what was written, naming the database,
    rather than that no such specimen exists. --specimen imports it with a note that no print of the
    registered G-code is on record."""
    import re

    from marlin_emulator import EmulatorProcess

    db = thin_db
    with LabLog(db) as log:
        s1 = log.specimen(label="thin/S1")
    g = Path(s1["gcode_path"])
    text, n = re.subn(r"^M104 S(\d+)$", lambda m: f"M104 S{int(m.group(1)) - 5}", g.read_text(), count=1,
                      flags=re.MULTILINE)
    assert n == 1
    g.write_text(text)                                     # edited in place, the same path
    with EmulatorProcess(baud=500_000, heat_rate=5000.0) as emu:
        job = _print(db, g, emu)
    assert job["outcome"] == "done" and job["file_sha256"] != s1["gcode_sha256"]
    before = _state(db)
    rc, out, err = _run(capsys, "lab", "import", _export(tmp_path, "a.csv", 60), "--job", str(job["id"]),
                        "--db", str(db))
    assert rc == 2 and out == "" and err.count("\n") == 1 and _state(db) == before
    assert (f"print job {job['id']} printed {g}, whose header names specimen thin/S1 of the lab log {db}, but "
            "whose contents differ from what 'foamslicer specimen' wrote") in err
    assert f"{job['file_sha256'][:12]} against {s1['gcode_sha256'][:12]}: edited since" in err
    assert "--specimen thin/S1" in err and "write specimens with" not in err
    rc, out, err = _run(capsys, "lab", "import", _export(tmp_path, "a.csv", 60), "--specimen", "thin/S1",
                        "--db", str(db))
    assert rc == 0 and json.loads(out)["specimen"] == "thin/S1"
    assert err.count("\n") == 1 and err.startswith("foamslicer: note: no print of thin/S1's G-code")
    assert f"is on record in {db}" in err


def test_export_writes_every_test_with_its_job_specimen_foam_and_fit(thin_db, capsys, tmp_path):
    """lab export: one row per test with its job, specimen, swept value, the foam's parameters and
    fields as stored, gauge length, area, the latest fit's modulus and window (the figures as stored,
    unrounded), the strain source and the source file; CSV or --json, written whole. A bad output
    name is one line, exit 2, writing nothing."""
    db = thin_db
    with LabLog(db) as log:
        _, s2 = log.specimens("thin")
    with JobLog(db) as jl:
        job = jl.start(file_path=s2["gcode_path"], file_sha256=s2["gcode_sha256"], port="/dev/null", baud=115200,
                       lines_total=10, foam={})
        jl.finish(job, "done", "all lines confirmed", lines_confirmed=10, last_line=10)
    a, b = _export(tmp_path, "a.csv", 61), _export(tmp_path, "b.csv", 62, E=1200.0)
    assert _run(capsys, "lab", "import", a, "--specimen", "thin/S1", "--no-fit", "--db", str(db))[0] == 0
    assert _run(capsys, "lab", "import", b, "--job", str(job), "--db", str(db))[0] == 0
    assert _run(capsys, "lab", "fit", "--test", "2", "--strain", "0.006:0.016", "--db", str(db))[0] == 0
    rc, out, err = _run(capsys, "lab", "export", "-o", str(tmp_path / "all.csv"), "--db", str(db))
    assert rc == 0 and json.loads(out) == {"tests": 2, "out": str(tmp_path / "all.csv")}, err
    rows = list(csv.DictReader((tmp_path / "all.csv").read_text().splitlines()))
    with LabLog(db) as log:
        fit = log.latest_fit(2)
    foam2 = json.loads(s2["foam"])
    assert "field mu" in foam2 and foam2["cell"] == 3.0
    r1, r2 = rows
    assert (r1["test"], r1["job"], r1["specimen"], r1["modulus_mpa"], r1["fits"]) == ("1", "", "thin/S1", "", "0")
    assert (r2["test"], r2["job"], r2["specimen"], r2["series"], r2["kind"]) == ("2", str(job), "thin/S2", "thin",
                                                                                   "iso527-1ba")
    assert (r2["series_param"], float(r2["series_value"]), float(r2["gauge_length_mm"]), float(r2["area_mm2"])) == (
        "cell", 3.0, GAUGE, 2.0)
    assert float(r2["modulus_mpa"]) == fit["modulus_mpa"] and r2["method"] == "strain" and r2["fits"] == "2"
    assert (float(r2["strain_lo"]), float(r2["strain_hi"])) == (fit["strain_lo"], fit["strain_hi"])
    assert r2["strain_from"] == "extension" and r2["source"] == str(Path(b).resolve())
    assert r2["foam"] == foam2["foam"] and r2["foam_field mu"] == foam2["field mu"]
    assert {k[len("foam_"):]: v for k, v in r2.items() if k.startswith("foam_")} == {
        k: v if isinstance(v, str) else json.dumps(v) for k, v in foam2.items() if k != "foam"}
    rc, out, err = _run(capsys, "lab", "export", "-o", str(tmp_path / "all.json"), "--json", "--db", str(db))
    assert rc == 0, err
    js = json.loads((tmp_path / "all.json").read_text())
    assert [r["test"] for r in js] == [1, 2] and js[1]["job"] == job and js[0]["job"] is None
    assert js[1]["foam"] == foam2 and js[1]["modulus_mpa"] == fit["modulus_mpa"] and js[0]["modulus_mpa"] is None
    assert {k for k in js[0]} == {*__import__("printer.labcli", fromlist=["x"]).EXPORT_COLUMNS, "foam"}
    # bad outputs: one line, exit 2, nothing written; an old export is left as it was
    old = (tmp_path / "all.csv").read_bytes()
    before = _state(db)
    for argv, msg in ((["-o", str(tmp_path / "all.txt")], "name it .csv"),
                      (["-o", str(tmp_path / "all.csv"), "--json"], "name it .json"),
                      (["-o", str(tmp_path / "none" / "all.csv")], "does not exist"),
                      (["-o", str(tmp_path / "all.csv"), "--series", "nope"], "no series nope")):
        rc, out, err = _run(capsys, "lab", "export", *argv, "--db", str(db))
        assert rc == 2 and out == "" and err.count("\n") == 1 and msg in err, err
    assert (tmp_path / "all.csv").read_bytes() == old and _state(db) == before
    assert not (tmp_path / "all.txt").exists() and not list(tmp_path.glob(".foamslicer-*"))
    rc, out, err = _run(capsys, "lab", "export", "-o", str(tmp_path / "s1.csv"), "--series", "thin", "--db", str(db))
    assert rc == 0 and json.loads(out)["tests"] == 2, err


def test_report_counts_unfitted_tests_and_leaves_one_tests_spread_empty(fix_db, capsys, tmp_path):
    """S1: two tests, one stored with --no-fit; S2: one test. The report says 2 and 1 tests, as
    'lab specimens' does, 1 fitted each, and no spread (sd) for a single fitted test."""
    db = fix_db
    for i, (label, extra) in enumerate([("fix/S1", ["--no-fit"]), ("fix/S1", []), ("fix/S2", [])]):
        t, ext, force = sx.curve(E=TRUTH["S1"], gauge=GAUGE, area=AREA, seed=80 + i)
        p = sx.mts(tmp_path / f"r{i}.csv", t, ext, force)
        assert _run(capsys, "lab", "import", str(p), "--specimen", label, *extra, "--db", str(db))[0] == 0
    rc, out, _ = _run(capsys, "lab", "specimens", "--db", str(db))
    assert [ln.split("\t")[3] for ln in out.splitlines()] == ["2 tests", "1 tests"]
    rc, _, err = _run(capsys, "lab", "report", "fix", "-o", str(tmp_path / "rep"), "--db", str(db))
    assert rc == 0, err
    rows = list(csv.DictReader((tmp_path / "rep" / "fix-specimens.csv").read_text().splitlines()))
    assert [(r["tests"], r["fitted"], r["modulus_mpa_sd"]) for r in rows] == [("2", "1", ""), ("1", "1", "")]


def test_report_curves_are_all_stress_on_strain(fix_db, capsys, tmp_path):
    """The same run exported as load-extension and as strain-stress (with a crosshead column and
    an extensometer strain, too) plots as one curve: stress (MPa) on strain (mm/mm), not strain on a
    displacement axis and MPa on a force axis."""
    db = fix_db
    t, ext, force = sx.curve(E=1000.0, gauge=GAUGE, area=AREA, seed=90)
    a = sx.bluehill(tmp_path / "a.csv", t, ext, force)
    b, _ = _stress_strain(tmp_path / "b.csv", seed=90)
    c = tmp_path / "c.csv"
    c.write_text('"Time","Extension","Load","Tensile strain (Extensometer)"\n"(s)","(mm)","(N)","(%)"\n'
                 + "".join(f'"{x:.5f}","{1.3 * e:.6f}","{f:.5f}","{100 * e / GAUGE:.6f}"\n'
                           for x, e, f in zip(t, ext, force)))
    froms = []
    for p in (a, b, c):
        rc, out, err = _run(capsys, "lab", "import", str(p), "--specimen", "fix/S1", "--db", str(db))
        assert rc == 0, err
        froms.append(json.loads(out)["strain_from"])
    assert froms == ["extension", "strain", "strain"]
    from printer.labcli import _report_curves

    with LabLog(db) as log:
        curves = _report_curves(log, log.series_report("fix"))
    assert len(curves) == 3
    for cv in curves:
        np.testing.assert_allclose(cv["x"], ext / GAUGE, atol=2e-6)
        np.testing.assert_allclose(cv["y"], force / AREA, atol=2e-4)
        assert cv["window"] is not None
    rc, _, err = _run(capsys, "lab", "report", "fix", "-o", str(tmp_path / "rep"), "--db", str(db))
    assert rc == 0, err
    tests = list(csv.DictReader((tmp_path / "rep" / "fix-tests.csv").read_text().splitlines()))
    assert [r["strain_from"] for r in tests] == froms


@pytest.mark.parametrize("command", [["specimen", "iso527-1ba", "--no-log", "-q"], ["lab", "report", "fix"]])
def test_an_empty_output_folder_name_is_refused(capsys, tmp_path, monkeypatch, command):
    """``-o ''`` would be the current folder: refused in one line, nothing written there."""
    monkeypatch.chdir(tmp_path)
    rc, out, err = _run(capsys, *command, "-o", "", "--db", str(tmp_path / "none.sqlite"))
    assert rc == 2 and out == "" and err.count("\n") == 1 and "-o/--out is empty" in err
    assert list(tmp_path.iterdir()) == []


def test_an_interrupted_series_leaves_no_specimen_behind(tmp_path):
    """Ctrl-C once the first specimen's files are written, while the second is sliced: no STL without
    its G-code, no specimen of the series at all (they are staged and moved in together), no staging
    folder, nothing logged."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out, db = tmp_path / "out", tmp_path / "lab.sqlite"
    cmd = [sys.executable, "-m", "slicer.cli", "specimen", "iso527-1ba", "--series", "mu=0.4:0.6:3",
           "-o", str(out), "--db", str(db), "-q", "--threads", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not list(out.glob(".foamslicer-*.part/*S1.gcode")) and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        assert list(out.glob(".foamslicer-*.part/*S1.gcode")), "the first specimen was never written"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert not out.exists() or list(os.scandir(out)) == []
    if db.exists():
        assert sqlite3.connect(db).execute("SELECT COUNT(*) FROM lab_specimens").fetchone() == (0,)


# --------------------------------------------------------------------------
# a log held by another program, read-only logs, names that cannot be file names, full disks

@pytest.fixture
def held(monkeypatch):
    """``held(db)``: another program's connection holding the write lock of ``db`` (``BEGIN
    IMMEDIATE``) until the test ends; the wait for it is cut to 0.3 s."""
    from printer import db as dbmod

    monkeypatch.setattr(dbmod, "LOCK_WAIT_S", 0.3)
    conns = []

    def hold(db):
        c = sqlite3.connect(db, isolation_level=None)
        c.execute("BEGIN IMMEDIATE")
        conns.append(c)
        return c
    yield hold
    for c in conns:
        c.close()                           # (which rolls back a transaction still open)


def _one_line(rc, out, err, code=2):
    assert rc == code and out == "", err
    assert err.count("\n") == 1 and err.startswith("foamslicer: error: "), err


def test_every_write_to_a_held_lab_log_is_one_line(fix_db, capsys, tmp_path, held):
    """Another program holds the write lock past the wait: import, fit and delete say so in one line
    naming the database (they ended with a 'database is locked' traceback) and store nothing."""
    db = fix_db
    t, ext, force = sx.curve(E=1000.0, gauge=GAUGE, area=AREA, seed=100)
    first = sx.bluehill(tmp_path / "run1.csv", t, ext, force)
    rc, out, err = _run(capsys, "lab", "import", str(first), "--specimen", "fix/S1", "--db", str(db))
    assert rc == 0, err
    tid = json.loads(out)["test"]
    t, ext, force = sx.curve(E=1000.0, gauge=GAUGE, area=AREA, seed=101)
    second = sx.bluehill(tmp_path / "run2.csv", t, ext, force)
    counts = [_count(db, "lab_tests"), _count(db, "lab_fits")]
    hold = held(db)
    for argv in (["import", str(second), "--specimen", "fix/S1"], ["fit", "--series", "fix"],
                 ["delete", str(tid)]):
        rc, out, err = _run(capsys, "lab", *argv, "--db", str(db))
        _one_line(rc, out, err)
        assert f"cannot write the database {db} (database is locked): another program holds it" in err
    hold.execute("ROLLBACK")
    assert [_count(db, "lab_tests"), _count(db, "lab_fits")] == counts


def _specimen_files(out):
    return sorted(p.name for p in Path(out).rglob("*")) if Path(out).exists() else []


def test_a_series_for_a_held_lab_log_leaves_no_files(fix_db, capsys, tmp_path, held):
    """The log is held when the series' files are ready: nothing is moved into -o (the files came
    in before the rows, which then failed: specimens in the folder that the log did not have), the
    folder made for it is removed, no row is added; once the log is free the series goes in whole."""
    db = fix_db
    out = tmp_path / "new" / "out"
    hold = held(db)
    argv = ["specimen", "iso527-1ba", "--name", "held", "-o", str(out), "--db", str(db), "-q", "--threads", "1"]
    rc, stdout, err = _run(capsys, *argv)
    _one_line(rc, stdout, err)
    assert f"{db} (database is locked): another program holds it" in err
    assert not (tmp_path / "new").exists()
    hold.execute("ROLLBACK")
    with LabLog(db) as log:
        assert log.specimens("held") == []
    rc, stdout, err = _run(capsys, *argv)
    assert rc == 0, err
    assert _specimen_files(out) == ["held-S1.gcode", "held-S1.stl"]
    with LabLog(db) as log:
        assert [s["gcode_path"] for s in log.specimens("held")] == [str((out / "held-S1.gcode").absolute())]


@pytest.mark.parametrize("case", ["move fails", "commit fails", "signal after the commit"])
def test_a_series_goes_into_the_folder_and_the_log_together(fix_db, capsys, tmp_path, monkeypatch, case):
    """The rows are added before the files are moved in and committed after: a move or a commit that
    fails leaves the old files of those names as they were and no row; a signal that comes just
    after the commit leaves both (the log's word decides what is undone)."""
    import errno
    import os

    db, out = fix_db, tmp_path / "out"
    assert main(["specimen", "iso527-1ba", "--name", "two", "-o", str(out), "--no-log", "-q", "--threads", "1"]) == 0
    capsys.readouterr()
    old = {p.name: p.read_bytes() for p in out.iterdir()}
    assert sorted(old) == ["two-S1.gcode", "two-S1.stl"]
    if case == "move fails":
        real = os.replace

        def replace(src, dst, *a, **k):         # the second file into -o: an I/O error
            if Path(src).parent.name.endswith(".part") and Path(dst).parent == out and replace.n:
                raise OSError(errno.EIO, "Input/output error", str(dst))
            replace.n += Path(src).parent.name.endswith(".part") and Path(dst).parent == out
            return real(src, dst, *a, **k)
        replace.n = 0
        monkeypatch.setattr(os, "replace", replace)
        expect = (2, f"-o {out}: cannot move the files in (Input/output error)")
    elif case == "commit fails":
        from printer.lab import PendingSpecimens
        from slicer.errors import OutputFailed

        def commit(self):
            raise OutputFailed(f"cannot write the database {db} (database or disk is full); nothing was written")
        monkeypatch.setattr(PendingSpecimens, "commit", commit)
        expect = (1, "database or disk is full")
    else:
        from printer.lab import PendingSpecimens

        real = PendingSpecimens.commit

        def commit(self):
            real(self)
            raise KeyboardInterrupt
        monkeypatch.setattr(PendingSpecimens, "commit", commit)
    rc, stdout, err = _run(capsys, "specimen", "iso527-1ba", "--name", "two", "--thickness", "2.4", "-o", str(out),
                           "--db", str(db), "-q", "--threads", "1")
    monkeypatch.undo()
    with LabLog(db) as log:
        rows = log.specimens("two")
    if case == "signal after the commit":
        assert rc == 130 and stdout == ""
        assert [r["label"] for r in rows] == ["two/S1"]
        new = {p.name: p.read_bytes() for p in out.iterdir()}
        assert sorted(new) == sorted(old) and all(new[n] != old[n] for n in old)
        assert hashlib.sha256(new["two-S1.gcode"]).hexdigest() == rows[0]["gcode_sha256"]
        return
    _one_line(rc, stdout, err, code=expect[0])
    assert expect[1] in err
    assert rows == []
    assert {p.name: p.read_bytes() for p in out.iterdir()} == old        # the old ones back, no staging folder


@pytest.mark.parametrize("name, expect", [
    ("n" * 241, "--name nnnnnnnnnnnnnnnnnnnn... has 241 characters, more than the 240 a series name may have"),
    ("s\udce9", "--name s\\xe9: not UTF-8 text (a byte of another encoding, such as Latin-1); a series name "
                "must be text"),
])
def test_a_series_name_that_cannot_name_its_files_is_refused_first(fix_db, capsys, tmp_path, name, expect):
    """A name whose file names would pass 255 bytes, or that is no text (a Latin-1 byte from the
    shell): one line before any work (they failed with 'File name too long' or a UnicodeEncodeError
    traceback after slicing)."""
    before = _state(fix_db)
    rc, out, err = _run(capsys, "specimen", "iso527-1ba", "--name", name, "-o", str(tmp_path / "o"), "--db",
                        str(fix_db), "-q")
    _one_line(rc, out, err)
    assert expect in err
    assert not (tmp_path / "o").exists() and _state(fix_db) == before


def test_the_longest_series_name_makes_its_specimens_and_report(fix_db, capsys, tmp_path):
    from printer.labcli import SERIES_MAX

    name = "n" * SERIES_MAX
    rc, _, err = _run(capsys, "specimen", "iso527-1ba", "--name", name, "-o", str(tmp_path / "o"), "--db",
                      str(fix_db), "-q", "--threads", "1")
    assert rc == 0, err
    rc, _, err = _run(capsys, "lab", "report", name, "-o", str(tmp_path / "rep"), "--db", str(fix_db))
    assert rc == 0, err
    assert len((tmp_path / "rep" / f"{name}-specimens.csv").name) == 254


@pytest.mark.parametrize("argv, expect", [
    (["lab", "specimens", "--series", "s\udce9"], "--series s\\xe9: not UTF-8 text"),
    (["lab", "report", "s\udce9", "-o", "rep"], "SERIES s\\xe9: not UTF-8 text"),
    (["lab", "fit", "--specimen", "S\udce9"], "--specimen S\\xe9: not UTF-8 text"),
    (["lab", "import", "run.csv", "--specimen", "S\udce9"], "--specimen S\\xe9: not UTF-8 text"),
    (["lab", "import", "k\udce9.csv", "--specimen", "S1"], "b.csv"),
    (["specimen", "iso527-1ba", "-o", "sp\udce9"], "sp\\xe9: not UTF-8 text"),
])
def test_lab_arguments_that_are_no_text_are_one_line(fix_db, capsys, tmp_path, monkeypatch, argv, expect):
    monkeypatch.chdir(tmp_path)
    t, ext, force = sx.curve(gauge=GAUGE, area=AREA, seed=110)
    sx.bluehill(tmp_path / "run.csv", t, ext, force)
    sx.bluehill(tmp_path / "k\udce9.csv", t, ext, force)
    if expect == "b.csv":
        expect = f"FILE {tmp_path}/k\\xe9.csv: not UTF-8 text"
    before = _state(fix_db)
    rc, out, err = _run(capsys, *argv, "--db", str(fix_db))
    _one_line(rc, out, err)
    assert expect in err
    assert _state(fix_db) == before and sorted(p.name for p in tmp_path.iterdir()) == ["k\udce9.csv", "lab.sqlite",
                                                                                     "run.csv"]


def test_a_full_disk_while_writing_a_series_names_the_output_folder(capsys, tmp_path, monkeypatch):
    """Every file write fails as on a full disk (/dev/full): the one line names the file in -o, not
    in the temporary folder the series is staged in."""
    import os

    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full")

    def fdopen(fd, mode="r", *a, **k):
        os.close(fd)
        return open("/dev/full", mode, *a, **k)
    out = tmp_path / "spec"
    monkeypatch.setattr(os, "fdopen", fdopen)
    rc, stdout, err = _run(capsys, "specimen", "iso527-1ba", "--series", "mu=0.4:0.6:2", "-o", str(out),
                           "--no-log", "-q", "--threads", "1")
    monkeypatch.undo()
    _one_line(rc, stdout, err, code=1)
    assert f"error: {out}/iso527-1ba-mu-S1.stl: No space left on device while writing" in err
    assert ".foamslicer-" not in err and not out.exists()


@pytest.fixture
def read_only_db(fix_template, tmp_path):
    """A copy of the lab log 'fix' (WAL mode, no -wal or -shm file beside it) where it cannot be
    written: for root, who writes any file whatever its modes, on a read-only bind mount (skipped
    where root may not mount); for another user, a read-only file in a read-only folder."""
    import os
    import shutil
    import subprocess

    src = tmp_path / "rw"
    src.mkdir()
    db = src / "lab.sqlite"
    a, b = sqlite3.connect(fix_template), sqlite3.connect(db)
    a.backup(b)
    a.close()
    assert b.execute("PRAGMA journal_mode=WAL").fetchone() == ("wal",)
    b.close()
    assert sorted(p.name for p in src.iterdir()) == ["lab.sqlite"]
    if os.geteuid() != 0:
        db.chmod(0o444)
        src.chmod(0o555)
        yield db
        src.chmod(0o755)
        return
    mnt = tmp_path / "ro"
    mnt.mkdir()
    if not shutil.which("mount") or subprocess.run(["mount", "--bind", str(src), str(mnt)],
                                                   capture_output=True).returncode:
        pytest.skip("root, but may not mount: no read-only file system to test on")
    try:
        if subprocess.run(["mount", "-o", "remount,ro,bind", str(mnt)], capture_output=True).returncode:
            pytest.skip("root, but may not remount read-only")
        yield mnt / "lab.sqlite"
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_a_read_only_lab_log_is_read_and_refuses_writes_in_one_line(read_only_db, capsys, tmp_path):
    """A good log that cannot be written (a read-only file system, folder or file) was 'not a foamslicer
    database' for every command: the reading ones now read it, the writing ones say it is read-only."""
    from printer import db as dbmod
    from slicer.errors import UserError

    db = read_only_db
    rc, out, err = _run(capsys, "lab", "specimens", "--db", str(db))
    assert rc == 0, err
    assert [ln.split("\t")[0] for ln in out.splitlines()] == ["fix/S1", "fix/S2"]
    rc, out, err = _run(capsys, "lab", "report", "fix", "-o", str(tmp_path / "rep"), "--db", str(db))
    assert rc == 0, err
    assert (tmp_path / "rep" / "fix-specimens.csv").exists()
    rc, out, err = _run(capsys, "printer", "jobs", "--db", str(db))
    assert rc == 0 and out == f"no print jobs in {db}\n", err
    t, ext, force = sx.curve(gauge=GAUGE, area=AREA, seed=120)
    p = sx.bluehill(tmp_path / "run.csv", t, ext, force)
    for argv in (["lab", "import", str(p), "--specimen", "fix/S1"], ["lab", "fit", "--series", "fix"],
                 ["lab", "delete", "1"], ["specimen", "iso527-1ba", "--name", "ro", "-o", str(tmp_path / "o"), "-q"]):
        rc, out, err = _run(capsys, *argv, "--db", str(db))
        _one_line(rc, out, err)
        assert f"cannot write the database {db}: " in err and "read-only" in err
    assert not (tmp_path / "o").exists()
    with JobLog(db) as jobs:                     # the job log reads it; a write is SQLite's error, one line in print
        assert jobs.recent() == []
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            jobs.start(file_path="/x/a.gcode", file_sha256="ab" * 32, port="/dev/null", baud=115200, lines_total=1,
                       foam={})
    with pytest.raises(UserError, match="read-only"):
        dbmod.connect(db, write=True)
    assert sorted(p.name for p in db.parent.iterdir()) == ["lab.sqlite"]


def test_a_graded_series_shows_its_fields_and_swept_values(capsys, tmp_path, monkeypatch):
    """A foam graded by a field (mu from 0.4 to 0.8 along x) and swept in sigma: the report said
    only "swept sigma" and `lab specimens` only `sigma=0.5`; the ratio bars were labelled S1, S2."""
    from printer import labplots

    db = tmp_path / "g.sqlite"
    assert main(["specimen", "iso527-1ba", "--db", str(db), "--name", "graded", "--field",
                 "mu=linear from=0,0,0 to=75,0,0 values=0.4,0.8", "--series", "sigma=0.5:1:2",
                 "-o", str(tmp_path / "o"), "-q", "--threads", "1"]) == 0
    capsys.readouterr()
    field = "mu: linear x 0..75 mm: 0.4..0.8"
    rc, out, _ = _run(capsys, "lab", "specimens", "--db", str(db))
    assert rc == 0 and [ln.split("\t")[2::3] for ln in out.splitlines()] == [["sigma=0.5", field], ["sigma=1", field]]
    labels = []
    real = labplots.ratios_png
    monkeypatch.setattr(labplots, "ratios_png", lambda path, title, lab, *a: (labels.extend(lab), real(path, title, lab, *a)))
    rc, _, err = _run(capsys, "lab", "report", "graded", "-o", str(tmp_path / "rep"), "--db", str(db))
    assert rc == 0, err
    assert labels == ["S1\nsigma=0.5", "S2\nsigma=1"]
    md = (tmp_path / "rep" / "graded.md").read_text()
    assert f"swept sigma, graded: {field}." in md and f"| {field} |" in md
    rows = list(csv.DictReader((tmp_path / "rep" / "graded-specimens.csv").read_text().splitlines()))
    assert [r["graded"] for r in rows] == [field, field]


def test_plot_axes_span_the_data_not_the_ticks_around_it():
    """A tension series whose noise dips to -0.3 MPa had its stress axis start at -20 MPa."""
    from PIL import Image, ImageDraw

    from printer import labplots

    ax = labplots._Axes(ImageDraw.Draw(Image.new("RGB", (labplots.W, labplots.H))), 0.0, 0.05, -0.3, 131.0, "x", "y")
    assert (ax.y0, ax.y1, ax.x0, ax.x1) == (-0.3, 131.0, 0.0, 0.05)
    assert ax.yt[0] == 0 and all(-0.3 <= v <= 131.0 for v in ax.yt) and len(ax.yt) >= 3
    assert ax.xt[0] == 0 and ax.xt[-1] == pytest.approx(0.05)


def test_an_id_sqlite_cannot_hold_is_refused_in_one_line(fix_db, capsys):
    """lab delete/fit/import take ids through one argparse type (printer.db.row_id): one above 2^63-1
    (SQLite's largest INTEGER) is one line, exit 2, nothing changed, not an OverflowError traceback."""
    before = _state(fix_db)
    big = str(2**63)
    for argv in (["lab", "delete", big], ["lab", "fit", "--test", big],
                 ["lab", "import", "--job", big, str(fix_db.parent / "run.csv")]):
        rc, out, err = _run(capsys, *argv, "--db", str(fix_db))
        assert rc == 2 and out == "" and err.count("\n") == 1 and "an id is a whole number from 1 to" in err, argv
    assert _state(fix_db) == before


def test_lab_db_paths_that_are_no_database_are_refused_in_one_line(fix_db, tmp_path, capsys):
    """An empty --db (which some commands took for the default database), /dev/null (SQLite's 'cannot
    rollback') and a name over NAME_MAX (an OSError traceback) each give one line, exit 2."""
    long = str(tmp_path / ("x" * 300))
    cases = [(["lab", "specimens", "--db", ""], "'' is empty"),
             (["lab", "export", "-o", str(tmp_path / "e.csv"), "--db", ""], "'' is empty"),
             (["lab", "export", "-o", str(tmp_path / "e.csv"), "--db", "/dev/null"],
              "/dev/null is not a foamslicer database"),
             (["lab", "specimens", "--db", long], "(NAME_MAX)"),
             (["lab", "delete", "1", "--db", long], "(NAME_MAX)"),
             (["lab", "import", long, "--specimen", "fix/S1", "--db", str(fix_db)], "(NAME_MAX)")]
    for argv, message in cases:
        rc, out, err = _run(capsys, *argv)
        assert rc == 2 and out == "" and err.count("\n") == 1 and message in err, (argv, err)
    assert not (tmp_path / "e.csv").exists()
