"""The lab log: specimens, their prints, tests, modulus fits and predictions, in foamslicer's database.

Tables (migration 2 of :mod:`printer.db`): ``lab_specimens`` (one row per printed specimen
design: kind, gauge length and cross-section, foam parameters, the series and swept value, the
G-code's SHA-256), ``lab_prints`` (specimen <-> ``print_jobs`` row of the job log),
``lab_tests`` (one imported test-machine export, its data in s, mm and N, and since migration 4
the print job it was imported with), ``lab_fits`` (each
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
            j = c.execute("SELECT * FROM print_jobs WHERE id=?", (job,)).fetchone()
            if j is None:
                raise UserError(f"no print job {job} in {self.path}; list jobs with 'foamslicer printer jobs'")
            r = c.execute("SELECT * FROM lab_specimens WHERE gcode_sha256=? ORDER BY id DESC",
                          (j["file_sha256"],)).fetchone()
            if r is None:
                raise self._no_specimen_of(dict(j))
            self._refuse_unfinished(dict(j), dict(r))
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

    def _no_specimen_of(self, j: dict) -> UserError:
        """The error for a print job whose G-code is no specimen's. Where the file's header names a
        specimen of the log (``; foamslicer: specimen_label``, kept in the job's ``foam``), the file
        was edited after ``foamslicer specimen`` wrote it (a temperature changed, say): the error says
        so, and how to import all the same, rather than that the specimen does not exist."""
        try:
            label = (json.loads(j["foam"] or "{}") or {}).get("specimen_label")
        except (ValueError, AttributeError):
            label = None
        s = None
        if isinstance(label, str) and label:
            s = self.conn.execute("SELECT label, gcode_sha256 FROM lab_specimens WHERE label=?", (label,)).fetchone()
        if s is not None:
            return UserError(f"print job {j['id']} printed {j['file_path']}, whose header names specimen {label} of "
                             f"the lab log {self.path}, but whose contents differ from what 'foamslicer specimen' "
                             f"wrote (SHA-256 {j['file_sha256'][:12]} against {(s['gcode_sha256'] or '')[:12]}: "
                             f"edited since); nothing stored (if the change does not matter, import with "
                             f"--specimen {label}, which records no job)")
        if isinstance(label, str) and label:
            return UserError(f"print job {j['id']} printed {j['file_path']}, whose header names specimen {label}, "
                             f"which is not in the lab log {self.path} (another database? pass its --db PATH)")
        return UserError(f"print job {j['id']} printed {j['file_path']}, which is no specimen in the lab log "
                         f"{self.path} (write specimens with 'foamslicer specimen')")

    def _finished(self, j: dict) -> bool:
        """Whether print job ``j`` printed its file whole: it is ``done``, or a chain of resumes
        (``print --resume``) of it ended ``done``, which printed the rest of the same file on the
        same part."""
        seen: set[int] = set()
        todo = [j]
        while todo:
            x = todo.pop()
            if x["outcome"] == "done":
                return True
            if x["id"] in seen:
                continue
            seen.add(x["id"])
            todo.extend(dict(r) for r in self.conn.execute("SELECT * FROM print_jobs WHERE resume_of=?", (x["id"],)))
        return False

    def _refuse_unfinished(self, j: dict, spec: dict) -> None:
        """Refuse a test by a print job that did not print its specimen whole (cancelled, halted, reset,
        lost, still running, or failed), unless a resume of it finished: what the lab tested is not
        the specimen the log describes, and its modulus would go into the series' figures unmarked.
        The message names the outcome and where the job stopped, and how to import regardless (the
        lab tested the part knowingly): ``--specimen``, which records no job."""
        if self._finished(j):
            return
        if j["lines_confirmed"] == 0:
            where = "no line of the file was confirmed"
        else:
            where = (f"stopped after file line {j['last_line']}, {j['lines_confirmed']} of the file's "
                     f"{j['lines_total']} commands confirmed")
        raise UserError(f"print job {j['id']} in {self.path} did not finish ({j['outcome']}: {where}), and no resume "
                        f"of it did: specimen {spec['label']} is not whole; nothing stored (if the lab tested it "
                        f"regardless, import with --specimen {spec['label']}, which records no job)")

    def whole_prints(self, spec: dict) -> list[int]:
        """The print jobs of the log that printed ``spec``'s G-code (its SHA-256) whole, themselves
        or by a resume (:meth:`_finished`): none means the part tested is on record as no print, for
        an import by ``--specimen`` or ``--sha`` to note."""
        if not spec.get("gcode_sha256"):
            return []
        rows = self.conn.execute("SELECT * FROM print_jobs WHERE file_sha256=? ORDER BY id",
                                 (spec["gcode_sha256"],)).fetchall()
        return [r["id"] for r in rows if self._finished(dict(r))]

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
        an export already stored (:meth:`refuse_duplicate`) is a UserError and stores nothing. ``job``
        (``lab import --job``) is kept with the test (``lab_tests.job_id``, migration 4): with a
        specimen printed twice, the link per G-code (``lab_prints``) cannot say which print was tested."""
        def body():
            self.refuse_duplicate(specimen, curve)      # in the transaction: no other import in between
            now = time.time()
            cur = self.conn.execute(
                "INSERT INTO lab_tests (specimen_id, source_path, source_sha256, format, imported_at,"
                " columns, meta, n_points, data, job_id) VALUES (?,?,?,?,?,?,?,?,?,?)",
                (specimen["id"], os.path.abspath(curve.path), curve.sha256, curve.format, now,
                 json.dumps(curve.columns, sort_keys=True), json.dumps(curve.meta, sort_keys=True),
                 n_points(curve), json.dumps(curve.arrays()), job))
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
        is a UserError that removes nothing. Returns, per test, its id, specimen label, print job
        (None for none), source and number of fits removed. An id removed is never given to
        another test (AUTOINCREMENT, migration 3): a correction run twice finds nothing to delete."""
        def body():
            out = []
            for tid in dict.fromkeys(test_ids):
                r = self.conn.execute("SELECT t.id, t.source_path, t.job_id, s.label FROM lab_tests t"
                                      " JOIN lab_specimens s ON s.id = t.specimen_id WHERE t.id=?", (tid,)).fetchone()
                if r is None:
                    raise UserError(f"no test {tid} in the lab log {self.path}; nothing deleted "
                                    "('foamslicer lab report SERIES' lists the tests)")
                fits = self.conn.execute("DELETE FROM lab_fits WHERE test_id=?", (tid,)).rowcount
                self.conn.execute("DELETE FROM lab_tests WHERE id=?", (tid,))
                out.append({"deleted": tid, "specimen": r["label"], "job": r["job_id"], "source": r["source_path"],
                            "fits": fits})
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

    # -- export ------------------------------------------------------------
    def export_rows(self, series: str | None = None) -> list[dict]:
        """One dict per test (of ``series``, else of the whole log), in test id order, for ``lab
        export``: the test and its print job, its specimen (label, series, kind, swept parameter and
        value, gauge length, width, thickness, area, G-code SHA-256), the foam's parameters and fields
        as stored (``foam``, a dict), the latest fit (None-valued where there is none: a ``--no-fit``
        import) and where the strain came from, and the export's file. Everything a paper's table
        needs in one place, where ``lab report`` gives one series and no foam parameters."""
        from .tensile import strain_source_of

        specs = {s["id"]: s for s in (self.series_specimens(series) if series is not None else self.specimens())}
        rows = []
        for t in self.conn.execute("SELECT * FROM lab_tests ORDER BY id"):
            t = dict(t)
            s = specs.get(t["specimen_id"])
            if s is None:
                continue
            f = self.latest_fit(t["id"]) or {}
            rows.append({
                "test": t["id"], "job": t["job_id"], "specimen": s["label"], "series": s["series"],
                "kind": s["kind"], "test_mode": s["test_mode"], "series_param": s["series_param"],
                "series_value": s["series_value"], "gauge_length_mm": s["gauge_length_mm"],
                "width_mm": s["width_mm"], "thickness_mm": s["thickness_mm"], "area_mm2": s["area_mm2"],
                "foam": json.loads(s["foam"]) if s["foam"] else None,
                "modulus_mpa": f.get("modulus_mpa"), "method": f.get("method"), "strain_lo": f.get("strain_lo"),
                "strain_hi": f.get("strain_hi"), "ext_lo_mm": f.get("ext_lo"), "ext_hi_mm": f.get("ext_hi"),
                "r2": f.get("r2"), "fits": self.conn.execute("SELECT count(*) FROM lab_fits WHERE test_id=?",
                                                             (t["id"],)).fetchone()[0],
                "strain_from": strain_source_of(json.loads(t["columns"])), "n_points": t["n_points"], "format": t["format"],
                "source": t["source_path"], "source_sha256": t["source_sha256"],
                "gcode_sha256": s["gcode_sha256"], "imported_at": t["imported_at"]})
        return rows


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
