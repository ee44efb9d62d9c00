"""The ``specimen`` and ``lab`` commands of the foamslicer CLI (docs/lab.md).

- ``specimen KIND [foam options] [--series PARAM=V1:V2:N] -o DIR``: STL and G-code of test
  specimens (``slicer.specimens``), registered in the lab log.
- ``lab import FILE --specimen LABEL|--job ID|--sha SHA [--format ...]``: a test-machine export
  (``printer.tensile``), fitted and stored (``printer.lab``).
- ``lab fit``: fit stored tests again on a window or with another tolerance.
- ``lab report SERIES -o DIR``: CSV, Markdown and PNG plots of a series.
- ``lab specimens``: the specimens in the log.
- ``lab delete TEST...``: remove tests (a file imported onto the wrong specimen) and their fits.
- ``lab export -o FILE.csv [--json]``: every test with its job, specimen, foam and latest fit.

``slicer.cli.build_parser`` calls :func:`add_commands`.  Mistakes print one line and exit 2;
the database is only written after the whole input has been read and checked, in one
transaction.
"""

from __future__ import annotations

import copy
import csv
import errno
import io
import json
import math
import os
import re
import sys
from pathlib import Path

from slicer.errors import UserError

from .db import db_option, row_id

__all__ = ["add_commands"]


def _db_help():
    return "lab log database (default $FOAMSLICER_DB or $XDG_DATA_HOME/foamslicer/foamslicer.sqlite)"


def _window(text: str | None, what: str):
    if text is None:
        return None
    parts = text.split(":")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise UserError(f"--{what} {text}: use LO:HI, e.g. 0.005:0.02") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise UserError(f"--{what} {text}: needs finite LO < HI")
    return lo, hi


def _existing_log(path, write: bool = False):
    """The lab log of ``--db``, which must exist; ``write``: the command writes it, so a read-only one is
    refused now (a reading command reads one that cannot be written)."""
    from . import db
    from .lab import LabLog

    p = Path(path) if path else db.default_db_path()
    if not p.exists():
        raise UserError(f"no lab log at {p}: write specimens first ('foamslicer specimen ...') or pass --db PATH")
    return LabLog(p, write=write)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


#: The longest series name. Its files are named after it (``SERIES-S12.gcode``, and the report's
#: ``SERIES-specimens.csv``, 14 characters more), and a file name has at most 255 bytes; in a file name
#: each run of characters other than ASCII letters, digits and ``._-`` is one ``_`` (:func:`_safe`).
SERIES_MAX = 240

#: The most bytes a file name may have (NAME_MAX of Linux, macOS and the usual file systems).
NAME_MAX = 255


def _text(value: str | None, what: str, why: str = "give it in UTF-8") -> None:
    """Refuse, in one line, a ``value`` of ``what`` that is no text: bytes that are not UTF-8, as the
    shell passes a name typed in another encoding (a Latin-1 byte), which the lab log cannot keep."""
    if value is None:
        return
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        from slicer.gcode import comment_text

        raise UserError(f"{what} {comment_text(value)}: not UTF-8 text (a byte of another encoding, such as "
                        f"Latin-1); {why}") from None


def _series_name(series: str, given: bool) -> None:
    """Refuse, before any work, a series name that cannot name the series' files and rows."""
    what = "--name" if given else "the series name (from --series)"
    fix = "choose another --name" if given else "give a --name"
    if not series.strip():
        raise UserError(f"--name {series!r}: a series name may not be empty")
    if "/" in series:
        raise UserError(f"--name {series!r}: a series name may not contain '/'")
    _text(series, what, "a series name must be text: give it in UTF-8")
    if len(series) > SERIES_MAX:
        raise UserError(f"{what} {series[:20]}... has {len(series)} characters, more than the {SERIES_MAX} a series "
                        f"name may have (its files are named after it, and a file name has at most {NAME_MAX} "
                        f"bytes); {fix}")


def _out_folder(text: str) -> Path:
    """The folder of ``-o OUT``, checked (:func:`_check_out_folder`); an empty name, which would be
    the current folder, is a one-line UserError."""
    if not text.strip():
        raise UserError("-o/--out is empty: name the folder to write in (e.g. -o specimens)")
    out = Path(text)
    _check_out_folder(out)
    return out


def _check_out_folder(out: Path) -> None:
    """Refuse, before any work, an output folder ``-o OUT`` that is a file or lies under one."""
    if out.exists() and not out.is_dir():
        raise UserError(f"-o {out}: not a folder")
    for a in out.absolute().parents:
        if a.exists():
            if not a.is_dir():
                raise UserError(f"-o {out}: {a} is a file, not a folder")
            return


def _make_out_folder(out: Path) -> list[Path]:
    """Create the output folder (and its missing parents); a folder that cannot be made is a one-line
    UserError. Returns the folders it created, deepest first (for :func:`_remove_folders`)."""
    _check_out_folder(out)
    created = [a for a in (out.absolute(), *out.absolute().parents) if not a.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _remove_folders(created)
        raise UserError(f"-o {out}: cannot create the folder ({exc.strerror or exc}); "
                        "choose another output folder") from None
    return created


def _remove_folders(folders: list[Path]) -> None:
    """Remove the folders that are empty of ``folders`` (deepest first), leaving the others."""
    for f in folders:
        try:
            f.rmdir()
        except OSError:
            pass


def _fit_args(p):
    g = p.add_mutually_exclusive_group()
    g.add_argument("--strain", metavar="LO:HI", help="fit on this strain window (mm/mm)")
    g.add_argument("--displacement", metavar="LO:HI", help="fit on this displacement window (mm)")
    p.add_argument("--tolerance", type=float, metavar="MPA",
                   help="automatic window: RMS residual allowed, MPa (default 1.1 x the data's noise)")


def _fit(curve, spec, args):
    from .tensile import fit_modulus

    if args.tolerance is not None and not (math.isfinite(args.tolerance) and args.tolerance > 0):
        raise UserError(f"--tolerance {args.tolerance}: must be a positive number of MPa")
    return fit_modulus(curve, spec["gauge_length_mm"], spec["area_mm2"],
                       strain_window=_window(args.strain, "strain"),
                       ext_window=_window(args.displacement, "displacement"), tolerance=args.tolerance)


# --------------------------------------------------------------------------
# specimen

def _refuse_swept_field(param: str, foam) -> None:
    """Refuse a series over a parameter that a field which varies also sets.  The swept value is the
    foam's constant parameter, and a field that varies sets the parameter at every site
    (docs/fields.md): the specimens would print alike and be logged under different values.  A
    specimen's cell is not chosen for an infill density, so the constant density does not pick it
    either.  Only the cone foam's theta still acts: with mu it sets the apex of the theta-mu tandem
    (docs/fields.md), so a theta series moves mu.  (A field of one value everywhere with another value
    is refused as two values: ``slicer.cli.foam_from_args``.)"""
    name = param.replace("-", "_")
    f = foam.fields.get(name)
    if f is None or f.is_constant() or (name == "theta" and getattr(foam, "tandem", lambda: False)()):
        return
    raise UserError(f"--series sweeps {param}, which the field {name} ({f.describe()}) sets everywhere: the "
                    f"specimens would all print alike; sweep another parameter, or leave the field out")


def cmd_specimen(args) -> int:
    from slicer.layerpool import threads_option, warm

    threads = threads_option(args.threads, "specimen")
    warm(threads, "slicer.slicejob", "slicer.conefoam")     # the workers ready to start (layerpool.warm)
    return _specimens(args, threads)


def _specimens(args, threads: int) -> int:
    from slicer import mesh as mesh_mod
    from slicer import profiles, specimens
    from slicer.cli import foam_from_args
    from slicer.foam import with_fill
    from slicer.shells import bead_spacing
    from slicer.slicejob import Slicer, SliceSettings, summary

    from .gcodeinfo import read_info
    from .lab import LabLog

    k = specimens.kind(args.kind)
    _text(args.series, "--series")
    param, values = specimens.series_values(args.series) if args.series else (None, [None])
    series = args.name if args.name is not None else (f"{k.name}-{param}" if param else k.name)
    _series_name(series, args.name is not None)
    out = _out_folder(args.out)
    if not args.no_log:                             # (the log keeps the files' paths as text)
        _text(os.path.abspath(out), "-o", "choose another folder, or pass --no-log")
    printer = profiles.load_printer(args.printer or profiles.DEFAULT_PRINTER)
    material = profiles.load_material(args.material or profiles.DEFAULT_MATERIAL)
    settings = SliceSettings(layer_height=args.layer_height, first_layer_height=args.layer_height,
                             perimeters=args.perimeters, top_layers=args.top_layers,
                             bottom_layers=args.bottom_layers, skirt_loops=args.skirt_loops,
                             infill_anchor_max=args.infill_anchor_max)
    spacing = bead_spacing(settings.width(printer.nozzle_diameter), settings.layer_height)
    log = None if args.no_log else LabLog(args.db, write=True)
    try:
        labels = [f"{series}/S{i + 1}" for i in range(len(values))]
        if log is not None:
            taken = [lb for lb in labels if log.conn.execute("SELECT 1 FROM lab_specimens WHERE label=?",
                                                             (lb,)).fetchone()]
            if taken:
                raise UserError(f"specimen {taken[0]} is already in the lab log {log.path}; "
                                "choose another --name for the series")
        thickness = k.thickness if args.thickness is None else args.thickness
        if k.name == "seed002-cube" and args.thickness is not None:
            raise UserError("--thickness: the seed 002 cube is 30 mm on every side")
        jobs = []
        for i, v in enumerate(values):
            a = copy.copy(args)
            a.foam_param = list(args.foam_param) + ([f"{param}={v:g}"] if param else [])
            # what the foam fills, so that a series too dense for the beads is refused (foam.check_fill)
            foam = None if args.foam == "none" else with_fill(foam_from_args(a), spacing)
            if param is not None and foam is not None:
                _refuse_swept_field(param, foam)
            short = f"S{i + 1}"
            engrave = None if args.no_engrave else specimens.engraving(k, short)
            if not specimens.thick_enough_to_engrave(thickness, 2 * args.layer_height):
                engrave = None                           # specimen_mesh would not cut it: say so in the header
            m = specimens.specimen_mesh(k, thickness, engrave, depth=2 * args.layer_height,
                                        name=f"{series}-{short}")
            placed = mesh_mod.place_on_bed(m, printer.bed_size)
            width = k.gauge_width
            area = width * (thickness if k.name != "seed002-cube" else k.thickness)
            extra = {"specimen": k.name, "specimen_label": labels[i], "series": series,
                     "series_param": param or "", "series_value": "" if v is None else f"{v:g}",
                     "test_mode": k.test_mode, "gauge_length_mm": f"{k.gauge_length:g}",
                     "gauge_width_mm": f"{width:g}", "thickness_mm": f"{thickness:g}", "area_mm2": f"{area:g}",
                     "engraved": short if engrave is not None else ""}
            try:                                         # (the foam is checked here: name the specimen)
                sl = Slicer(placed, printer, material, settings, foam, quiet=args.quiet,
                            solid_regions=specimens.grip_regions(k), header_extra=extra, threads=threads)
            except UserError as exc:
                if param is None:
                    raise
                raise UserError(f"specimen {labels[i]} ({param} = {v:g}): {exc}") from None
            row = {"label": labels[i], "short_label": short, "series": series, "kind": k.name,
                   "test_mode": k.test_mode, "gauge_length_mm": k.gauge_length, "width_mm": width,
                   "thickness_mm": thickness, "area_mm2": area,
                   "foam": foam.describe() if foam is not None else {"foam": "none"},
                   "series_param": param, "series_value": v}
            jobs.append((m, sl, row))
        rows = []
        names = [_safe(f"{series}-{row['short_label']}") for _, _, row in jobs]
        lines = []                                            # made before the commit, printed after it

        def write(stage: Path) -> None:
            # the whole series or none of it: an interrupted one leaves no STL without its G-code
            for (m, sl, row), name in zip(jobs, names):
                mesh_mod.write_stl(str(stage / f"{name}.stl"), m)
                rep = sl.write(str(stage / f"{name}.gcode"))
                row.update(gcode_sha256=read_info(str(stage / f"{name}.gcode")).sha256,
                           gcode_path=os.path.abspath(out / f"{name}.gcode"),
                           stl_path=os.path.abspath(out / f"{name}.stl"))
                rows.append(row)
                if not args.quiet:
                    print(summary(rep, str(out / f"{name}.gcode")), file=sys.stderr)
            lines.extend(json.dumps({"label": row["label"], "gcode": row["gcode_path"], "sha256": row["gcode_sha256"],
                                     "series_param": row["series_param"], "series_value": row["series_value"]})
                         for row in rows)

        # the rows go in with the files (one step): the log has the series if and only if -o has its files
        _write_all(out, [f"{n}{ext}" for n in names for ext in (".stl", ".gcode")], write,
                   log.pending_specimens(rows) if log is not None else None)
        for line in lines:
            print(line)
    finally:
        if log is not None:
            log.close()
    return 0


# --------------------------------------------------------------------------
# lab

def cmd_import(args) -> int:
    """Read and check an export, name its specimen, fit it, store it (one transaction) and print one
    JSON line. Everything that can fail runs before the commit: the line is made, but for the test
    id, beforehand, so a stored test is always reported as stored.

    ``--job`` takes only a job that printed the specimen whole (``LabLog.specimen``); ``--specimen``
    and ``--sha`` take any specimen, but where no print of its G-code finished the import says so in
    a note on standard error (the part tested may be an edited G-code's, or printed elsewhere): the
    test is stored, its job empty."""
    from .lab import n_points
    from .tensile import read_export, strain_source

    _text(args.specimen, "--specimen")
    _text(os.path.abspath(args.file), "FILE", "the lab log keeps the export's path as text: rename it (or its "
          "folder) in UTF-8")
    curve = read_export(args.file, args.format)              # every line checked before the log opens
    with _existing_log(args.db, write=True) as log:
        spec = log.specimen(label=args.specimen, job=args.job, sha=args.sha)
        log.refuse_duplicate(spec, curve)                     # before the fit: its message, not a fit's
        fit = None if args.no_fit else _fit(curve, spec, args)
        res = {"test": None, "specimen": spec["label"], "job": args.job, "format": curve.format,
               "points": n_points(curve), "strain_from": strain_source(curve),
               "modulus_mpa": round(float(fit.modulus_mpa), 6) if fit else None,
               "window_strain": [float(fit.strain_lo), float(fit.strain_hi)] if fit else None}
        json.dumps(res)                                       # (a value JSON cannot hold fails here)
        note = None
        if args.job is None and spec.get("gcode_sha256") and not log.whole_prints(spec):
            note = (f"foamslicer: note: no print of {spec['label']}'s G-code (SHA-256 {spec['gcode_sha256'][:12]}) "
                    f"that finished is on record in {log.path}; the test is stored with no job ('foamslicer "
                    "printer jobs' lists the prints; an edited G-code has another SHA-256)")
        res["test"] = log.import_test(spec, curve, fit, job=args.job)
    print(json.dumps(res))
    if note is not None:
        print(note, file=sys.stderr)
    return 0


def cmd_fit(args) -> int:
    from .tensile import strain_source

    _text(args.specimen, "--specimen")
    _text(args.series, "--series")
    with _existing_log(args.db, write=True) as log:
        if args.test is not None:
            t = log.conn.execute("SELECT * FROM lab_tests WHERE id=?", (args.test,)).fetchone()
            if t is None:
                raise UserError(f"no test {args.test} in the lab log {log.path}")
            tests = [dict(t)]
        elif args.specimen is not None:
            tests = log.tests(log.specimen(label=args.specimen)["id"])
        elif args.series is not None:
            specs = log.series_specimens(args.series)
            tests = [t for s in specs for t in log.tests(s["id"])]
        else:
            raise UserError("lab fit: name the tests with --test ID, --specimen LABEL or --series NAME")
        specs = {s["id"]: s for s in log.specimens()}
        curves = [(t["id"], log.curve(t), specs[t["specimen_id"]]) for t in tests]
        fits = [(tid, _fit(c, spec, args)) for tid, c, spec in curves]          # all, then write
        lines = [json.dumps({"test": tid, "method": f.method, "strain_from": strain_source(c),
                             "modulus_mpa": round(float(f.modulus_mpa), 6),
                             "window_strain": [float(f.strain_lo), float(f.strain_hi)], "r2": round(float(f.r2), 6)})
                 for (tid, c, _), (_, f) in zip(curves, fits)]    # made before the commit, printed after it
        log.add_fits(fits)
    for line in lines:
        print(line)
    return 0


def _num(v, nd=4):
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}g}"


def _graded(spec: dict) -> str:
    """The fields that grade a specimen's foam ('mu: linear x 0..75 mm: 0.4..0.8'; the foam's JSON
    keeps them as ``field NAME``), '; '-joined, '' for none: its nominal parameter is no value of
    the specimen then, whatever the swept one."""
    foam = json.loads(spec["foam"]) if spec.get("foam") else {}
    return "; ".join(f"{k[len('field '):]}: {v}" for k, v in sorted(foam.items()) if k.startswith("field "))


def cmd_report(args) -> int:
    """Write a series' report (two CSV tables, Markdown, two PNG plots) into the folder ``-o``: all
    five files or none. They are written in a temporary folder inside it and moved into place once
    all are complete; an output that is no folder, or a report file's name taken by a folder, is
    refused before anything is written."""
    from slicer.files import atomic_output

    from .labplots import curves_png, ratios_png

    _text(args.series, "SERIES")
    out = _out_folder(args.out)
    with _existing_log(args.db) as log:
        rep = log.series_report(args.series)
        curves = _report_curves(log, rep)
    name = _safe(args.series)
    param = next((r["specimen"]["series_param"] for r in rep["rows"] if r["specimen"]["series_param"]), None)
    graded = [_graded(r["specimen"]) for r in rep["rows"]]
    spec_cols = ["label", param or "series_value", "tests", "fitted", "modulus_mpa_mean", "modulus_mpa_sd", "ratio",
                 "predicted_mpa", "predicted_ratio"] + (["graded"] if any(graded) else [])
    spec_rows = [[r["specimen"]["label"], _num(r["specimen"]["series_value"], 6), len(r["tests"]), r["n"],
                  _num(r["mean"], 6),
                  _num(r["sd"], 4), _num(r["ratio"], 4), _num(r["predicted"], 6), _num(r["predicted_ratio"], 4)]
                 + ([g] if any(graded) else []) for r, g in zip(rep["rows"], graded)]
    # job: the print job the test was imported with (--job), empty for --specimen or --sha
    test_cols = ["test", "job", "label", "source", "format", "strain_from", "method", "strain_lo", "strain_hi",
                 "ext_lo_mm", "ext_hi_mm", "modulus_mpa", "r2"]
    test_rows = []
    for item in rep["tests"]:
        f = item["fit"] or {}
        job = item["test"].get("job_id")
        test_rows.append([item["test"]["id"], "" if job is None else job, item["specimen"]["label"],
                          os.path.basename(item["test"]["source_path"]),
                          item["test"]["format"], item["strain_from"], f.get("method", ""), _num(f.get("strain_lo")),
                          _num(f.get("strain_hi")), _num(f.get("ext_lo")), _num(f.get("ext_hi")),
                          _num(f.get("modulus_mpa"), 6), _num(f.get("r2"), 6)])
    tables = {}
    for fname, cols, rows in ((f"{name}-specimens.csv", spec_cols, spec_rows), (f"{name}-tests.csv", test_cols, test_rows)):
        fh = io.StringIO(newline="")
        w = csv.writer(fh)
        w.writerow(cols)
        w.writerows(rows)
        tables[fname] = fh.getvalue()
    md = io.StringIO()
    md.write(f"# Series {args.series}\n\n")
    s0 = rep["rows"][0]["specimen"]
    md.write(f"{s0['kind']}, gauge length {s0['gauge_length_mm']:g} mm, cross-section {s0['area_mm2']:g} mm²"
             f"{', swept ' + param if param else ''}"
             f"{', graded: ' + ' / '.join(dict.fromkeys(g for g in graded if g)) if any(graded) else ''}. Ratio: each specimen's mean modulus over the series mean "
             "(seed 000 Fig. 23, seed 002 Fig. 16).\n\n")
    for cols, rows in ((spec_cols, spec_rows), (test_cols, test_rows)):
        md.write("| " + " | ".join(cols) + " |\n| " + " | ".join("---" for _ in cols) + " |\n")
        for r in rows:
            md.write("| " + " | ".join(str(v) for v in r) + " |\n")
        md.write("\n")
    if all(r["predicted"] is None for r in rep["rows"]):
        md.write("No predictions: no foam has a material model yet (lab_predictions rows are NULL).\n\n")
    md.write(f"![curves]({name}-curves.png)\n\n![ratios]({name}-ratios.png)\n")
    tables[f"{name}.md"] = md.getvalue()
    measured = [(r["ratio"], r["ratio"] * r["sd"] / r["mean"] if r["mean"] and r["sd"] is not None else None)
                if r["ratio"] is not None else None for r in rep["rows"]]

    def write(stage: Path) -> None:
        for fname, text in tables.items():
            with atomic_output(stage / fname, newline="") as fh:
                fh.write(text)
        curves_png(stage / f"{name}-curves.png", f"{args.series}: stress-strain", curves)
        ratios_png(stage / f"{name}-ratios.png", f"{args.series}: relative stiffness",
                   [r["specimen"]["short_label"] + (f"\n{param}={_num(r['specimen']['series_value'], 6)}" if param
                                                      and r["specimen"]["series_value"] is not None else "")
                    for r in rep["rows"]], measured,
                   [r["predicted_ratio"] for r in rep["rows"]])

    _write_all(out, [*tables, f"{name}-curves.png", f"{name}-ratios.png"], write)
    print(json.dumps({"series": args.series, "specimens": len(rep["rows"]), "tests": len(rep["tests"]),
                      "out": str(out)}))
    return 0


def _write_all(out: Path, names: list[str], write, pending=None) -> None:
    """Write the files ``names`` into the folder ``out`` (made if missing), all or none: ``write(stage)``
    writes them into a temporary folder inside ``out``, and only once it has written them all are
    they moved over the old ones (each old one kept until the end, to be put back where a later step
    fails). A name taken by a folder or too long, a folder that cannot be made or written in, or a
    failure while writing (``atomic_output``'s full disk, named in ``out``, not in the temporary folder) is
    a one-line error that leaves ``out`` as it was.

    ``pending`` (:class:`printer.lab.PendingSpecimens`): rows that go into the lab log in the same step.
    Its transaction begins once the files are written (waiting for another program that holds the
    log, before any file is moved in) and commits once they are in: a log that stays held, a move
    or a commit that fails leaves neither the files in ``out`` nor the rows in the log."""
    import shutil
    import tempfile

    from slicer.interrupts import ctrl_c_held

    long = [n for n in names if len(os.fsencode(n)) > NAME_MAX]
    if long:
        raise UserError(f"-o {out}: the file name {long[0][:20]}... has {len(os.fsencode(long[0]))} bytes, more "
                        f"than the {NAME_MAX} a file name may have")
    taken = [n for n in names if (out / n).is_dir()]
    if taken:
        raise UserError(f"-o {out}: {out / taken[0]} is a folder, where a file is to be written "
                        "(remove it or choose another output folder)")
    created = _make_out_folder(out)
    try:
        stage = Path(tempfile.mkdtemp(prefix=".foamslicer-", suffix=".part", dir=out))
    except OSError as exc:
        _remove_folders(created)
        raise UserError(f"-o {out}: cannot write in the folder ({exc.strerror or exc}); "
                        "choose another output folder") from None
    moved: list[tuple[str, Path | None]] = []
    done = False
    try:
        try:
            write(stage)            # (atomic_output gives each file the modes of any new file)
        except UserError as exc:
            raise _named_in(exc, stage, out) from None
        if pending is not None:
            pending.begin()         # the write lock (another program's waited for) and the rows
        with ctrl_c_held():         # renames and a commit, moments: a Ctrl-C waits for their end
            try:
                _move_in(stage, out, names, moved)
            except OSError as exc:
                raise _move_failed(exc, out) from None
            if pending is not None:
                pending.commit()
            done = True
    except BaseException:
        with ctrl_c_held():         # (the clean-up, not cut short by another Ctrl-C)
            if pending is not None:
                pending.rollback()
                done = pending.committed()    # (a signal may come just after the commit)
            if not done:
                _move_back(out, moved)
            shutil.rmtree(stage, ignore_errors=True)
            _remove_folders(created)
        raise
    shutil.rmtree(stage, ignore_errors=True)


def _named_in(exc: UserError, stage: Path, out: Path) -> UserError:
    """``exc`` with the temporary folder's path in its message as ``out``, the folder the user named."""
    msg = str(exc)
    for p in sorted({str(stage), os.path.abspath(stage)}, key=len, reverse=True):
        msg = msg.replace(p, str(out))
    if msg == str(exc):
        return exc
    named = copy.copy(exc)
    named.args = (msg,)
    return named


def _move_in(stage: Path, out: Path, names: list[str], moved: list) -> None:
    """Move the staged files ``names`` into ``out``, each over any old one, which is kept in the stage
    (a hard link, or a copy where the file system has none) for :func:`_move_back`; ``moved`` gets
    (name, the old one kept or None) as each goes in."""
    import shutil

    keep = stage / ".foamslicer-old"
    for n in names:
        old = None
        if os.path.lexists(out / n):
            keep.mkdir(exist_ok=True)
            old = keep / n
            try:
                os.link(out / n, old, follow_symlinks=False)
            except (OSError, NotImplementedError):      # (FAT, some network file systems)
                shutil.copy2(out / n, old, follow_symlinks=False)
        moved.append((n, old))
        os.replace(stage / n, out / n)


def _move_back(out: Path, moved: list) -> None:
    """Undo :func:`_move_in`: the old files back in place, the new ones that replaced none removed."""
    for n, old in reversed(moved):
        try:
            if old is not None:
                os.replace(old, out / n)
            else:
                os.unlink(out / n)
        except OSError:
            pass


def _move_failed(exc: OSError, out: Path) -> UserError:
    from slicer.errors import OutputFailed

    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return OutputFailed(f"-o {out}: {exc.strerror} while moving the files in; nothing was written (free some "
                            "space, or choose another output folder)")
    return UserError(f"-o {out}: cannot move the files in ({exc.strerror or exc}); nothing was written; "
                     "choose another output folder")


def _report_curves(log, rep: dict) -> list[dict]:
    """The curves of a series report, all in stress (MPa) on strain (mm/mm) as the fit sees them
    (``tensile._strain_stress``: the specimen's gauge length and cross-section turn extension and
    load into strain and stress), whatever columns each export had; sets each test item's
    ``strain_from``."""
    from .tensile import _strain_stress, strain_source

    curves = []
    for item in rep["tests"]:
        c = log.curve(item["test"])
        item["strain_from"] = strain_source(c)
        strain, stress, _ = _strain_stress(c, item["specimen"]["gauge_length_mm"], item["specimen"]["area_mm2"])
        curves.append({"label": f"{item['specimen']['short_label']} #{item['test']['id']}", "x": strain,
                       "y": stress, "window": _window_indices(strain, item["fit"])})
    return curves


def _window_indices(strain, fit: dict | None):
    """Sample indices of a stored fit's window (for marking it in the plot); None without a fit."""
    import numpy as np

    if fit is None:
        return None
    idx = np.nonzero((strain >= fit["strain_lo"] - 1e-12) & (strain <= fit["strain_hi"] + 1e-12))[0]
    return (int(idx[0]), int(idx[-1])) if len(idx) > 1 else None


def cmd_delete(args) -> int:
    """Remove tests and their fits; print one JSON line per test removed (after the commit)."""
    with _existing_log(args.db, write=True) as log:
        removed = log.delete_tests(args.tests)
    for r in removed:
        print(json.dumps(r))
    return 0


def cmd_specimens(args) -> int:
    _text(args.series, "--series")
    with _existing_log(args.db) as log:
        specs = log.specimens() if args.series is None else log.series_specimens(args.series)
        for s in specs:
            n = len(log.tests(s["id"]))
            swept = f"{s['series_param']}={_num(s['series_value'], 6)}" if s["series_param"] else "-"
            print(f"{s['label']}\t{s['kind']}\t{swept}\t{n} tests\t{(s['gcode_sha256'] or '')[:12]}\t"
                  f"{_graded(s) or '-'}")
    return 0


#: ``lab export``'s CSV columns before the foam's (``LabLog.export_rows``' keys, ``foam`` aside)
EXPORT_COLUMNS = ("test", "job", "specimen", "series", "kind", "test_mode", "series_param", "series_value",
                  "gauge_length_mm", "width_mm", "thickness_mm", "area_mm2", "modulus_mpa", "method", "strain_lo",
                  "strain_hi", "ext_lo_mm", "ext_hi_mm", "r2", "fits", "strain_from", "n_points", "format", "source",
                  "source_sha256", "gcode_sha256", "imported_at")


def _export_value(v):
    """A value of ``lab export``: a float NaN or infinity (which JSON cannot hold) as None."""
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _export_cell(v) -> str:
    """A CSV cell of ``lab export``: empty for None, text as it is, a number or a flag as JSON writes it
    (a float's shortest exact form: the figures as stored, not rounded as the report rounds them)."""
    v = _export_value(v)
    return "" if v is None else v if isinstance(v, str) else json.dumps(v)


def cmd_export(args) -> int:
    """Every test of the log (or of ``--series``), joined with its specimen, foam and latest fit, into
    one CSV table (one row per test; the foam's parameters and fields one column each, ``foam_KEY``)
    or with ``--json`` one JSON array (the foam as its stored object): the table a paper needs,
    where ``lab report`` gives one series without the foam's parameters. The file is written whole
    or not at all (``atomic_output``: a temporary file beside it, renamed once complete); its name
    and folder are checked before the log is read."""
    from slicer.files import atomic_output, output_folder, output_named

    _text(args.series, "--series")
    suffix = ".json" if args.json else ".csv"
    output_named(args.out, (suffix,), "--json writes a JSON array" if args.json else
                 "the export is a CSV table (--json for JSON)", "-o")
    output_folder(args.out)
    with _existing_log(args.db) as log:
        if os.path.exists(args.out) and os.path.samefile(args.out, log.path):
            raise UserError(f"-o {args.out} is the lab log itself: writing the export there would replace it; "
                            "choose another output path")
        rows = log.export_rows(args.series)
    if args.json:
        text = json.dumps([{k: (_export_value(v) if k != "foam" else v) for k, v in r.items()} for r in rows],
                          indent=1, allow_nan=False) + "\n"
    else:
        foam_keys = sorted({k for r in rows for k in (r["foam"] or {})}, key=lambda k: (k != "foam", k))
        fh = io.StringIO(newline="")
        w = csv.writer(fh)
        w.writerow([*EXPORT_COLUMNS, *("foam" if k == "foam" else f"foam_{k}" for k in foam_keys)])
        for r in rows:
            w.writerow([_export_cell(r[c]) for c in EXPORT_COLUMNS]
                       + [_export_cell((r["foam"] or {}).get(k)) for k in foam_keys])
        text = fh.getvalue()
    with atomic_output(args.out, "w", newline="", encoding="utf-8") as out:
        out.write(text)
    print(json.dumps({"tests": len(rows), "out": str(args.out)}))
    return 0


def add_commands(sub) -> None:
    """Add ``specimen`` and ``lab`` to the main CLI's subparsers."""
    from slicer import specimens
    from slicer.cli import add_foam_options

    sp = sub.add_parser("specimen", help="STL and G-code of foam-filled test specimens (dog-bones, sheets, cubes)",
                        description="Write test specimens filled with a foam, one per value of a swept parameter.")
    sp.add_argument("kind", choices=list(specimens.KINDS), help="specimen kind")
    sp.add_argument("-o", "--out", required=True, help="output folder")
    sp.add_argument("--series", metavar="PARAM=V1:V2:N", help="sweep foam parameter PARAM over N values")
    sp.add_argument("--name", help="series name (default KIND-PARAM, or KIND)")
    sp.add_argument("--thickness", type=float, help="thickness, mm (default: the standard's)")
    sp.add_argument("--layer-height", type=float, default=0.2, metavar="MM")
    sp.add_argument("--perimeters", type=int, default=2)
    sp.add_argument("--top-layers", type=int, default=2)
    sp.add_argument("--bottom-layers", type=int, default=2)
    sp.add_argument("--skirt-loops", type=int, default=1)
    sp.add_argument("--infill-anchor-max", type=float, default=0.0, metavar="MM",
                    help="join the foam's ends along the perimeter where the way is at most MM, as "
                         "`foamslicer slice` does (0, the default: never; how much a join adds depends on "
                         "where the cells meet the perimeter, so it would vary along a series)")
    sp.add_argument("--no-engrave", action="store_true", help="no label on the grip")
    sp.add_argument("--db", type=db_option, help=_db_help())
    sp.add_argument("--no-log", action="store_true", help="do not register the specimens in the lab log")
    sp.add_argument("--threads", type=int, metavar="N",
                    help="worker processes planning each specimen's layers (default: one per core, at most 8; "
                         "1: all in this process); the G-code is the same for any N")
    sp.add_argument("--quiet", "-q", action="store_true")
    add_foam_options(sp)
    sp.set_defaults(func=cmd_specimen)

    lab = sub.add_parser("lab", help="tensile-test lab log: import exports, fit moduli, report series")
    lsub = lab.add_subparsers(dest="lab_command", metavar="{import,fit,report,specimens,delete,export}")
    lsub.required = True
    im = lsub.add_parser("import", help="import a test-machine CSV export for a specimen")
    im.add_argument("file")
    who = im.add_mutually_exclusive_group(required=True)
    who.add_argument("--specimen", metavar="LABEL", help="SERIES/S3, or S3 if unique")
    who.add_argument("--job", type=row_id, metavar="ID", help="print job id of the job log")
    who.add_argument("--sha", metavar="SHA256", help="the specimen G-code's SHA-256 (or 8+ first digits)")
    from .tensile import FORMATS

    im.add_argument("--format", choices=FORMATS, default="auto")
    im.add_argument("--no-fit", action="store_true", help="store without fitting")
    _fit_args(im)
    im.add_argument("--db", type=db_option, help=_db_help())
    im.set_defaults(func=cmd_import)

    ft = lsub.add_parser("fit", help="fit stored tests again")
    g = ft.add_mutually_exclusive_group(required=True)
    g.add_argument("--test", type=row_id, metavar="ID")
    g.add_argument("--specimen", metavar="LABEL")
    g.add_argument("--series", metavar="NAME")
    _fit_args(ft)
    ft.add_argument("--db", type=db_option, help=_db_help())
    ft.set_defaults(func=cmd_fit)

    rp = lsub.add_parser("report", help="CSV, Markdown and PNG report of a series")
    rp.add_argument("series")
    rp.add_argument("-o", "--out", required=True, help="output folder")
    rp.add_argument("--db", type=db_option, help=_db_help())
    rp.set_defaults(func=cmd_report)

    ls = lsub.add_parser("specimens", help="list the specimens of the lab log")
    ls.add_argument("--series")
    ls.add_argument("--db", type=db_option, help=_db_help())
    ls.set_defaults(func=cmd_specimens)

    dl = lsub.add_parser("delete", help="remove tests (and their fits) from the lab log, e.g. one imported "
                                        "onto the wrong specimen")
    dl.add_argument("tests", type=row_id, nargs="+", metavar="TEST", help="test id (the report's tests.csv lists them)")
    dl.add_argument("--db", type=db_option, help=_db_help())
    dl.set_defaults(func=cmd_delete)

    ex = lsub.add_parser("export", help="every test with its specimen, foam and fit: one CSV (or JSON) file",
                         description="Write every test of the lab log, one row each, with its print job, specimen, "
                                     "foam parameters and fields, and latest fit, for a paper's tables.")
    ex.add_argument("-o", "--out", required=True, metavar="FILE", help="FILE.csv (with --json, FILE.json)")
    ex.add_argument("--json", action="store_true", help="a JSON array (the foam as its stored object), not CSV")
    ex.add_argument("--series", metavar="NAME", help="only this series' tests")
    ex.add_argument("--db", type=db_option, help=_db_help())
    ex.set_defaults(func=cmd_export)
