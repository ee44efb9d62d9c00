"""The lab workflow end to end through the CLI: specimens, imports in every format, fits, reports, and
bad input that leaves the database byte-for-byte unchanged."""

import csv
import hashlib
import json
import sqlite3
from pathlib import Path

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


BAD = {
    "missing column": ('"Time","Extension"\n"(s)","(mm)"\n0,0\n1,1\n2,2\n3,3\n4,4\n',
                       ":1: no load or force column"),
    "wrong units": ('"Time","Extension","Load"\n"(s)","(N)","(N)"\n0,0,0\n1,1,1\n2,2,2\n3,3,3\n4,4,4\n',
                    ":2: unit 'N' of the extension column"),
    "non-numeric": ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n0,0,0\n1,0.1,1\n2,0.2,2\n3,0.3,oops\n4,.4,4\n',
                    ":6: 'oops' in the force column is not a number"),
    "extra field": ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n0,0,0\n1,0.1,1\n2,0.2,2,99\n3,0.3,3\n4,.4,4\n',
                    ":5: 4 fields, the header has 3"),
    "never stretches": ('"Time","Extension","Load"\n"(s)","(mm)","(N)"\n' + "".join(f"{i},0.5,10\n" for i in range(50)),
                        ": the extension is 0.5 mm in every row"),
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
])
def test_bad_specimen_options_refused_before_writing(series, capsys, tmp_path, argv, expect):
    _, db = series
    before = _state(db)
    rc, out, err = _run(capsys, "specimen", "iso527-1ba", *argv, "-o", str(tmp_path / "o"), "--db", str(db), "-q")
    assert rc == 2 and out == "" and err.count("\n") == 1 and expect in err
    assert not (tmp_path / "o").exists() and _state(db) == before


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
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 2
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
