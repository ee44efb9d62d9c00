"""The print job log: one row per job in SQLite, one transcript file per job.

Rows live in the ``print_jobs`` table of foamslicer's database
(:mod:`printer.db`); every write is one transaction.  The serial transcript
of job ``<id>`` is ``<database>-jobs/<id>.log`` next to the database (``foamslicer.sqlite-jobs/12.log``,
so that two databases in one folder keep theirs apart; a row keeps the path its job wrote): one line per line
sent (``>``) or received (``<``) and per host note (``#``), each with seconds
since the job began.  ``# confirmed <file line>`` notes let a resume after a
host crash find the last line the printer confirmed even when the row is a
little behind.
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
from pathlib import Path

from slicer.errors import UserError

from . import db

__all__ = ["JobLog", "Transcript", "OUTCOMES"]

OUTCOMES = ("running", "done", "cancelled", "failed", "lost", "reset", "halted", "emergency")


class Transcript:
    """Append-only, line-buffered transcript of one job's serial traffic."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", encoding="utf-8", errors="replace", buffering=1 << 16)
        self._t0 = time.monotonic()

    def _w(self, mark: str, text: str) -> None:
        self._f.write(f"{time.monotonic() - self._t0:.4f} {mark} {text}\n")

    def sent(self, data: bytes) -> None:
        for line in data.decode("latin-1").splitlines():
            self._w(">", line)

    def received(self, line: str) -> None:
        self._w("<", line)

    def note(self, text: str) -> None:
        self._w("#", text)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    @staticmethod
    def sent_command(path: Path, n: int) -> str | None:
        """The command last sent as line ``n`` in a transcript (None if never)."""
        mark = f" > N{n} "
        found = None
        try:
            with open(path, "r", encoding="utf-8", errors="replace") as f:
                for line in f:
                    i = line.find(mark)
                    if i >= 0:
                        found = line[i + len(mark):].rstrip("\n").rsplit("*", 1)[0].strip()
        except FileNotFoundError:
            return None
        return found

    @staticmethod
    def notes(path: Path, prefix: str) -> list[str]:
        """The host notes (``#``) of a transcript that begin with ``prefix``, without it, in order."""
        out = []
        mark = f" # {prefix}"
        try:
            with open(path, "r", encoding="utf-8", errors="replace") as f:
                for line in f:
                    i = line.find(mark)
                    if i >= 0 and line[:i].replace(".", "", 1).isdigit():
                        out.append(line[i + len(mark):].rstrip("\n"))
        except FileNotFoundError:
            pass
        return out

    @staticmethod
    def last_confirmed(path: Path) -> int:
        """The highest ``# confirmed <line>`` in a transcript (0 if none)."""
        best = 0
        try:
            with open(path, "r", encoding="utf-8", errors="replace") as f:
                for line in f:
                    parts = line.split()
                    if len(parts) == 4 and parts[1] == "#" and parts[2] == "confirmed":
                        try:
                            best = max(best, int(parts[3]))
                        except ValueError:
                            pass
        except FileNotFoundError:
            pass
        return best


class JobLog:
    """The job table of one database file."""

    def __init__(self, path: str | os.PathLike | None = None):
        self.path = Path(path) if path is not None else db.default_db_path()
        self.conn = db.connect(self.path)

    def close(self) -> None:
        self.conn.close()

    def set_lock_wait(self, seconds: float) -> None:
        """How long a write waits for another program's write lock before it fails with
        ``database is locked`` (:func:`printer.db.is_locked`); :data:`printer.db.LOCK_WAIT_S` at first.
        A running job waits briefly (the printer must not starve), then longer for its last write."""
        self.conn.execute(f"PRAGMA busy_timeout = {max(0, int(seconds * 1000))}")

    def __enter__(self) -> "JobLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def transcript_path(self, job_id: int) -> Path:
        """Where job ``job_id``'s transcript goes: in ``<database file name>-jobs`` beside it (as
        SQLite's own ``-wal`` and ``-journal``), never shared by another database in the folder."""
        return self.path.parent / f"{self.path.name}-jobs" / f"{job_id}.log"

    def _tx(self, sql: str, args=()) -> sqlite3.Cursor:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            cur = self.conn.execute(sql, args)
            self.conn.execute("COMMIT")
            return cur
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def start(self, *, file_path: str, file_sha256: str, port: str, baud: int,
              lines_total: int, foam: dict, start_line: int = 0,
              resume_of: int | None = None) -> int:
        """A new row in state ``running``; returns its id.  A resume (``resume_of``)
        takes over from the job it resumes in the same transaction: that row, and
        the rows of the chain of resumes before it, get a final outcome where they
        still say ``running`` (:meth:`_close_resumed`)."""
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            cur = self.conn.execute(
                "INSERT INTO print_jobs (file_path, file_sha256, started_at, port, baud,"
                " foam, lines_total, start_line, last_line, resume_of)"
                " VALUES (?,?,?,?,?,?,?,?,?,?)",
                (str(file_path), file_sha256, time.time(), port, baud,
                 json.dumps(foam, sort_keys=True), lines_total, start_line, start_line,
                 resume_of))
            job_id = cur.lastrowid
            self.conn.execute("UPDATE print_jobs SET transcript=? WHERE id=?",
                              (str(self.transcript_path(job_id)), job_id))
            if resume_of is not None:
                self._close_resumed(resume_of, job_id, start_line)
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        return job_id

    def _close_resumed(self, resume_of: int, by: int, start_line: int) -> None:
        """Within :meth:`start`'s transaction: end job ``resume_of`` (then the job it
        resumed, and so on) as ``lost``, "resumed by job <by>", where its row still says
        ``running``.  Such a row's host stopped without writing an outcome (``kill -9``,
        a crash, the computer going down): the log keeps no pid to tell a live host
        from a dead one, but once a resume holds the printer's port the old job is over,
        and its row must not claim to run for ever (``printer jobs`` would show several
        jobs running on one printer).  Its end time is its transcript's last write, the
        closest the log knows to when the host stopped (now, without a transcript); its
        last line, at least the line the resume starts after.  Rows of a log written
        before resumes did this are closed the same way by the next resume of their chain."""
        seen = {by}
        rid, successor, after = resume_of, by, start_line
        while rid is not None and rid not in seen:
            seen.add(rid)
            row = self.conn.execute("SELECT outcome, started_at, start_line, resume_of, transcript"
                                    " FROM print_jobs WHERE id=?", (rid,)).fetchone()
            if row is None:
                return
            if row["outcome"] == "running":
                ended = time.time()
                try:
                    mtime = os.stat(row["transcript"] or self.transcript_path(rid)).st_mtime
                    if row["started_at"] <= mtime <= ended:
                        ended = mtime
                except OSError:
                    pass
                self.conn.execute(
                    "UPDATE print_jobs SET outcome='lost', message=?, ended_at=?,"
                    " last_line=max(last_line, ?) WHERE id=? AND outcome='running'",
                    ((f"the host stopped without writing an outcome (killed, or its computer went "
                      f"down); resumed by job {successor}, after file line {after} by the log "
                      "and transcript"), ended, after, rid))
            successor, after, rid = rid, row["start_line"], row["resume_of"]

    def connected(self, job_id: int, *, printer: str | None, firmware: str | None,
                  capabilities: dict) -> None:
        self._tx("UPDATE print_jobs SET printer=?, firmware=?, capabilities=? WHERE id=?",
                 (printer, firmware, json.dumps(capabilities, sort_keys=True), job_id))

    def progress(self, job_id: int, *, lines_confirmed: int, last_line: int,
                 resends: int, errors: int, timeouts: int) -> None:
        self._tx("UPDATE print_jobs SET lines_confirmed=?, last_line=?, resends=?,"
                 " errors=?, timeouts=? WHERE id=?",
                 (lines_confirmed, last_line, resends, errors, timeouts, job_id))

    def restart_at(self, job_id: int, *, start_line: int, lines_confirmed: int) -> None:
        """A resume found the printer further on than the log: start there.  The job it
        resumed had those lines confirmed by the printer (the host went before it noted
        them), so that row's last line goes up to it too."""
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            self.conn.execute("UPDATE print_jobs SET start_line=?, last_line=?, lines_confirmed=?"
                              " WHERE id=?", (start_line, start_line, lines_confirmed, job_id))
            self.conn.execute("UPDATE print_jobs SET last_line=max(last_line, ?) WHERE id="
                              "(SELECT resume_of FROM print_jobs WHERE id=?)", (start_line, job_id))
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def set_first_n(self, job_id: int, first_n: int) -> None:
        self._tx("UPDATE print_jobs SET first_n=? WHERE id=?", (first_n, job_id))

    def finish(self, job_id: int, outcome: str, message: str, **progress) -> None:
        if outcome not in OUTCOMES:
            raise ValueError(outcome)
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            if progress:
                sets = ", ".join(f"{k}=?" for k in progress)
                self.conn.execute(f"UPDATE print_jobs SET {sets} WHERE id=?",
                                  (*progress.values(), job_id))
            self.conn.execute("UPDATE print_jobs SET outcome=?, message=?, ended_at=? WHERE id=?",
                              (outcome, message, time.time(), job_id))
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def get(self, job_id: int) -> dict:
        row = self.conn.execute("SELECT * FROM print_jobs WHERE id=?", (job_id,)).fetchone()
        if row is None:
            raise UserError(f"no print job {job_id} in {self.path}; "
                            "list jobs with 'foamslicer printer jobs'")
        return dict(row)

    def jobs_after(self, job_id: int, besides: int | None = None, *,
                   ports=None, printer: str | None = None) -> int:
        """How many jobs began after ``job_id`` (not counting ``besides``).

        With ``ports``, only jobs on one of those ports count: a job on another port ran on another
        printer (two printers on one host share the log).  With ``printer`` (a ``MACHINE_TYPE``), a
        job whose row names another printer does not count either: it was another machine on that
        port (plugged in while this one was out).  A job whose printer is unknown (it never
        connected) counts.  The same machine type is no proof of the same machine: identical
        printers report the same name, so on another port it does not count."""
        sql = "SELECT count(*) FROM print_jobs WHERE id > ? AND id != ?"
        args: list = [job_id, besides if besides is not None else -1]
        if ports is not None:
            ports = sorted(set(ports))
            sql += f" AND port IN ({','.join('?' * len(ports))})"
            args += ports
        if printer:
            sql += " AND (printer IS NULL OR printer = ?)"
            args.append(printer)
        return self.conn.execute(sql, args).fetchone()[0]

    def resumed_by(self, job_id: int) -> dict | None:
        """The newest job that resumed ``job_id`` (None if none did)."""
        row = self.conn.execute("SELECT * FROM print_jobs WHERE resume_of=? ORDER BY id DESC LIMIT 1",
                                (job_id,)).fetchone()
        return dict(row) if row is not None else None

    def recent(self, limit: int = 20) -> list[dict]:
        rows = self.conn.execute("SELECT * FROM print_jobs ORDER BY id DESC LIMIT ?", (limit,))
        return [dict(r) for r in rows]
