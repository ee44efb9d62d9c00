"""``foamslicer foam minima|mesh|sections``: 3D k-nearest foams for processes other than FFF (seed 003 §6-7),
and the layer-to-layer support warning of ``foam paths`` for 2D foams whose fields vary with z (issue 4).

* ``foam minima``: nodes of a 3D foam with no beam going down (§7's unsupported local minima, 0.57% of the
  nodes in the paper) and, with ``--theta-star``, with none going down at least that steeply; ``--trim``.
* ``foam mesh``: the beams of ``--radius`` as a watertight STL, in the box or inside ``--model``.
* ``foam sections``: per height, the beams' cross-section as GeoJSON polygons and a PNG mask per layer.
* ``foam connectivity`` of a 3D foam runs the slab sweep (``KNearestFoam.connectivity_sweep``) over the box.

Registered by :func:`add_commands` from ``slicer.cli.build_parser``.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import re
import shutil
import sys
import tempfile

import numpy as np

from .cli import add_foam_options, checked_foam, cmd_foam_paths, foam_from_args, parse_z
from .errors import OutputFailed, UserError
from .files import replacement_mode

SLAB_MM = 10.0          # sections: layers are computed in slabs of this height (bounded memory)


def _knearest3d(args):
    """(foam, 3D box, heights) for a 3D k-nearest foam from the options."""
    foam, box, zs = checked_foam(args)
    if not hasattr(foam, "minima"):
        raise UserError(f"foam {args.foam_command}: the {foam.name} foam has no beams (use --foam knearest "
                        "--foam-param dim=3)")
    if foam.settings.dim != 3:
        raise UserError(f"foam {args.foam_command}: needs a 3D foam (--foam-param dim=3); a 2D k-nearest foam is "
                        "extruded vertically for FFF (foam paths)")
    return foam, (box[0], box[1], min(zs), box[2], box[3], max(zs)), zs


def _theta_star(args, foam) -> float:
    """theta* for minima: the overhang limit when one is asked for (--theta-star, a foam parameter or a
    profile), else 0 (any descent supports: §7's local minima)."""
    asked = (args.fp_theta_star is not None or args.printer or args.material
             or any(kv.replace("-", "_").startswith("theta_star=") for kv in args.foam_param))
    return float(foam.settings.theta_star) if asked else 0.0


def _radius(args) -> float:
    r = args.radius
    if not (math.isfinite(r) and 0 < r <= 50):
        raise UserError(f"--radius {r:g}: the beam radius must be a length in mm, 0 < radius <= 50")
    return r


def _model(args):
    if not args.model:
        return None
    from . import mesh as mesh_mod

    return mesh_mod.repair(mesh_mod.load_mesh(args.model))


def cmd_foam_minima(args) -> int:
    foam, box3, _ = _knearest3d(args)
    if not box3[5] > box3[2]:
        raise UserError("foam minima: give a height range, e.g. --z 0,20 (the box's bottom and top)")
    rep = foam.minima(box3, theta_star=_theta_star(args, foam), trim=args.trim)
    print(json.dumps({"box": list(box3), **rep.summary()}))
    return 0


def cmd_foam_mesh(args) -> int:
    from . import mesh as mesh_mod
    from .beams import beams_mesh
    from .files import output_named

    output_named(args.out, (".stl",), "the mesh is written as binary STL")
    r = _radius(args)
    foam, box3, _ = _knearest3d(args)
    if not box3[5] > box3[2]:
        raise UserError("foam mesh: give a height range, e.g. --z 0,20 (the box's bottom and top)")
    model = _model(args)
    e = foam.beams(box3, pad=r, trim=args.trim, theta_star=_theta_star(args, foam))
    m = beams_mesh(e.a, e.b, r, box3, step=args.step, model=model)
    if not len(m.faces):
        raise UserError("foam mesh: no beam lies inside the box (a larger box or radius?)")
    mesh_mod.write_stl(args.out, m)
    if not args.quiet:
        print(f"wrote {args.out}: {len(e)} beams of radius {r:g} mm, {len(m.faces)} triangles, "
              f"{m.volume():.1f} mm^3", file=sys.stderr)
    return 0


def cmd_foam_sections(args) -> int:
    """``foam sections``: the layers written in a folder beside ``-o`` that replaces it at the end (all or
    nothing: an interrupted run leaves the old folder as it was, a run of fewer layers no stale ones)."""
    import shapely

    from . import __version__
    from .beams import section_png, sections
    from .files import atomic_output
    from .layers import cross_section

    r = _radius(args)
    if not (math.isfinite(args.px_per_mm) and 0 < args.px_per_mm <= 1000):
        raise UserError(f"--px-per-mm {args.px_per_mm:g}: pixels per mm must be in (0, 1000]")
    folder = _sections_folder(args.out)
    foam, box3, zs = _knearest3d(args)
    model = _model(args)
    box2 = (box3[0], box3[1], box3[3], box3[4])
    square = shapely.box(*box2)
    ts = _theta_star(args, foam)
    whole = foam.beams(box3, pad=r, trim=args.trim, theta_star=ts) if args.trim != "none" else None
    feats, slab, slab_edges = [], None, None
    with _folder_swapped_in(folder, args.out) as stage:
        for i, z in enumerate(zs):
            if whole is not None:
                e = whole
            else:
                s0 = box3[2] + math.floor((z - box3[2]) / SLAB_MM) * SLAB_MM
                if slab != s0:
                    slab = s0
                    slab_edges = foam.beams((box3[0], box3[1], max(s0, box3[2]), box3[3], box3[4],
                                             min(s0 + SLAB_MM, box3[5])), pad=r)
                e = slab_edges
            clip = square if model is None else shapely.intersection(square, cross_section(model, z))
            geom = sections(e.a, e.b, r, z, clip=clip)
            section_png(os.path.join(stage, f"layer_{i:04d}.png"), geom, box2, args.px_per_mm)
            feats.append({"type": "Feature", "properties": {"layer": i, "z": z, "area_mm2": round(geom.area, 4)},
                          "geometry": json.loads(shapely.to_geojson(shapely.set_precision(geom, 1e-4)))})
        head = {"version": __version__, **foam.describe(), "radius": r, "box": list(box3),
                "px_per_mm": args.px_per_mm, "trim": args.trim}
        with atomic_output(os.path.join(stage, "sections.geojson")) as fh:
            json.dump({"type": "FeatureCollection", "foamslicer": head, "features": feats}, fh)
    if not args.quiet:
        print(f"wrote {args.out}: {len(zs)} layers (sections.geojson, layer_0000.png ..)", file=sys.stderr)
    return 0


# The files ``foam sections`` writes: a folder holding only these is one it may replace.
_SECTION_FILES = re.compile(r"layer_\d{4,}\.png|sections\.geojson")


def _sections_folder(out: str) -> str:
    """The folder ``foam sections -o OUT`` replaces (a symbolic link followed), checked before any work: an empty
    name, a file, a missing parent folder, or a folder holding anything but an earlier run's layers and
    sections.geojson (the user's files, which the swap would delete) is a one-line UserError."""
    if not out.strip():
        raise UserError("-o/--out is empty: name the folder to write the sections in (e.g. -o foam-sections)")
    folder = os.path.realpath(out)
    parent = os.path.dirname(folder)
    if not os.path.isdir(parent):
        raise UserError(f"--out {out}: folder {parent} does not exist (create it or choose another output folder)")
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise UserError(f"--out {out}: is a file, not a folder")
    if os.path.isdir(folder):
        try:
            foreign = sorted(e.name for e in os.scandir(folder)
                             if not (_SECTION_FILES.fullmatch(e.name) and e.is_file(follow_symlinks=False)))
        except OSError as exc:
            raise UserError(f"--out {out}: cannot read the folder ({exc.strerror or exc}); "
                            "choose another output folder") from None
        if foreign:
            more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
            raise UserError(f"--out {out}: the folder holds {foreign[0]}{more}, which foam sections did not "
                            "write; the sections replace the whole folder: choose a new or empty folder")
    return folder


@contextlib.contextmanager
def _folder_swapped_in(folder: str, name: str | None = None):
    """A temporary folder beside ``folder`` to write into (``lab report`` stages its files the same way,
    printer/labcli.py ``_write_all``); when the block succeeds it takes ``folder``'s place and the old one
    is removed, else it is removed and ``folder`` is left as it was.  A disk that fills up is one line
    that names the file as it would be in ``name`` (the output folder as the user gave it), not in the
    temporary folder, which is gone by then."""
    parent = os.path.dirname(folder)
    try:
        stage = tempfile.mkdtemp(prefix=".foamslicer-", suffix=".part", dir=parent)
    except OSError as exc:
        raise UserError(f"--out {folder}: cannot write in {parent} ({exc.strerror or exc}); "
                        "choose another output folder") from None
    try:
        try:
            yield stage
        except OutputFailed as exc:                # (files.atomic_output's line names the file in the stage)
            raise OutputFailed(str(exc).replace(stage, name or folder, 1)) from None
        mode = replacement_mode(folder)            # the old folder's; for a new one a new file's, searchable where readable
        os.chmod(stage, mode if os.path.isdir(folder) else mode | (mode & 0o444) >> 2)
        if not os.path.isdir(folder):
            os.rename(stage, folder)
            return
        old = tempfile.mkdtemp(prefix=".foamslicer-", suffix=".old", dir=parent)
        try:
            os.rename(folder, old)                  # (over the empty folder mkdtemp made)
            os.rename(stage, folder)
        except BaseException:
            if not os.path.lexists(folder):
                os.rename(old, folder)              # the old folder back, as it was
            raise
        finally:
            if os.path.lexists(folder):
                shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def layer_support_warning(args, foam, zs) -> str | None:
    """The warning line for ``foam paths`` when a 2D k-nearest foam's consecutive layers (as written to
    ``args.out``) leave beams not within layer height / tan(theta*) of the layer below; None when all stand."""
    from .knearest import unsupported_beams

    ts = float(foam.settings.theta_star)
    if ts <= 0 or len(zs) < 2:
        return None
    with open(args.out, encoding="utf-8") as fh:
        layers = [(f["properties"]["z"], [np.asarray(c, dtype=np.float64) for c in f["geometry"]["coordinates"]])
                  for f in json.load(fh)["features"]]
    bad, total, worst = 0, 0, None
    for (z0, lower), (z1, upper) in itertools.pairwise(layers):
        rep = unsupported_beams(lower, upper, (z1 - z0) / math.tan(math.radians(ts)))
        n = len(rep.unsupported)
        total += 1
        if n:
            bad += 1
            if worst is None or n / rep.beams > worst[1]:
                worst = (z1, n / rep.beams, n)
    if not bad:
        return None
    return (f"foamslicer: warning: {bad} of {total} layers have beams unsupported by the layer below beyond "
            f"theta* = {ts:g} deg (layer height / tan theta*); worst z={worst[0]:g}: {worst[2]} beams "
            f"({100 * worst[1]:.0f}%): field(s) {', '.join(sorted(foam.fields))} vary with z too fast")


def cmd_foam_paths_checked(args) -> int:
    """``foam paths``, then, for a 2D k-nearest foam with fields, the layer-to-layer support check."""
    rc = cmd_foam_paths(args)
    foam = foam_from_args(args)
    if (getattr(foam, "name", "") == "knearest" and foam.settings.dim == 2 and foam.fields and not args.quiet
            and os.path.isfile(args.out)):        # (the check reads the file back: not /dev/stdout, a pipe)
        line = layer_support_warning(args, foam, parse_z(args.z))
        if line:
            print(line, file=sys.stderr)
    return rc


def cmd_foam_connectivity_swept(args) -> int:
    """``foam connectivity``; a 3D k-nearest foam is checked by the sweep of slabs (seed 003 §4.1), one line for
    the box between the lowest and highest --z (a single height, a box of no height, is refused)."""
    from .cli import cmd_foam_connectivity

    foam, box, zs = checked_foam(args)
    if not (hasattr(foam, "connectivity_sweep") and foam.settings.dim == 3):
        return cmd_foam_connectivity(args)
    if not max(zs) > min(zs):
        raise UserError("foam connectivity: give a height range, e.g. --z 0,20 (the box's bottom and top); "
                        "a 3D foam's beams are checked in the box between them")
    rep = foam.connectivity_sweep((box[0], box[1], min(zs), box[2], box[3], max(zs)))
    print(json.dumps({"z": [min(zs), max(zs)], "components": rep.components, "detached": len(rep.detached),
                      "detached_beams": rep.detached_beams, "beams": rep.beams}))
    if rep.detached and not args.quiet:
        print(f"foamslicer: warning: {len(rep.detached)} components not attached to the box's boundary",
              file=sys.stderr)
    return 0


def add_commands(fsub) -> None:
    """Register ``foam minima|mesh|sections`` on the ``foam`` subparsers, the support check of ``foam paths``
    and the 3D sweep of ``foam connectivity``."""
    if "paths" in fsub.choices:
        fsub.choices["paths"].set_defaults(func=cmd_foam_paths_checked)
    if "connectivity" in fsub.choices:
        fsub.choices["connectivity"].set_defaults(func=cmd_foam_connectivity_swept)
    specs = (
        ("minima", cmd_foam_minima, ("3D graph foams: nodes with no beam going down (seed 003 §7), counted and "
                                     "trimmed"), None),
        ("mesh", cmd_foam_mesh, "3D graph foams: beams of a radius as a watertight STL, in a box or a model",
         "foam-beams.stl"),
        ("sections", cmd_foam_sections, ("3D graph foams: per-layer cross-sections of the beams (GeoJSON and PNG "
                                         "masks, for SLA/DLP)"), "foam-sections"))
    for name, func, helptext, out_default in specs:
        sp = fsub.add_parser(name, help=helptext, description=helptext)
        add_foam_options(sp)
        sp.add_argument("--box", default="0,0,20,20", help="x0,y0,x1,y1 in mm (default 0,0,20,20)")
        sp.add_argument("--z", default="0,20" if name != "sections" else "0.05:20:0.05",
                        help="mm: the box's bottom and top (Z0,Z1)" if name != "sections" else
                        "layer heights, mm: Z, Z1,Z2,..., or START:STOP:STEP (the box spans them)")
        sp.add_argument("--trim", default="none", choices=("none", "once", "iterate"),
                        help="drop the unsupported minima's beams: once, or until none is left (default none)")
        if name != "minima":
            sp.add_argument("--radius", type=float, default=0.25, help="beam radius, mm (default 0.25)")
            sp.add_argument("--model", help="STL/OBJ: keep the foam inside this model (its coordinates)")
            sp.add_argument("--out", "-o", default=out_default,
                            help=f"output {'file' if name == 'mesh' else 'folder'} (default {out_default})")
        if name == "mesh":
            sp.add_argument("--step", type=float, default=None,
                            help="distance grid step, mm (default radius / 3)")
        if name == "sections":
            sp.add_argument("--px-per-mm", type=float, default=20.0, help="PNG pixels per mm (default 20)")
        sp.add_argument("--quiet", "-q", action="store_true", help="no summary")
        sp.set_defaults(func=func)
