"""foamslicer's SQLite database: where it lives, and its schema migrations.

One file holds every table foamslicer keeps: the print job log (migration
1) and the tensile-test lab log (migration 2, :mod:`printer.lab`; migration 3 makes its test and
fit ids never given out again, migration 4 gives a test the print job it was imported with).  A
migration is SQL, or a function of the connection where SQL alone cannot do it (3).  The schema is the list :data:`MIGRATIONS`:
migration ``i`` (1-based) brings ``PRAGMA user_version`` from ``i - 1`` to
``i``.  To change the schema, append a migration; never edit one that has
shipped.  :func:`connect` applies the missing ones, each in its own
transaction, reading the version again inside it (several programs may open a
new database at once).
"""

from __future__ import annotations

import argparse
import os
import re
import sqlite3
import time
import urllib.parse
from collections.abc import Callable
from pathlib import Path

from slicer.errors import OutputFailed, UserError

__all__ = ["LOCK_WAIT_S", "MIGRATIONS", "Connection", "begin_write", "connect", "db_option", "default_db_path",
           "is_locked", "read_only_error", "row_id", "write_error"]

#: the largest id SQLite can hold (a signed 64-bit INTEGER): a larger one is an OverflowError of the driver
ID_MAX = 2**63 - 1


def row_id(text: str) -> int:
    """An argparse type for an id of the database (a print job, a lab test): a whole number from 1 to
    :data:`ID_MAX`, since SQLite cannot hold a larger one (the query would raise OverflowError, not
    find nothing), and no row has an id below 1. Shared by every option and argument that takes one."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= v <= ID_MAX:
        raise argparse.ArgumentTypeError(f"{text!r}: an id is a whole number from 1 to {ID_MAX}")
    return v


def db_option(text: str) -> str:
    """An argparse type for ``--db PATH``: an empty (or blank) path is refused, since some commands
    would read it as "the default database" (``args.db or ...``) and others as the folder ``.``;
    the one way to get the default is to leave ``--db`` out."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"{text!r} is empty: name the database file, or leave --db out "
                                         "for the default")
    return text


#: how long a write waits for another program's write lock (SQLite's busy timeout)
LOCK_WAIT_S = 10.0

MIGRATIONS: list[str | Callable[[sqlite3.Connection], None]] = [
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
    # 3: a test or fit id is never given out again (_ids_never_reused)
    lambda conn: _ids_never_reused(conn),
    # 4: the print job a test was imported with (lab import --job); NULL for --specimen, --sha
    """
    ALTER TABLE lab_tests ADD COLUMN job_id INTEGER REFERENCES print_jobs(id);
    CREATE INDEX lab_tests_job ON lab_tests(job_id);
    """,
]

def _ids_never_reused(conn: sqlite3.Connection) -> None:
    """Migration 3: ``lab_tests`` and ``lab_fits`` with ``id INTEGER PRIMARY KEY AUTOINCREMENT``.

    Without AUTOINCREMENT SQLite gives a new row max(id) + 1, so once ``lab delete`` removed the
    newest test the next import got its id again: an id in a notebook, a report's ``tests.csv`` or a
    correction script then named another test, and running ``lab delete 7`` a second time deleted a
    good one.  SQLite cannot add AUTOINCREMENT to a table, so each is made anew (its rows copied
    with their ids, its indexes made again) and ``sqlite_sequence`` starts at the highest id so
    far.  (A test deleted before this migration ran leaves no trace, so an id freed then at the top
    may still be given once more.)  A table that has AUTOINCREMENT already is left alone, so the
    migration applied twice does nothing more.  :func:`_migrate_one` runs it with foreign keys off
    (dropping ``lab_tests`` would otherwise fail on the fits that refer to it) and checks them after."""
    for table in ("lab_tests", "lab_fits"):
        row = conn.execute("SELECT sql FROM sqlite_master WHERE type='table' AND name=?", (table,)).fetchone()
        if row is None or "AUTOINCREMENT" in row[0].upper():
            continue
        # The table as migration 2 made it (its SQL as SQLite keeps it), its id AUTOINCREMENT.
        create = re.sub(r"\bid\s+INTEGER\s+PRIMARY\s+KEY\b", "id INTEGER PRIMARY KEY AUTOINCREMENT", row[0],
                        count=1, flags=re.IGNORECASE)
        create = re.sub(r"^\s*CREATE\s+TABLE\s+(?:IF\s+NOT\s+EXISTS\s+)?\"?\w+\"?", f"CREATE TABLE {table}__new",
                        create, count=1, flags=re.IGNORECASE)
        indexes = [r[0] for r in conn.execute("SELECT sql FROM sqlite_master WHERE type='index' AND tbl_name=? "
                                              "AND sql IS NOT NULL", (table,))]
        conn.execute(create)
        cols = ", ".join(r[1] for r in conn.execute(f"PRAGMA table_info({table})"))
        conn.execute(f"INSERT INTO {table}__new ({cols}) SELECT {cols} FROM {table}")
        conn.execute(f"DROP TABLE {table}")
        conn.execute(f"ALTER TABLE {table}__new RENAME TO {table}")
        for stmt in indexes:
            conn.execute(stmt)
        conn.execute("DELETE FROM sqlite_sequence WHERE name=?", (table,))
        conn.execute(f"INSERT INTO sqlite_sequence (name, seq) SELECT ?, max(id) FROM {table} HAVING count(*) > 0",
                     (table,))


def default_db_path() -> Path:
    """``$FOAMSLICER_DB``, else ``$XDG_DATA_HOME/foamslicer/foamslicer.sqlite``."""
    env = os.environ.get("FOAMSLICER_DB")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "foamslicer" / "foamslicer.sqlite"


class Connection(sqlite3.Connection):
    """A connection of :func:`connect`. ``read_only`` says why the database cannot be written (a
    read-only file, folder or file system), None where it can."""

    read_only: str | None = None


def connect(path: str | os.PathLike | None = None, *, write: bool = False) -> Connection:
    """Open (creating if needed) the database and bring its schema up to date.

    A database that cannot be written (a read-only file, folder or file system, where SQLite cannot
    make its ``-wal`` and ``-shm`` files either) is opened read-only, so that the commands that only
    read work on it: the connection's ``read_only`` says why, and SQLite refuses a write (``attempt to
    write a readonly database``). With ``write``, for a command that is to write, it is a one-line
    UserError instead, before any work."""
    p = Path(path) if path is not None else default_db_path()
    if p.exists() and not p.is_file() and not p.is_dir():
        # /dev/null, a pipe: SQLite opens it, and fails only in the first migration, with a message of
        # its own ("cannot rollback - no transaction is active") that says nothing of the mistake
        raise UserError(f"{p} is not a foamslicer database (a device or pipe, not a file); pass another --db PATH")
    if p.is_file() and not os.access(p, os.W_OK):   # (root may write any file, but none on a read-only file system)
        return _connect_read_only(p, write)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(str(p), timeout=LOCK_WAIT_S, isolation_level=None, factory=Connection)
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
            # a WAL database in a read-only folder or file system: SQLite cannot make its -shm file
            # ("unable to open database file", "attempt to write a readonly database")
            why = _why_read_only(p) if p.is_file() and _cannot_write(e) else None
            if why is not None:
                return _connect_read_only(p, write, why)
            if _errorname(e).startswith("SQLITE_CANTOPEN"):
                raise UserError(f"cannot open the database {p} ({e}); check the permissions of it and of "
                                "its -wal and -shm files, or pass another --db PATH") from None
            if _disk_failed(e):                     # (a full disk: SQLite cannot make its -shm file)
                raise OutputFailed(f"cannot open the database {p} ({e}); free some space, or pass another "
                                   "--db PATH") from None
            raise UserError(f"{p} is not a foamslicer database ({e}); pass another --db PATH") from None
        except sqlite3.DatabaseError as e:
            conn.close()
            raise UserError(f"{p} is not a foamslicer database ({e}); pass another --db PATH") from None
    if version > len(MIGRATIONS):
        conn.close()
        raise _newer(p, version)
    try:
        while version < len(MIGRATIONS):
            version = _migrate_one(conn, p)
    except sqlite3.OperationalError as e:
        conn.close()
        raise write_error(e, p) or UserError(f"cannot update the database {p} ({e}); "
                                             "pass another --db PATH") from None
    except BaseException:
        conn.close()
        raise
    return conn


def _newer(p: Path, version: int) -> UserError:
    return UserError(f"{p} has schema version {version}, newer than this foamslicer "
                     f"({len(MIGRATIONS)}); upgrade foamslicer or pass another --db PATH")


def read_only_error(p: str | os.PathLike, why: str) -> UserError:
    """The one line for a write to a database that cannot be written (``why``: :func:`_why_read_only`)."""
    return UserError(f"cannot write the database {p}: {why}; make it writable, or pass another --db PATH")


def _errorname(e: BaseException) -> str:
    return getattr(e, "sqlite_errorname", None) or ""


def _disk_failed(e: BaseException) -> bool:
    """Whether SQLite failed for want of room on the disk, or the disk failed (``disk I/O error``)."""
    name = _errorname(e)
    return name == "SQLITE_FULL" or name.startswith("SQLITE_IOERR")


def _cannot_write(e: BaseException) -> bool:
    """Whether SQLite failed for want of writing the database or the files beside it."""
    name = _errorname(e)
    return name.startswith("SQLITE_READONLY") or name.startswith("SQLITE_CANTOPEN")


def _why_read_only(p: Path) -> str | None:
    """Why the database file ``p`` cannot be written, or None where it seems it can."""
    try:
        if os.statvfs(p).f_flag & os.ST_RDONLY:
            return "it is on a read-only file system"
    except (OSError, AttributeError):
        pass
    if not os.access(p, os.W_OK):
        return "the file is read-only"
    if not os.access(p.parent, os.W_OK | os.X_OK):
        return "its folder is read-only (SQLite keeps its -wal and -shm files beside it)"
    return None


def _connect_read_only(p: Path, write: bool, why: str | None = None) -> Connection:
    """Open a database that cannot be written, read-only (``mode=ro``); where SQLite cannot make its
    ``-shm`` file either (a read-only folder or file system), as an immutable file, which needs none:
    nothing can write it there. Not where its ``-wal`` file holds changes, which only a ``-shm`` file
    lets SQLite read. A database whose schema is not up to date cannot be brought up to date."""
    why = why or _why_read_only(p) or "it cannot be written"
    if write:
        raise read_only_error(p, why)
    uri = "file:" + urllib.parse.quote(os.fsencode(p.absolute()))
    wal = p.with_name(p.name + "-wal")
    failed = None
    for query in ("?mode=ro", "?mode=ro&immutable=1"):
        if query.endswith("immutable=1") and wal.exists() and wal.stat().st_size > 0:
            raise UserError(f"cannot read the database {p}: {why}, and its -wal file holds changes that SQLite "
                            "reads only with a -shm file beside it, which it cannot make there; copy the "
                            "database and its -wal file somewhere writable, or pass another --db PATH")
        conn = None
        try:
            conn = sqlite3.connect(uri + query, uri=True, timeout=LOCK_WAIT_S, isolation_level=None,
                                   factory=Connection)
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            break
        except sqlite3.OperationalError as e:
            if conn is not None:
                conn.close()
            if _locked(e):
                raise UserError(f"cannot open the database {p} ({e}): another program holds it; "
                                "try again, or pass another --db PATH") from None
            if not _cannot_write(e):
                raise UserError(f"{p} is not a foamslicer database ({e}); pass another --db PATH") from None
            failed = e
        except sqlite3.DatabaseError as e:
            if conn is not None:
                conn.close()
            raise UserError(f"{p} is not a foamslicer database ({e}); pass another --db PATH") from None
    else:
        raise UserError(f"cannot open the database {p} ({failed}): {why}; pass another --db PATH")
    if version != len(MIGRATIONS):
        conn.close()
        if version > len(MIGRATIONS):
            raise _newer(p, version)
        raise UserError(f"{p} has schema version {version}, older than this foamslicer ({len(MIGRATIONS)}), "
                        f"and cannot be brought up to date: {why}; make it writable, or pass another --db PATH")
    conn.row_factory = sqlite3.Row
    conn.read_only = why
    return conn


def begin_write(conn: sqlite3.Connection, path: str | os.PathLike) -> None:
    """``BEGIN IMMEDIATE``: take the write lock, waiting up to :data:`LOCK_WAIT_S` for another program
    that holds it. SQLite waits in C, where a Ctrl-C waits for the wait's end, so it waits a fifth
    of a second at a time. A database still held, or that cannot be written, is a one-line UserError
    (:func:`write_error`)."""
    if getattr(conn, "read_only", None):
        raise read_only_error(path, conn.read_only)
    deadline = time.monotonic() + LOCK_WAIT_S
    conn.execute("PRAGMA busy_timeout = 200")
    try:
        while True:
            try:
                conn.execute("BEGIN IMMEDIATE")
                return
            except sqlite3.OperationalError as e:
                if _locked(e) and time.monotonic() < deadline:
                    continue
                err = write_error(e, path)
                if err is None:
                    raise
                raise err from None
    finally:
        conn.execute(f"PRAGMA busy_timeout = {max(0, int(LOCK_WAIT_S * 1000))}")


def write_error(e: BaseException, path: str | os.PathLike) -> UserError | None:
    """A write to the database ``path`` that failed for a reason of its environment, as a one-line
    error: another program holds it (exit 2, as :func:`connect` says it), it cannot be written (a
    read-only file, folder or file system; exit 2), the disk is full or failed (exit 1, as a full
    disk is for any output, ``slicer.files``). None for any other error."""
    if not isinstance(e, sqlite3.OperationalError):
        return None
    if _locked(e):
        return UserError(f"cannot write the database {path} ({e}): another program holds it; "
                         "try again, or pass another --db PATH")
    name = _errorname(e)
    if name.startswith("SQLITE_READONLY"):
        return read_only_error(path, _why_read_only(Path(path)) or str(e))
    if _disk_failed(e):
        return OutputFailed(f"cannot write the database {path} ({e}); nothing was written (free some space, "
                            "or pass another --db PATH)")
    return None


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
    as it runs, and an ``ALTER TABLE ... ADD COLUMN`` of a column already there is skipped, so a
    migration applied twice would do nothing more (a migration that is a function sees to that
    itself).

    A migration runs with foreign keys off, as SQLite's procedure for remaking a table asks (a
    table that others refer to cannot be dropped and made anew otherwise: migration 3), and the
    foreign keys are checked before it commits: one it broke rolls it back (one broken before, by
    a hand's edit with foreign keys off, does not stop it)."""
    conn.execute("PRAGMA foreign_keys=OFF")         # (a no-op inside a transaction: before BEGIN)
    try:
        conn.execute("BEGIN IMMEDIATE")
        try:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            if version > len(MIGRATIONS):
                raise UserError(f"{p} has schema version {version}, newer than this foamslicer "
                                f"({len(MIGRATIONS)}); upgrade foamslicer or pass another --db PATH")
            if version < len(MIGRATIONS):
                migration = MIGRATIONS[version]
                broken_before = {tuple(r) for r in conn.execute("PRAGMA foreign_key_check")}
                if callable(migration):
                    migration(conn)
                else:
                    for stmt in _statements(migration):
                        if not _column_there(conn, stmt):
                            conn.execute(_if_not_exists(stmt))
                broken = sorted({tuple(r) for r in conn.execute("PRAGMA foreign_key_check")} - broken_before,
                                key=repr)
                if broken:
                    raise sqlite3.IntegrityError(f"migration {version + 1} broke a foreign key of table "
                                                 f"{broken[0][0]} (row {broken[0][1]})")
                version += 1
                conn.execute(f"PRAGMA user_version = {version}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
    finally:
        conn.execute("PRAGMA foreign_keys=ON")
    return version


_ADD_COLUMN = re.compile(r"^\s*ALTER\s+TABLE\s+(\w+)\s+ADD\s+(?:COLUMN\s+)?(\w+)", re.IGNORECASE)


def _column_there(conn: sqlite3.Connection, stmt: str) -> bool:
    """Whether ``stmt`` is an ``ALTER TABLE t ADD COLUMN c`` whose table has the column already
    (SQLite has no ``ADD COLUMN IF NOT EXISTS``)."""
    m = _ADD_COLUMN.match(stmt)
    return m is not None and any(r[1] == m.group(2) for r in conn.execute(f"PRAGMA table_info({m.group(1)})"))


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
