"""The lab log: specimens, their prints, tests, modulus fits and predictions, in foamslicer's database.

Tables (migration 2 of :mod:`printer.db`): ``lab_specimens`` (one row per printed specimen
design: kind, gauge length and cross-section, foam parameters, the series and swept value, the
G-code's SHA-256), ``lab_prints`` (specimen <-> ``print_jobs`` row of the job log),
``lab_tests`` (one imported test-machine export, its data in s, mm and N), ``lab_fits`` (each
modulus fit of a test; the latest one counts) and ``lab_predictions`` (a foam material model's
prediction; no foam has a model yet, so each specimen gets a row whose model and modulus are
NULL — a later issue adds homogenization).

Every write is one transaction; a failure rolls it back, so a bad import leaves the file as it
was.  Series reports (:meth:`LabLog.series_report`) group repeat tests of a specimen (mean,
sample standard deviation) and give the seeds' relative stiffness: each specimen's mean modulus
over the series mean (seed 000 Fig. 23, seed 002 Fig. 16).
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
from dataclasses import asdict
from pathlib import Path
from typing import Self

from slicer.errors import UserError

from . import db
from .tensile import Curve, Fit, group_stats, relative_ratios

__all__ = ["LabLog", "PendingSpecimens", "n_points"]

_SPECIMEN_COLS = ("label", "short_label", "series", "kind", "test_mode", "gauge_length_mm", "width_mm",
                  "thickness_mm", "area_mm2", "foam", "series_param", "series_value", "gcode_path",
                  "gcode_sha256", "stl_path")


class LabLog:
    """The lab tables of one database file."""

    def __init__(self, path: str | os.PathLike | None = None, *, write: bool = False):
        """``write``: the caller is to write, so a database that cannot be written is refused here,
        before any work (else it opens read-only, :func:`printer.db.connect`, and a write says so)."""
        self.path = Path(path) if path is not None else db.default_db_path()
        self.conn = db.connect(self.path, write=write)

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- transactions ------------------------------------------------------
    def _begin(self):
        """Take the write lock, waiting for another program that holds it (:data:`printer.db.LOCK_WAIT_S`);
        one still holding it, or a database that cannot be written, is a one-line UserError."""
        db.begin_write(self.conn, self.path)

    def _commit(self):
        try:
            self.conn.execute("COMMIT")
        except sqlite3.OperationalError as e:
            self.rollback()
            err = db.write_error(e, self.path)
            if err is None:
                raise
            raise err from None

    def rollback(self) -> None:
        """Roll back the transaction in progress, if any (SQLite may have rolled it back itself after an
        error); a rollback that fails leaves it to the close."""
        if self.conn.in_transaction:
            try:
                self.conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass

    def _run(self, body, commit: bool = True):
        """Run ``body()`` in one transaction; roll back on any error. Another program holding the
        database, a read-only database or a full disk is a one-line UserError (:func:`printer.db.write_error`).
        ``commit`` False: the transaction is left open for the caller to commit (:class:`PendingSpecimens`)."""
        self._begin()
        try:
            out = body()
        except BaseException as e:
            self.rollback()
            err = db.write_error(e, self.path)
            if err is None:
                raise
            raise err from None
        if commit:
            self._commit()
        return out

    # -- specimens ---------------------------------------------------------
    def add_specimens(self, rows: list[dict]) -> list[int]:
        """Register specimens (dicts with the lab_specimens columns) and their empty predictions."""
        return self._run(lambda: self._insert_specimens(rows))

    def pending_specimens(self, rows: list[dict]) -> "PendingSpecimens":
        """Specimens to register in one step with the move of their files (:class:`PendingSpecimens`)."""
        return PendingSpecimens(self, rows)

    def _insert_specimens(self, rows: list[dict]) -> list[int]:
        """Insert specimen rows and their empty predictions, in the transaction in progress; a label already
        there is a UserError."""
        ids = []
        now = time.time()
        for r in rows:
            if self.conn.execute("SELECT 1 FROM lab_specimens WHERE label=?", (r["label"],)).fetchone():
                raise UserError(f"specimen {r['label']} is already in the lab log {self.path}; "
                                "choose another --name for the series")
            vals = [json.dumps(r[c], sort_keys=True) if c == "foam" else r.get(c) for c in _SPECIMEN_COLS]
            cur = self.conn.execute(
                f"INSERT INTO lab_specimens ({', '.join(_SPECIMEN_COLS)}, created_at)"
                f" VALUES ({', '.join('?' * len(_SPECIMEN_COLS))}, ?)", (*vals, now))
            sid = cur.lastrowid
            self.conn.execute("INSERT INTO lab_predictions (specimen_id, model, modulus_mpa, note, created_at)"
                              " VALUES (?, NULL, NULL, ?, ?)",
                              (sid, f"no material model for the {json.loads(vals[9]).get('foam', '?')} foam yet",
                               now))
            ids.append(sid)
        return ids

    def specimen(self, *, label: str | None = None, job: int | None = None, sha: str | None = None) -> dict:
        """The specimen named by its label (full 'SERIES/S3', or a short 'S3' if unique), a print
        job id of the job log, or its G-code's SHA-256 (or a unique prefix of at least 8)."""
        c = self.conn
        if label is not None:
            rows = c.execute("SELECT * FROM lab_specimens WHERE label=?", (label,)).fetchall()
            if not rows:
                rows = c.execute("SELECT * FROM lab_specimens WHERE short_label=?", (label,)).fetchall()
            if len(rows) > 1:
                raise UserError(f"specimen label {label} is in several series "
                                f"({', '.join(r['series'] for r in rows)}); give SERIES/{label}")
            if not rows:
                raise UserError(f"no specimen {label} in the lab log {self.path}; "
                                "'foamslicer lab specimens' lists them")
            return dict(rows[0])
        if job is not None:
            j = c.execute("SELECT id, file_path, file_sha256 FROM print_jobs WHERE id=?", (job,)).fetchone()
            if j is None:
                raise UserError(f"no print job {job} in {self.path}; list jobs with 'foamslicer printer jobs'")
            r = c.execute("SELECT * FROM lab_specimens WHERE gcode_sha256=? ORDER BY id DESC",
                          (j["file_sha256"],)).fetchone()
            if r is None:
                raise UserError(f"print job {job} printed {j['file_path']}, which is no specimen in the lab log "
                                "(write specimens with 'foamslicer specimen')")
            return dict(r)
        if sha is not None:
            s = sha.strip().lower()
            if len(s) < 8 or any(ch not in "0123456789abcdef" for ch in s):
                raise UserError(f"--sha {sha}: give 8 or more hex digits of the G-code's SHA-256")
            rows = c.execute("SELECT * FROM lab_specimens WHERE gcode_sha256 LIKE ? ORDER BY id DESC",
                             (s + "%",)).fetchall()
            if not rows:
                raise UserError(f"no specimen whose G-code has SHA-256 {sha} in the lab log {self.path}")
            if len({r["gcode_sha256"] for r in rows}) > 1:
                raise UserError(f"--sha {sha} matches several G-codes; give more digits")
            return dict(rows[0])
        raise UserError("name the specimen: --specimen LABEL, --job ID or --sha SHA256")

    def specimens(self, series: str | None = None) -> list[dict]:
        q = "SELECT * FROM lab_specimens" + (" WHERE series=?" if series is not None else "") + \
            " ORDER BY series, series_value, id"
        return [dict(r) for r in self.conn.execute(q, (series,) if series is not None else ())]

    def series_specimens(self, series: str) -> list[dict]:
        """The specimens of a series; an unknown series is a UserError naming the known ones."""
        specs = self.specimens(series)
        if not specs:
            known = sorted({s["series"] for s in self.specimens()})
            raise UserError(f"no series {series} in the lab log {self.path}"
                            + (f" (series: {', '.join(known)})" if known else ""))
        return specs

    # -- tests and fits ----------------------------------------------------
    def refuse_duplicate(self, specimen: dict, curve: Curve) -> None:
        """Raise a UserError where an export with the bytes of ``curve`` (its SHA-256) is already a
        stored test: for ``specimen`` it would count as a second repeat test, for another specimen
        the lab has mixed up its files (one run of the machine is one test of one specimen)."""
        if not curve.sha256:
            return
        r = self.conn.execute("SELECT t.id, t.source_path, s.label FROM lab_tests t"
                              " JOIN lab_specimens s ON s.id = t.specimen_id"
                              " WHERE t.source_sha256=? ORDER BY t.id LIMIT 1", (curve.sha256,)).fetchone()
        if r is None:
            return
        same_file = os.path.abspath(curve.path) == r["source_path"]
        source = "" if same_file else f" (from {r['source_path']}, the same bytes)"
        if r["label"] == specimen["label"]:
            raise UserError(f"{curve.path} is already test {r['id']} of {r['label']}{source}: importing it "
                            "again would count it as another repeat test; nothing stored")
        raise UserError(f"{curve.path} is already test {r['id']}, of specimen {r['label']}{source}, not "
                        f"{specimen['label']}: one export is one test of one specimen (files mixed up?); "
                        "nothing stored")

    def import_test(self, specimen: dict, curve: Curve, fit: Fit | None, job: int | None = None) -> int:
        """Store one export (and its fit) for a specimen, linking it to the print jobs of its G-code;
        an export already stored (:meth:`refuse_duplicate`) is a UserError and stores nothing."""
        def body():
            self.refuse_duplicate(specimen, curve)      # in the transaction: no other import in between
            now = time.time()
            cur = self.conn.execute(
                "INSERT INTO lab_tests (specimen_id, source_path, source_sha256, format, imported_at,"
                " columns, meta, n_points, data) VALUES (?,?,?,?,?,?,?,?,?)",
                (specimen["id"], os.path.abspath(curve.path), curve.sha256, curve.format, now,
                 json.dumps(curve.columns, sort_keys=True), json.dumps(curve.meta, sort_keys=True),
                 n_points(curve), json.dumps(curve.arrays())))
            tid = cur.lastrowid
            if fit is not None:
                self._insert_fit(tid, fit, now)
            jobs = {job} if job is not None else set()
            if specimen.get("gcode_sha256"):
                jobs |= {r[0] for r in self.conn.execute("SELECT id FROM print_jobs WHERE file_sha256=?",
                                                         (specimen["gcode_sha256"],))}
            for j in sorted(jobs):
                self.conn.execute("INSERT OR IGNORE INTO lab_prints (specimen_id, job_id, linked_at) VALUES (?,?,?)",
                                  (specimen["id"], j, now))
            return tid
        return self._run(body)

    def _insert_fit(self, test_id: int, fit: Fit, now: float) -> int:
        d = asdict(fit)
        cols = ("method", "modulus_mpa", "intercept_mpa", "strain_lo", "strain_hi", "ext_lo", "ext_hi",
                "n_points", "r2", "rms_mpa", "tolerance_mpa")
        cur = self.conn.execute(f"INSERT INTO lab_fits (test_id, {', '.join(cols)}, fitted_at)"
                                f" VALUES (?, {', '.join('?' * len(cols))}, ?)",
                                (test_id, *[d[c] for c in cols], now))
        return cur.lastrowid

    def add_fits(self, fits: list[tuple[int, Fit]]) -> None:
        self._run(lambda: [self._insert_fit(t, f, time.time()) for t, f in fits])

    def delete_tests(self, test_ids: list[int]) -> list[dict]:
        """Remove tests and their fits (one transaction): each is checked first, so an unknown id
        is a UserError that removes nothing. Returns, per test, its id, specimen label, source
        and number of fits removed."""
        def body():
            out = []
            for tid in dict.fromkeys(test_ids):
                r = self.conn.execute("SELECT t.id, t.source_path, s.label FROM lab_tests t JOIN lab_specimens s"
                                      " ON s.id = t.specimen_id WHERE t.id=?", (tid,)).fetchone()
                if r is None:
                    raise UserError(f"no test {tid} in the lab log {self.path}; nothing deleted "
                                    "('foamslicer lab report SERIES' lists the tests)")
                fits = self.conn.execute("DELETE FROM lab_fits WHERE test_id=?", (tid,)).rowcount
                self.conn.execute("DELETE FROM lab_tests WHERE id=?", (tid,))
                out.append({"deleted": tid, "specimen": r["label"], "source": r["source_path"], "fits": fits})
            return out
        return self._run(body)

    def tests(self, specimen_id: int) -> list[dict]:
        return [dict(r) for r in self.conn.execute("SELECT * FROM lab_tests WHERE specimen_id=? ORDER BY id",
                                                   (specimen_id,))]

    def curve(self, test: dict) -> Curve:
        import numpy as np

        d = json.loads(test["data"])
        arr = {k: np.asarray(v) for k, v in d.items()}
        return Curve(path=test["source_path"], format=test["format"], force=arr.get("force"),
                     extension=arr.get("extension"), time=arr.get("time"), strain=arr.get("strain"),
                     stress=arr.get("stress"), columns=json.loads(test["columns"]), meta=json.loads(test["meta"]),
                     sha256=test["source_sha256"])

    def latest_fit(self, test_id: int) -> dict | None:
        r = self.conn.execute("SELECT * FROM lab_fits WHERE test_id=? ORDER BY id DESC LIMIT 1",
                              (test_id,)).fetchone()
        return dict(r) if r else None

    def prediction(self, specimen_id: int) -> dict | None:
        r = self.conn.execute("SELECT * FROM lab_predictions WHERE specimen_id=? ORDER BY id DESC LIMIT 1",
                              (specimen_id,)).fetchone()
        return dict(r) if r else None

    # -- reports -----------------------------------------------------------
    def series_report(self, series: str) -> dict:
        """Per specimen: tests with their latest fit (``tests``: all of them, fitted or not; ``n``:
        those with a fit), mean and sample standard deviation of the fitted moduli (None for no
        fit, the deviation None for one), measured and predicted ratios over the series mean."""
        specs = self.series_specimens(series)
        rows, tests = [], []
        for s in specs:
            ts = []
            for t in self.tests(s["id"]):
                f = self.latest_fit(t["id"])
                ts.append({"test": t, "fit": f})
                tests.append({"specimen": s, "test": t, "fit": f})
            mean, sd, n = group_stats([x["fit"]["modulus_mpa"] for x in ts if x["fit"]])
            pred = self.prediction(s["id"])
            rows.append({"specimen": s, "tests": ts, "n": n, "mean": mean if n else None, "sd": sd if n > 1 else None,
                         "predicted": pred["modulus_mpa"] if pred else None,
                         "model": pred["model"] if pred else None})
        for r, q in zip(rows, relative_ratios([r["mean"] for r in rows])):
            r["ratio"] = q
        for r, q in zip(rows, relative_ratios([r["predicted"] for r in rows])):
            r["predicted_ratio"] = q
        return {"series": series, "rows": rows, "tests": tests}


class PendingSpecimens:
    """Specimens registered in one step with the move of their files into the output folder
    (``labcli._write_all``), so that the folder holds them if and only if the log does:
    :meth:`begin` takes the write lock (waiting for another program that holds it, before any file
    is moved) and adds the rows, :meth:`commit` makes them stay once the files are in, and
    :meth:`rollback` drops them where the move failed. After a failure, :meth:`committed` asks the
    log whether the commit went through (a signal may come just after it)."""

    def __init__(self, log: LabLog, rows: list[dict]):
        self.log = log
        self.rows = rows            # (filled in while the files are written: read at begin)

    def begin(self) -> None:
        self.log._run(lambda: self.log._insert_specimens(self.rows), commit=False)

    def commit(self) -> None:
        self.log._commit()

    def rollback(self) -> None:
        self.log.rollback()

    def committed(self) -> bool:
        if self.log.conn.in_transaction or not self.rows:
            return False
        try:
            return self.log.conn.execute("SELECT 1 FROM lab_specimens WHERE label=?",
                                         (self.rows[0]["label"],)).fetchone() is not None
        except sqlite3.Error:
            return False


def n_points(curve: Curve) -> int:
    """The number of samples of a curve: of its load, or of its stress where the export has only
    stress and strain."""
    return len(curve.force if curve.force is not None else curve.stress)


def sqlite_error(e: sqlite3.Error, path) -> UserError:
    return UserError(f"lab log {path}: {e}")
