"""foamslicer's SQLite database: where it lives, and its schema migrations.

One file holds every table foamslicer keeps: the print job log (migration
1) and the tensile-test lab log (migration 2, :mod:`printer.lab`).  The schema is the list :data:`MIGRATIONS`:
migration ``i`` (1-based) brings ``PRAGMA user_version`` from ``i - 1`` to
``i``.  To change the schema, append a migration; never edit one that has
shipped.  :func:`connect` applies the missing ones, each in its own
transaction, reading the version again inside it (several programs may open a
new database at once).
"""

from __future__ import annotations

import os
import re
import sqlite3
import time
from pathlib import Path

from slicer.errors import UserError

__all__ = ["LOCK_WAIT_S", "MIGRATIONS", "connect", "default_db_path", "is_locked"]

#: how long a write waits for another program's write lock (SQLite's busy timeout)
LOCK_WAIT_S = 10.0

MIGRATIONS: list[str] = [
    # 1: the print job log
    """
    CREATE TABLE print_jobs (
        id              INTEGER PRIMARY KEY,
        file_path       TEXT NOT NULL,
        file_sha256     TEXT NOT NULL,
        started_at      REAL NOT NULL,          -- unix time
        ended_at        REAL,
        outcome         TEXT NOT NULL DEFAULT 'running',
                        -- running, done, cancelled, failed, lost, reset, halted, emergency
        message         TEXT,
        port            TEXT NOT NULL,
        baud            INTEGER NOT NULL,
        printer         TEXT,                   -- MACHINE_TYPE from M115
        firmware        TEXT,                   -- FIRMWARE_NAME from M115
        capabilities    TEXT,                   -- JSON object
        foam            TEXT,                   -- JSON: the '; foamslicer:' header
        lines_total     INTEGER NOT NULL,       -- commands in the file
        lines_confirmed INTEGER NOT NULL DEFAULT 0,
        last_line       INTEGER NOT NULL DEFAULT 0,  -- file line of the last confirmed command
        start_line      INTEGER NOT NULL DEFAULT 0,  -- streaming began after this file line
        first_n         INTEGER,                -- line number of the first command streamed
        resends         INTEGER NOT NULL DEFAULT 0,
        errors          INTEGER NOT NULL DEFAULT 0,
        timeouts        INTEGER NOT NULL DEFAULT 0,
        resume_of       INTEGER REFERENCES print_jobs(id),
        transcript      TEXT                    -- path of the serial transcript
    );
    CREATE INDEX print_jobs_started ON print_jobs(started_at);
    """,
    # 2: the tensile-test lab log (printer/lab.py, docs/lab.md)
    """
    CREATE TABLE lab_specimens (
        id              INTEGER PRIMARY KEY,
        label           TEXT NOT NULL UNIQUE,   -- SERIES/S3
        short_label     TEXT NOT NULL,          -- S3, engraved on a grip
        series          TEXT NOT NULL,
        kind            TEXT NOT NULL,          -- iso527-1a, iso527-1ba, astm-d638-iv, seed000-sheet, ...
        test_mode       TEXT NOT NULL,          -- tension or compression
        gauge_length_mm REAL NOT NULL,
        width_mm        REAL NOT NULL,          -- of the gauge section
        thickness_mm    REAL NOT NULL,
        area_mm2        REAL NOT NULL,
        foam            TEXT,                   -- JSON: the foam's parameters
        series_param    TEXT,
        series_value    REAL,
        gcode_path      TEXT,
        gcode_sha256    TEXT,
        stl_path        TEXT,
        created_at      REAL NOT NULL
    );
    CREATE INDEX lab_specimens_series ON lab_specimens(series);
    CREATE INDEX lab_specimens_sha ON lab_specimens(gcode_sha256);
    CREATE TABLE lab_prints (
        id              INTEGER PRIMARY KEY,
        specimen_id     INTEGER NOT NULL REFERENCES lab_specimens(id),
        job_id          INTEGER NOT NULL REFERENCES print_jobs(id),
        linked_at       REAL NOT NULL,
        UNIQUE (specimen_id, job_id)
    );
    CREATE TABLE lab_tests (
        id              INTEGER PRIMARY KEY,
        specimen_id     INTEGER NOT NULL REFERENCES lab_specimens(id),
        source_path     TEXT NOT NULL,
        source_sha256   TEXT NOT NULL,
        format          TEXT NOT NULL,          -- bluehill, mts, generic
        imported_at     REAL NOT NULL,
        columns         TEXT NOT NULL,          -- JSON: role -> header as read
        meta            TEXT NOT NULL,          -- JSON: metadata lines of the export
        n_points        INTEGER NOT NULL,
        data            TEXT NOT NULL           -- JSON: arrays in s, mm, N (mm/mm, MPa)
    );
    CREATE INDEX lab_tests_specimen ON lab_tests(specimen_id);
    CREATE TABLE lab_fits (
        id              INTEGER PRIMARY KEY,
        test_id         INTEGER NOT NULL REFERENCES lab_tests(id),
        method          TEXT NOT NULL,          -- auto, strain, displacement
        modulus_mpa     REAL NOT NULL,
        intercept_mpa   REAL NOT NULL,
        strain_lo       REAL NOT NULL,
        strain_hi       REAL NOT NULL,
        ext_lo          REAL,
        ext_hi          REAL,
        n_points        INTEGER NOT NULL,
        r2              REAL NOT NULL,
        rms_mpa         REAL NOT NULL,
        tolerance_mpa   REAL,
        fitted_at       REAL NOT NULL
    );
    CREATE INDEX lab_fits_test ON lab_fits(test_id);
    CREATE TABLE lab_predictions (
        id              INTEGER PRIMARY KEY,
        specimen_id     INTEGER NOT NULL REFERENCES lab_specimens(id),
        model           TEXT,                   -- the foam's material model; NULL: none yet
        modulus_mpa     REAL,                   -- NULL until a model predicts it
        note            TEXT,
        created_at      REAL NOT NULL
    );
    """,
]


def default_db_path() -> Path:
    """``$FOAMSLICER_DB``, else ``$XDG_DATA_HOME/foamslicer/foamslicer.sqlite``."""
    env = os.environ.get("FOAMSLICER_DB")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "foamslicer" / "foamslicer.sqlite"


def connect(path: str | os.PathLike | None = None) -> sqlite3.Connection:
    """Open (creating if needed) the database and bring its schema up to date."""
    p = Path(path) if path is not None else default_db_path()
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(str(p), timeout=LOCK_WAIT_S, isolation_level=None)
    except (OSError, sqlite3.Error) as e:
        raise UserError(f"cannot open the database {p}: {e}; pass a writable --db PATH") from None
    conn.row_factory = sqlite3.Row
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            # a new file's switch to WAL takes a lock that the busy timeout does not wait for:
            # several programs opening it at once may be told "database is locked"; try again
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.execute("PRAGMA foreign_keys=ON")
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            break
        except sqlite3.OperationalError as e:
            if _locked(e) and time.monotonic() < deadline:
                time.sleep(0.02)
                continue
            conn.close()
            if _locked(e):
                raise UserError(f"cannot open the database {p} ({e}): another program holds it; "
                                "try again, or pass another --db PATH") from None
            raise UserError(f"{p} is not a foamslicer database ({e}); pass another --db PATH") from None
        except sqlite3.DatabaseError as e:
            conn.close()
            raise UserError(f"{p} is not a foamslicer database ({e}); pass another --db PATH") from None
    if version > len(MIGRATIONS):
        conn.close()
        raise UserError(f"{p} has schema version {version}, newer than this foamslicer "
                        f"({len(MIGRATIONS)}); upgrade foamslicer or pass another --db PATH")
    try:
        while version < len(MIGRATIONS):
            version = _migrate_one(conn, p)
    except sqlite3.OperationalError as e:
        conn.close()
        raise UserError(f"cannot update the database {p} ({e}): another program holds it; "
                        "try again, or pass another --db PATH") from None
    except BaseException:
        conn.close()
        raise
    return conn


def is_locked(e: BaseException) -> bool:
    """Whether ``e`` is SQLite saying another connection holds the lock (``database is locked``,
    ``database is busy``): a write to try again later."""
    return isinstance(e, sqlite3.OperationalError) and any(
        w in str(e).lower() for w in ("locked", "busy"))


_locked = is_locked


def _migrate_one(conn: sqlite3.Connection, p: Path) -> int:
    """Apply the next missing migration, if any, in a transaction of its own; the version after.

    The version is read again under the write lock (``BEGIN IMMEDIATE``): several programs opening a
    new database at once each read version 0 before any of them could write, and all but the first
    then found its tables there (``table print_jobs already exists``).  Under the lock only one of
    them applies a migration; the others see it done.  Each ``CREATE`` is also made ``IF NOT EXISTS``
    as it runs, so a migration applied twice would do nothing more."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version > len(MIGRATIONS):
            raise UserError(f"{p} has schema version {version}, newer than this foamslicer "
                            f"({len(MIGRATIONS)}); upgrade foamslicer or pass another --db PATH")
        if version < len(MIGRATIONS):
            for stmt in _statements(MIGRATIONS[version]):
                conn.execute(_if_not_exists(stmt))
            version += 1
            conn.execute(f"PRAGMA user_version = {version}")
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    return version


_CREATE = re.compile(r"^(\s*CREATE\s+(?:UNIQUE\s+)?(?:TABLE|INDEX|VIEW|TRIGGER))\s+(?!IF\s+NOT\s+EXISTS\b)",
                     re.IGNORECASE)


def _if_not_exists(stmt: str) -> str:
    """``CREATE TABLE x ...`` as ``CREATE TABLE IF NOT EXISTS x ...`` (indexes, views, triggers too)."""
    return _CREATE.sub(r"\1 IF NOT EXISTS ", stmt, count=1)


def _statements(script: str) -> list[str]:
    """Split a migration into statements (sqlite3.complete_statement aware)."""
    out, buf = [], ""
    for line in script.splitlines(keepends=True):
        buf += line
        if sqlite3.complete_statement(buf):
            if buf.strip():
                out.append(buf.strip())
            buf = ""
    if buf.strip():
        out.append(buf.strip())
    return out
