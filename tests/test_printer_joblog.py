"""The SQLite job log: location, migrations, rows, transcripts."""

from __future__ import annotations

import sqlite3

import pytest

from printer import db
from printer.joblog import JobLog, Transcript
from slicer.errors import UserError


def test_default_path_follows_env(monkeypatch, tmp_path):
    monkeypatch.setenv("FOAMSLICER_DB", str(tmp_path / "x.sqlite"))
    assert db.default_db_path() == tmp_path / "x.sqlite"
    monkeypatch.delenv("FOAMSLICER_DB")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    assert db.default_db_path() == tmp_path / "data" / "foamslicer" / "foamslicer.sqlite"
    monkeypatch.delenv("XDG_DATA_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert db.default_db_path() == tmp_path / "home" / ".local" / "share" / "foamslicer" / \
        "foamslicer.sqlite"


def test_migrations_set_user_version_once(tmp_path):
    path = tmp_path / "d" / "f.sqlite"
    c = db.connect(path)
    assert c.execute("PRAGMA user_version").fetchone()[0] == len(db.MIGRATIONS)
    c.close()
    c = db.connect(path)          # again: nothing to do, nothing broken
    assert c.execute("PRAGMA user_version").fetchone()[0] == len(db.MIGRATIONS)
    c.close()


def test_an_appended_migration_runs_on_an_old_database(tmp_path, monkeypatch):
    path = tmp_path / "f.sqlite"
    db.connect(path).close()
    monkeypatch.setattr(db, "MIGRATIONS", db.MIGRATIONS + [
        "CREATE TABLE tensile_tests (id INTEGER PRIMARY KEY, job INTEGER REFERENCES print_jobs(id));"])
    c = db.connect(path)
    assert c.execute("PRAGMA user_version").fetchone()[0] == len(db.MIGRATIONS)
    c.execute("SELECT * FROM tensile_tests").fetchall()
    c.close()


def test_newer_or_foreign_database_is_a_user_error(tmp_path):
    path = tmp_path / "new.sqlite"
    c = sqlite3.connect(path)
    c.execute("PRAGMA user_version = 999")
    c.close()
    with pytest.raises(UserError, match="newer than this foamslicer"):
        db.connect(path)
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"this is not sqlite at all, not even close" * 100)
    with pytest.raises(UserError, match="not a foamslicer database"):
        db.connect(junk)


def test_job_rows_and_transcript(tmp_path):
    log = JobLog(tmp_path / "f.sqlite")
    jid = log.start(file_path="/x/a.gcode", file_sha256="ab" * 32, port="/dev/ttyACM0",
                    baud=115200, lines_total=10, foam={"foam": "cone"})
    assert log.get(jid)["outcome"] == "running"
    log.connected(jid, printer="P", firmware="Marlin", capabilities={"ADVANCED_OK": True})
    log.progress(jid, lines_confirmed=4, last_line=7, resends=2, errors=3, timeouts=1)
    log.finish(jid, "lost", "cable", lines_confirmed=5, last_line=8)
    row = log.get(jid)
    assert (row["outcome"], row["message"], row["lines_confirmed"], row["last_line"],
            row["resends"], row["printer"]) == ("lost", "cable", 5, 8, 2, "P")
    assert row["transcript"] == str(tmp_path / "f.sqlite-jobs" / f"{jid}.log")
    other = JobLog(tmp_path / "g.sqlite")        # another database in the folder: its own job 1
    assert other.transcript_path(jid) != log.transcript_path(jid)
    other.close()
    with pytest.raises(UserError, match="no print job 42"):
        log.get(42)
    assert [r["id"] for r in log.recent()] == [jid]
    log.close()
    t = Transcript(tmp_path / "jobs" / "1.log")
    t.sent(b"N1 G1 X1*12\nN2 G1 X2*13\n")
    t.received("ok")
    t.note("confirmed 5")
    t.note("confirmed 9")
    t.close()
    text = (tmp_path / "jobs" / "1.log").read_text().splitlines()
    assert [ln.split(" ", 1)[1] for ln in text] == [
        "> N1 G1 X1*12", "> N2 G1 X2*13", "< ok", "# confirmed 5", "# confirmed 9"]
    assert Transcript.last_confirmed(tmp_path / "jobs" / "1.log") == 9


def test_programs_opening_a_new_database_at_once_each_get_it(tmp_path):
    """Several ``foamslicer print`` started at once on a new job log: each read the schema version
    (0) before any could write; all but the first then found ``table print_jobs already exists``.
    Here they all wait on one write lock, as they would on the first one's migration."""
    import threading
    path = tmp_path / "new.sqlite"
    hold = sqlite3.connect(path, isolation_level=None)
    hold.execute("PRAGMA journal_mode=WAL")
    hold.execute("BEGIN IMMEDIATE")
    results = []

    def open_it():
        try:
            c = db.connect(path)
            c.execute("SELECT count(*) FROM print_jobs").fetchone()
            c.close()
            results.append("ok")
        except Exception as e:           # noqa: BLE001 - the test reports what went wrong
            results.append(repr(e))
    threads = [threading.Thread(target=open_it) for _ in range(4)]
    for t in threads:
        t.start()
    import time
    time.sleep(0.5)                      # each has read the version and waits for the lock
    hold.execute("ROLLBACK")
    hold.close()
    for t in threads:
        t.join(20)
    assert results == ["ok"] * 4
    c = db.connect(path)
    assert c.execute("PRAGMA user_version").fetchone()[0] == len(db.MIGRATIONS)
    c.close()


def test_a_migration_applied_twice_creates_nothing_twice(tmp_path):
    path = tmp_path / "f.sqlite"
    c = db.connect(path)
    c.execute("PRAGMA user_version = 0")          # as if the migrations had not run
    c.close()
    c = db.connect(path)
    assert c.execute("PRAGMA user_version").fetchone()[0] == len(db.MIGRATIONS)
    c.close()


def test_the_lab_migrations_applied_again_keep_every_row(tmp_path):
    """Migration 3 (a function: lab_tests and lab_fits remade with AUTOINCREMENT) and 4 (ALTER TABLE
    ... ADD COLUMN job_id) applied to a database that has them already change nothing: the remade
    tables are left alone (else a test's job_id would be lost) and the column that is there is not
    added again (SQLite would refuse it: duplicate column name)."""
    path = tmp_path / "f.sqlite"
    c = db.connect(path)
    with JobLog(path) as jobs:
        jid = jobs.start(file_path="/x/a.gcode", file_sha256="ab" * 32, port="/dev/null", baud=115200,
                         lines_total=1, foam={})
    c.execute("INSERT INTO lab_specimens (label, short_label, series, kind, test_mode, gauge_length_mm, width_mm,"
              " thickness_mm, area_mm2, created_at) VALUES ('s/S1', 'S1', 's', 'k', 'tension', 25, 5, 2, 10, 0)")
    c.execute("INSERT INTO lab_tests (id, specimen_id, source_path, source_sha256, format, imported_at, columns,"
              " meta, n_points, data, job_id) VALUES (7, 1, '/r.csv', 'cd', 'mts', 0, '{}', '{}', 0, '{}', ?)", (jid,))
    rows = c.execute("SELECT * FROM lab_tests").fetchall()
    c.execute("PRAGMA user_version = 2")
    c.close()
    c = db.connect(path)
    assert c.execute("PRAGMA user_version").fetchone()[0] == len(db.MIGRATIONS)
    assert c.execute("SELECT * FROM lab_tests").fetchall() == rows and rows[0]["job_id"] == jid
    assert c.execute("SELECT seq FROM sqlite_sequence WHERE name='lab_tests'").fetchone()[0] == 7
    assert c.execute("PRAGMA foreign_keys").fetchone()[0] == 1         # on again after the migrations
    c.close()


def test_jobs_after_counts_the_jobs_on_a_port_of_that_printer(tmp_path):
    log = JobLog(tmp_path / "f.sqlite")

    def job(port, printer=None):
        jid = log.start(file_path="/x/a.gcode", file_sha256="ab" * 32, port=port, baud=115200,
                        lines_total=10, foam={})
        if printer:
            log.connected(jid, printer=printer, firmware="Marlin", capabilities={})
        return jid
    a = job("/dev/ttyACM0", "Ender")
    job("/dev/ttyACM1", "Ender")                  # the other printer, the same model
    job("/dev/ttyACM0", "Prusa")                  # another machine on A's old port
    assert log.jobs_after(a) == 2
    assert log.jobs_after(a, ports={"/dev/ttyACM0", "/dev/ttyACM2"}) == 1
    assert log.jobs_after(a, ports={"/dev/ttyACM0", "/dev/ttyACM2"}, printer="Ender") == 0
    job("/dev/ttyACM2")                           # never connected: it may have renumbered A
    assert log.jobs_after(a, ports={"/dev/ttyACM0", "/dev/ttyACM2"}, printer="Ender") == 1
    log.close()


def test_transcript_notes_by_prefix(tmp_path):
    t = Transcript(tmp_path / "t.log")
    t.note("end sequence confirmed: M104 S0")
    t.sent(b"N5 M117 # end sequence confirmed: fake*1\n")
    t.note("confirmed 4")
    t.note("end sequence confirmed: G1 Z5 F600")
    t.close()
    assert Transcript.notes(tmp_path / "t.log", "end sequence confirmed: ") == ["M104 S0", "G1 Z5 F600"]


def test_a_write_to_a_held_database_waits_in_short_steps_then_says_so(tmp_path, monkeypatch):
    """``begin_write`` waits for another program's write lock (it gets it once that is let go), then
    says in one line that another program holds it; a Ctrl-C meanwhile ends the wait at once, not
    when SQLite's busy timeout (waited out in C) ends. The connection's own timeout is kept."""
    import os
    import signal
    import threading
    import time

    path = tmp_path / "f.sqlite"
    db.connect(path).close()
    hold = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    hold.execute("BEGIN IMMEDIATE")
    conn = db.connect(path)
    try:
        monkeypatch.setattr(db, "LOCK_WAIT_S", 0.4)
        t0 = time.monotonic()
        with pytest.raises(UserError, match=f"cannot write the database {path} .*another program holds it"):
            db.begin_write(conn, path)
        assert 0.4 <= time.monotonic() - t0 < 2
        assert conn.execute("PRAGMA busy_timeout").fetchone()[0] == 400
        monkeypatch.setattr(db, "LOCK_WAIT_S", 5.0)
        threading.Timer(0.3, hold.execute, ("ROLLBACK",)).start()      # let go while it waits
        db.begin_write(conn, path)
        conn.execute("ROLLBACK")
        hold.execute("BEGIN IMMEDIATE")
        if threading.current_thread() is threading.main_thread() and \
                signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT)).start()
            t0 = time.monotonic()
            with pytest.raises(KeyboardInterrupt):
                db.begin_write(conn, path)
            assert time.monotonic() - t0 < 1.5
    finally:
        conn.close()
        hold.close()


def test_a_resume_closes_the_rows_of_its_chain_that_still_say_running(tmp_path):
    """A host killed with ``kill -9`` writes no outcome; once a resume takes over, the rows it goes
    on from (a chain of crashed resumes, those of a log from before included) end ``lost``, naming
    the job that resumed each, at their transcript's last write; a row with an outcome keeps it."""
    log = JobLog(tmp_path / "f.sqlite")
    kw = dict(file_path="/x/a.gcode", file_sha256="ab" * 32, port="/dev/ttyACM0", baud=115200,
              lines_total=100, foam={})
    one = log.start(**kw)
    log.progress(one, lines_confirmed=9, last_line=10, resends=0, errors=0, timeouts=0)
    log.transcript_path(one).parent.mkdir(parents=True, exist_ok=True)
    log.transcript_path(one).write_text("0.1 # confirmed 12\n")
    two = log.start(**kw, start_line=12, resume_of=one)
    row1 = log.get(one)
    assert row1["outcome"] == "lost" and row1["ended_at"] is not None
    assert f"resumed by job {two}, after file line 12" in row1["message"]
    assert row1["last_line"] == 12
    assert row1["started_at"] <= row1["ended_at"] <= log.get(two)["started_at"]
    assert log.get(two)["outcome"] == "running"
    # a log written before resumes closed rows: two rows of the chain left running
    log.conn.execute("UPDATE print_jobs SET outcome='running', message=NULL, ended_at=NULL")
    three = log.start(**kw, start_line=40, resume_of=two)
    assert [log.get(j)["outcome"] for j in (one, two, three)] == ["lost", "lost", "running"]
    assert f"resumed by job {two}, after file line 12" in log.get(one)["message"]
    assert f"resumed by job {three}, after file line 40" in log.get(two)["message"]
    log.finish(three, "reset", "the printer restarted")
    four = log.start(**kw, start_line=50, resume_of=three)
    assert log.get(three)["outcome"] == "reset"          # it has its outcome: kept
    assert log.get(three)["message"] == "the printer restarted"
    assert [(r["id"], r["outcome"]) for r in log.recent()] == [
        (four, "running"), (three, "reset"), (two, "lost"), (one, "lost")]
    log.close()
