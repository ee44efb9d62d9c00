"""The ``foamslicer`` command line.

``foamslicer foam paths|preview|check`` write foam without any mesh;
``foamslicer devices`` lists OpenCL devices; ``foamslicer print`` and
``foamslicer printer ...`` (from ``printer.cli``) stream G-code to Marlin.  A user's mistake prints one
line and exits with code 2 (DESIGN.md, "Errors").
"""

from __future__ import annotations

import argparse
import codecs
import contextlib
import errno
import json
import math
import os
import signal
import sys

from . import __version__
from .errors import UserError
from .files import (
    atomic_output,
    name_fits,
    name_too_long,
    output_named,
    refuse_overwriting_inputs,
)


class _Parser(argparse.ArgumentParser):
    def error(self, message):          # one line, exit code 2
        raise UserError(f"{self.prog}: {message} (see --help)")


def _floats(text: str, n, what: str) -> list[float]:
    """The comma-separated numbers of ``text``, as many as one of ``n`` (a tuple of counts, or a
    ``range``), all finite."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"{what} '{text}' is not a list of numbers") from None
    if len(vals) not in n or not all(math.isfinite(v) for v in vals):
        counts = f"{n.start} to {n.stop - 1}" if isinstance(n, range) else " or ".join(map(str, n))
        raise UserError(f"{what} '{text}' needs {counts} finite numbers separated by commas")
    return vals


def parse_box(text: str) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = _floats(text, (4,), "--box")
    if not (x0 < x1 and y0 < y1):
        raise UserError(f"--box {text}: empty box (give x0,y0,x1,y1 with x0 < x1 and y0 < y1)")
    return x0, y0, x1, y1


def parse_z(text: str) -> list[float]:
    """'10' -> [10]; '0.2:20:0.2' -> 0.2, 0.4, ... 20 (inclusive); '1,2,5' -> that list."""
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise UserError(f"--z {text}: use START:STOP:STEP, e.g. 0.2:20:0.2")
        try:
            a, b, step = (float(v) for v in parts)
        except ValueError:
            a = b = step = math.nan
        if not all(math.isfinite(v) for v in (a, b, step)):
            raise UserError(f"--z {text}: START:STOP:STEP are finite numbers, e.g. 0.2:20:0.2")
        if step <= 0 or b < a:
            raise UserError(f"--z {text}: needs STEP > 0 and STOP >= START")
        span = (b - a) / step               # inf where b - a is over 1e308
        n = math.floor(span + 1e-9) + 1 if span < 1e9 else math.inf
        if n > 100000:
            many = n if n < math.inf else f"about {span + 1:.3g}" if math.isfinite(span) else "over 1e+308"
            raise UserError(f"--z {text}: {many} layers is too many (at most 100000)")
        return [round(a + i * step, 6) for i in range(n)]
    return _floats(text, range(1, 100001), "--z")


def _as_given(v: float) -> str:
    """``v`` as short as ``:g`` writes it, or every digit where that would round it (1.0000001 is not 1)."""
    short = f"{v:g}"
    return short if float(short) == v else repr(v)


def _key_values(items: list[str], what: str) -> dict[str, str]:
    out = {}
    for item in items or []:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise UserError(f"{what} '{item}': use NAME=VALUE")
        out[key.strip()] = val.strip()
    return out


def add_foam_options(p: argparse.ArgumentParser) -> None:
    """The options that describe a foam (shared by every command that makes one)."""
    g = p.add_argument_group("foam")
    g.add_argument("--foam", default="cone", help="foam kind: cone (seed 002, default) or knearest (seed 003); "
                                                  "slice also takes none (rectilinear infill)")
    g.add_argument("--k", dest="fp_k", metavar="K", help="cone: side facets, >= 3 (default 8); knearest: "
                                                    "neighbours per node, 2..32 (default 6)")
    g.add_argument("--theta", dest="fp_theta", metavar="DEG",
                   help="cone slope theta, degrees (default 45, or theta* where that is steeper)")
    g.add_argument("--mu", dest="fp_mu", metavar="MU", help="cone mu in [1e-9, 1) (default 0.6)")
    g.add_argument("--sigma", dest="fp_sigma", metavar="S", help="anisotropy sigma in (0, 1] (default 1; below about 0.03 its search would not fit in memory)")
    g.add_argument("--zeta", dest="fp_zeta", metavar="DEG", help="anisotropy direction zeta, degrees (default 0)")
    g.add_argument("--density", dest="fp_density", metavar="D",
                   help="site density 0..1: 0 one site per cell, 1 the finest level (default 0)")
    g.add_argument("--theta-star", dest="fp_theta_star", metavar="DEG",
                   help="printer's overhang limit theta*, degrees (default 45)")
    g.add_argument("--printer", metavar="PROFILE", help="printer profile (name under profiles/printers or a path):"
                                                       " its min_wall_slope is theta* unless --theta-star is given")
    g.add_argument("--material", metavar="PROFILE", help="material profile (profiles/materials); the stricter"
                                                         " min_wall_slope of printer and material wins")
    g.add_argument("--cell", dest="fp_cell", metavar="MM", help="coarse site cell, mm (default 2; slice and postprocess "
                                                                "choose it for the infill density)")
    g.add_argument("--levels", dest="fp_levels", metavar="N", help="density subdivision levels 0..4 (default 3;"
                                                                    " the k-nearest foam's 2)")
    g.add_argument("--seed", dest="fp_seed", metavar="N", help="random seed of the site jitter (default 0)")
    g.add_argument("--label", dest="fp_label", metavar="MM", help="label square size, mm (default 0.05)")
    g.add_argument("--foam-param", action="append", metavar="NAME=VALUE", default=[],
                   help="any foam parameter by name (repeatable; one also given as its own option with another value is refused)")
    g.add_argument("--fields", metavar="FILE", help="TOML file of parameter fields (docs/fields.md)")
    g.add_argument("--field", action="append", metavar="SPEC", default=[],
                   help="one field, e.g. mu=0.6 or 'mu=linear from=0,0,0 to=0,0,30 values=0.4,0.8' (repeatable)")
    g.add_argument("--device", help="OpenCL device: cpu (default), gpu, P:D, or part of its name "
                                    "(env FOAMSLICER_DEVICE)")


def default_theta(theta_star) -> float | None:
    """The cone slope when none is given, for an overhang limit theta* (degrees) above the default
    slope's: theta* itself, the shallowest slope that stays self-supporting there (theta >= theta*,
    seed 002 §4.2.2), so that ``--material ninjaflex85a`` prints the default foam instead of refusing
    it; None where the default slope stands."""
    from .conefoam import ConeSettings

    try:
        ts = float(theta_star)
    except (TypeError, ValueError):
        return None                    # none given, or not a number (make_foam says so)
    return ts if ts > ConeSettings.theta else None


def foam_from_args(args, density: float | None = None, spacing: float = 0.4, frame=None):
    """The foam the options describe; ``density``: choose its cell for that infill fraction unless
    --cell is given (foam.make_foam); ``frame``: (matrix, offset) that takes a point of the placed
    part's frame into the model's own, where its fields are drawn (fields.Mapped, docs/fields.md "The
    frame"), None where the two are the same."""
    from . import fields as fields_mod
    from . import profiles
    from .foam import make_foam

    params = {k[3:]: v for k, v in vars(args).items() if k.startswith("fp_") and v is not None}
    extra = _key_values(args.foam_param, "--foam-param")
    both = [k for k in extra if k in params and extra[k] != params[k]]
    if both:
        raise UserError(f"--{both[0].replace('_', '-')} {params[both[0]]} and --foam-param {both[0]}={extra[both[0]]} "
                        "both set the foam's " + both[0] + ": give it once")
    ts = None                          # given either profile, the other is the default the slice uses
    if args.printer or args.material:
        ts = profiles.theta_star(profiles.load_printer(args.printer or profiles.DEFAULT_PRINTER),
                                 profiles.load_material(args.material or profiles.DEFAULT_MATERIAL))
    defaults = {"theta_star": str(ts)} if ts is not None else {}
    params.update(extra)
    theta = default_theta(next((v for k, v in params.items() if k.replace("-", "_") == "theta_star"), ts))
    if theta is not None:
        defaults["theta"] = str(theta)
    if args.fields is not None and not args.fields.strip():
        raise UserError("--fields is empty: name a fields file (TOML), or leave the option out")
    flds = fields_mod.load_fields(args.fields) if args.fields is not None else {}
    given = [(*fields_mod.parse_field_arg(t), t) for t in args.field]
    flds = fields_mod.merge(flds, {name: f for name, f, _ in given})
    _refuse_two_values(params, extra, flds, {name: t for name, _, t in given}, args.fields)
    if frame is not None:
        flds = {name: fields_mod.Mapped(f, *frame, "the model's frame before --scale/--rotate")
                for name, f in flds.items()}
    if args.device is not None:
        if not args.device.strip():
            raise UserError("--device is empty: name a device (see foamslicer devices), or leave the option out")
        from . import runtime

        runtime.select_device(args.device)
    return make_foam(args.foam, params, flds, defaults, density=density, spacing=spacing)


def _refuse_two_values(params: dict, extra: dict, flds: dict, given_fields: dict, fields_file) -> None:
    """A field of one value everywhere is that parameter (docs/fields.md): given with another value as an
    option or a --foam-param too, the foam would take the field's and its header say the option's.  (A
    field that varies goes with its constant parameter: the foam of the constant parameters picks the
    cell, and theta's and mu's give the tandem's apex.)"""
    import numpy as np

    for name, f in flds.items():
        key = next((k for k in params if k.replace("-", "_") == name), None)
        if key is None or not f.is_constant():
            continue
        value = float(f(np.zeros((1, 3)))[0])
        try:
            same = math.isclose(float(params[key]), value, rel_tol=1e-12, abs_tol=1e-12)
        except ValueError:
            continue                        # not a number: make_foam says so
        if not same:
            option = f"--foam-param {key}={extra[key]}" if key in extra else f"--{key.replace('_', '-')} {params[key]}"
            field = f"--field {given_fields[name]}" if name in given_fields else f"the field {name} of {fields_file}"
            raise UserError(f"{option} and {field} ({value:g} everywhere) both set the foam's {name}: give it once")


def _layers(foam, box, zs, quiet):
    """(z, paths) per layer over the box, with a progress bar."""
    import shapely

    from .progress import Progress

    region = shapely.box(*box)
    bar = Progress(len(zs), "foam layers", quiet)
    try:
        for z in zs:
            yield z, foam.paths(z, region)
            bar.step(f"z={z:g}")
    finally:
        bar.close()


def checked_foam(args):
    """(foam, box, heights) from the command's options, the foam checked over the whole box first."""
    box = parse_box(args.box)
    zs = parse_z(args.z)
    foam = foam_from_args(args)
    foam.check((box[0], box[1], min(zs), box[2], box[3], max(zs)))
    return foam, box, zs


def cmd_foam_paths(args) -> int:
    import numpy as np

    output_named(args.out, (".geojson", ".json"), "the paths are written as GeoJSON")
    foam, box, zs = checked_foam(args)
    nseg = 0
    with atomic_output(args.out) as fh:
        head = {"type": "FeatureCollection", "foamslicer": {"version": __version__, **foam.describe(),
                                                               "box": list(box)}}
        fh.write(json.dumps(head)[:-1] + ', "features": [\n')
        for i, (z, paths) in enumerate(_layers(foam, box, zs, args.quiet)):
            coords = [np.round(p, 4).tolist() for p in paths]
            nseg += sum(len(p) - 1 for p in paths)
            feat = {"type": "Feature", "properties": {"layer": i, "z": z, "paths": len(paths)},
                    "geometry": {"type": "MultiLineString", "coordinates": coords}}
            fh.write(("" if i == 0 else ",\n") + json.dumps(feat, separators=(",", ":")))
        fh.write("\n]}\n")
    if not args.quiet:
        print(f"wrote {args.out}: {len(zs)} layers, {nseg} segments", file=sys.stderr)
    return 0


def cmd_foam_preview(args) -> int:
    import numpy as np
    import shapely

    from .conefoam import clip_polylines
    from .preview import png_output, ramp, render_layer

    png_output(args.out, "layer.png")
    if len(parse_z(args.z)) != 1:
        raise UserError("--z: preview draws one layer; give one height, e.g. --z 10")
    foam, box, (z,) = checked_foam(args)
    title = f"{foam.name} z={z:g} mm, x {box[0]:g}..{box[2]:g} y {box[1]:g}..{box[3]:g} mm"
    if args.color_by != "none" and not hasattr(foam, "parameter"):
        raise UserError(f"--color-by {args.color_by}: the {foam.name} foam has no such parameter "
                        "(--color-by colours a graph foam's beams: --foam knearest)")
    if hasattr(foam, "slice_paths"):          # a label foam: draw its cells too
        pts, ids, keys, gb = foam.slice_paths(z, box)
        paths = clip_polylines(pts, ids, shapely.box(*box))
        # Crop the labels grid to the box for the picture.
        h = foam.settings.label
        c0, r0 = int(round((box[0] - gb[0]) / h)), int(round((box[1] - gb[1]) / h))
        c1, r1 = int(round((box[2] - gb[0]) / h)), int(round((box[3] - gb[1]) / h))
        render_layer(args.out, keys[r0:r1, c0:c1], (gb[0] + c0 * h, gb[1] + r0 * h, gb[0] + c1 * h, gb[1] + r1 * h),
                     paths, title=title)
    else:
        paths = foam.paths(z, shapely.box(*box))
        colors = None
        if args.color_by != "none":
            mids = [np.c_[0.5 * (p[1:] + p[:-1]), np.full(len(p) - 1, z)] for p in paths]
            vals = [foam.parameter(args.color_by, m) for m in mids] if paths else []
            lo = min((v.min() for v in vals), default=0.0)
            hi = max((v.max() for v in vals), default=1.0)
            if hi > lo:
                colors = [ramp(v, lo, hi) for v in vals]
                title += f", {args.color_by} {lo:.3g} (purple) .. {hi:.3g} (yellow)"
            else:                       # one value: no ramp to read it on (the paths stay black)
                colors = None
                title += f", {args.color_by} = {lo:.3g} everywhere"
        render_layer(args.out, None, box, paths, title=title, segment_colors=colors)
    if not args.quiet:
        print(f"wrote {args.out}: {len(paths)} paths at z={z:g}", file=sys.stderr)
    return 0


def cmd_foam_check(args) -> int:
    foam, _, _ = checked_foam(args)
    if args.device:                    # the check itself needs no device, but one named must be there
        from . import runtime

        runtime.get()
    print(f"fabricable: {json.dumps(foam.describe())}")
    return 0


def cmd_foam_connectivity(args) -> int:
    """Per layer, graph components not attached to the region's boundary (seed 003 §4.1 "Connectivity")."""
    import shapely

    foam, box, zs = checked_foam(args)
    if not hasattr(foam, "connectivity"):
        raise UserError(f"foam connectivity: the {foam.name} foam is not a graph foam (use --foam knearest)")
    region = shapely.box(*box)
    worst = 0
    for z in zs:
        if getattr(foam.settings, "dim", 2) == 3:
            rep = foam.connectivity(box=(box[0], box[1], min(zs), box[2], box[3], max(zs)))
        else:
            rep = foam.connectivity(z, region)
        worst = max(worst, len(rep.detached))
        print(json.dumps({"z": z, "components": rep.components, "detached": len(rep.detached),
                          "detached_beams": rep.detached_beams, "beams": rep.beams}))
        if getattr(foam.settings, "dim", 2) == 3:
            break
    if worst and not args.quiet:
        print(f"foamslicer: warning: components not attached to the boundary (up to {worst} per layer); "
              "--foam-param drop_islands=1 leaves them out of the paths", file=sys.stderr)
    return 0


def cmd_slice(args) -> int:
    """``foamslicer slice [MODEL]``: a model (the bundled demo part by default) to Marlin G-code."""
    from .layerpool import threads_option, warm

    threads = threads_option(args.threads, "slice")
    warm(threads, "slicer.slicejob", "slicer.conefoam")     # the workers ready to start (layerpool.warm)
    return _slice(args, threads)


def _slice(args, threads: int) -> int:
    from . import mesh as mesh_mod
    from . import profiles
    from .slicejob import Slicer, SliceSettings, summary

    if args.out is not None and not args.out.strip():
        raise UserError("-o/--out is empty: name the G-code file to write (e.g. -o part.gcode)")
    printer = profiles.load_printer(profiles.DEFAULT_PRINTER if args.printer is None else args.printer)
    material = profiles.load_material(profiles.DEFAULT_MATERIAL if args.material is None else args.material)
    if args.model is not None and not args.model.strip():
        raise UserError("the model's path is empty: name an .stl, .3mf or .obj file (or none: the demo part)")
    m = mesh_mod.load_mesh(args.model) if args.model else mesh_mod.demo_mesh()
    scale = _floats(args.scale, (1, 3), "--scale")
    if any(v <= 0 for v in scale):
        raise UserError(f"--scale {args.scale}: factors must be positive")
    rotate = tuple(_floats(args.rotate, (3,), "--rotate"))
    model_lo = m.bounds[0]
    m = mesh_mod.transform(m, scale=scale[0] if len(scale) == 1 else tuple(scale), rotate=rotate)
    frame = _model_frame(mesh_mod.untransform(scale, rotate), m.bounds[0], model_lo)
    m = mesh_mod.place_on_bed(m, printer.bed_size)
    settings = SliceSettings(
        layer_height=args.layer_height, first_layer_height=args.first_layer_height or args.layer_height,
        extrusion_width=args.extrusion_width, perimeters=args.perimeters, top_layers=args.top_layers,
        bottom_layers=args.bottom_layers, infill_density=args.infill_density, infill_overlap=args.infill_overlap,
        infill_anchor_max=args.infill_anchor_max,
        infill_smoothing=SliceSettings.infill_smoothing if args.infill_smoothing is None else args.infill_smoothing,
        gap_fill=not args.no_gap_fill, bridges=not args.no_bridges, seam=args.seam, foam_order=args.foam_order,
        resolution=args.resolution, arcs=args.arcs,
        skirt_loops=args.skirt_loops, skirt_distance=args.skirt_distance, brim_width=args.brim_width)
    import dataclasses

    if args.z_hop is not None:
        printer = dataclasses.replace(printer, z_hop=args.z_hop)
    if args.min_layer_time is not None:
        if args.min_layer_time > profiles.MAX_MIN_LAYER_TIME:
            raise UserError(f"--min-layer-time {_as_given(args.min_layer_time)} is out of range "
                            f"(0 to {profiles.MAX_MIN_LAYER_TIME:g} s; 0: no slowdown)")
        material = dataclasses.replace(material, min_layer_time=args.min_layer_time)
    from .shells import bead_spacing

    if args.infill_density > 1.0:
        raise UserError(f"--infill-density {_as_given(args.infill_density)} is out of range (0 to 1, e.g. 0.2; 0: none)")
    settings.validate(printer.nozzle_diameter)
    spacing = bead_spacing(settings.width(printer.nozzle_diameter), settings.layer_height)
    hollow = args.infill_density == 0
    if args.foam == "none":
        given = [f"--{k[3:].replace('_', '-')}" for k, v in vars(args).items() if k.startswith("fp_") and v is not None]
        given += [opt for opt in ("--foam-param", "--field", "--fields") if getattr(args, opt[2:].replace("-", "_"))]
        if given:
            raise UserError(f"{', '.join(given)} describe{'s' if len(given) == 1 else ''} a foam: with --foam none "
                            f"(rectilinear infill) nothing reads {'it' if len(given) == 1 else 'them'}; leave "
                            f"{'it' if len(given) == 1 else 'them'} out, or choose --foam cone or knearest")
    foam = (None if args.foam == "none" or hollow
            else foam_from_args(args, density=args.infill_density, spacing=spacing, frame=frame))
    cell_note = (foam is not None and args.fp_cell is None
                 and not any(kv.strip().startswith("cell=") for kv in args.foam_param))
    theta_note = (foam is not None and foam.name == "cone" and args.fp_theta is None
                  and not any(kv.strip().startswith("theta=") for kv in args.foam_param)
                  and default_theta(foam.settings.theta_star) is not None)
    out = args.out or (os.path.splitext(os.path.basename(args.model))[0] if args.model else "demo-part") + ".gcode"
    rep = Slicer(m, printer, material, settings, foam, quiet=args.quiet, threads=threads).write(out)
    if not args.quiet:
        for note in m.repairs:             # merging an STL's per-face vertex copies is routine, not a repair
            if "duplicate vertices" not in note:
                print(f"foamslicer: {m.label()}: repaired: {note}", file=sys.stderr)
        if cell_note:
            print(f"foamslicer: {foam.name} foam cell {foam.settings.cell:g} mm for {args.infill_density:.0%} "
                  "sparse infill (--cell sets it)", file=sys.stderr)
        if hollow:
            print("foamslicer: 0% infill: no sparse infill, no foam; the top skin bridges the hollow inside",
                  file=sys.stderr)
        if theta_note:
            print(f"foamslicer: cone foam theta {foam.settings.theta:g} degrees, the overhang limit theta* "
                  "(the profiles' min_wall_slope or --theta-star; --theta sets it)", file=sys.stderr)
        print(summary(rep, out), file=sys.stderr)
    return 0


def _model_frame(back, turned_lo, model_lo):
    """(matrix, offset) from the placed part's frame (origin at its box corner, slicejob.Slicer) into
    the model's own frame (origin at its box corner before --scale/--rotate), where a designer draws
    its fields (docs/fields.md, "The frame"): a point p of the part is at turned_lo + p before the
    part is moved onto the bed, and ``back`` (mesh.untransform) takes that into the model's
    coordinates.  None where no --scale/--rotate changes the frame (the fields are read as given)."""
    import numpy as np

    if np.array_equal(back, np.eye(3)):
        return None
    return back, back @ turned_lo - model_lo


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"'{text}' must be a number >= 0")
    return v


def _z_hop(text: str) -> float:
    v = _nonneg_float(text)
    if v > 10:
        raise argparse.ArgumentTypeError(f"'{text}' is out of range (mm, 0..10, as a printer profile's z_hop)")
    return v


def add_slice_command(sub) -> None:
    sp = sub.add_parser("slice", help="slice a model (STL/3MF/OBJ) into Marlin G-code with foam infill",
                        description="Slice a model into Marlin G-code whose sparse infill is a graded foam. "
                                    "Without MODEL, slices the bundled demo part.")
    sp.add_argument("model", nargs="?", help="STL (binary or ASCII), 3MF or OBJ file (default: the demo part)")
    sp.add_argument("-o", "--out", help="output G-code (default: MODEL's name with .gcode, in this folder)")
    add_foam_options(sp)
    g = sp.add_argument_group("slicing")
    g.add_argument("--layer-height", type=_nonneg_float, default=0.2, metavar="MM", help="layer height (0.2)")
    g.add_argument("--first-layer-height", type=_nonneg_float, default=0.0, metavar="MM",
                   help="first layer height (default, or 0: the layer height)")
    g.add_argument("--extrusion-width", type=_nonneg_float, default=0.0, metavar="MM",
                   help="extrusion width (default, or 0: 1.125 x nozzle)")
    g.add_argument("--perimeters", type=int, default=2, metavar="N", help="perimeters (2)")
    g.add_argument("--top-layers", type=int, default=4, metavar="N", help="solid layers at the top (4)")
    g.add_argument("--bottom-layers", type=int, default=3, metavar="N", help="solid layers at the bottom (3)")
    g.add_argument("--infill-density", type=_nonneg_float, default=0.2, metavar="D",
                   help="sparse infill density 0..1 (0.2): rectilinear line spacing with --foam none; "
                        "the foam's cell otherwise, unless --cell is given; 0: hollow, no sparse infill")
    g.add_argument("--infill-overlap", type=_nonneg_float, default=0.15, metavar="F",
                   help="infill overlap with the perimeters, fraction of the width (0.15)")
    g.add_argument("--infill-anchor-max", type=_nonneg_float, default=50.0, metavar="MM",
                   help="join two ends of the sparse infill along the innermost perimeter where the way between "
                        "them is at most MM, as PrusaSlicer does: the infill is bonded to the perimeter, and "
                        "prints with fewer stops and travels (50; 0: never; never with --perimeters 0)")
    g.add_argument("--no-gap-fill", action="store_true",
                   help="leave walls too thin for a perimeter loop empty (default: single beads of their width)")
    g.add_argument("--no-bridges", action="store_true",
                   help="print skins over air or over the sparse infill as ordinary skin (default: as bridges: "
                        "round strands at the printer's bridge_speed, the material's bridge_fan_speed)")
    g.add_argument("--infill-smoothing", type=_nonneg_float, metavar="MM",
                   help="round the foam's corners within MM so the printer slows down less (0.1; 0: exact)")
    g.add_argument("--arcs", action=argparse.BooleanOptionalAction, default=None,
                   help="write each of the foam's rounded corners as one G2/G3 arc (the firmware must run them), "
                        "or as its chords (--no-arcs) (default: the printer profile's arc_fitting)")
    g.add_argument("--seam", default="rear", metavar="rear|random",
                   help="where each layer's walls start: lined up at the rear of the part (rear), or scattered "
                        "around it, the same every run (random)")
    g.add_argument("--resolution", type=_nonneg_float, default=0.0125, metavar="MM",
                   help="simplify each layer's outline within MM (0.0125; 0: keep every facet's point)")
    g.add_argument("--foam-order", default="trails", metavar="trails|nearest",
                   help="how the foam's walls are printed: chained through junctions into as few paths as the "
                        "junctions allow, ordered by 2-opt (trails); or, for comparison, each wall on its own, "
                        "the closest one next, as seed 002 printed its foams (nearest)")
    g.add_argument("--skirt-loops", type=int, default=1, metavar="N", help="skirt loops around the first layer (1)")
    g.add_argument("--skirt-distance", type=_nonneg_float, default=3.0, metavar="MM", help="skirt distance (3)")
    g.add_argument("--brim-width", type=_nonneg_float, default=0.0, metavar="MM", help="brim width (0: none)")
    g.add_argument("--z-hop", type=_z_hop, metavar="MM", help="lift on retraction (default: the printer's)")
    g.add_argument("--min-layer-time", type=_nonneg_float, metavar="S",
                   help="print a quicker layer slower, to cool (default: the material's min_layer_time; 0: never)")
    g.add_argument("--scale", default="1", metavar="S|SX,SY,SZ", help="scale factor(s) (1)")
    g.add_argument("--rotate", default="0,0,0", metavar="RX,RY,RZ", help="rotation about x, y, z, degrees")
    sp.add_argument("--threads", type=int, metavar="N",
                    help="worker processes planning layers (default: one per core, at most 8; "
                         "1: all in this process); the G-code is the same for any N")
    sp.add_argument("--quiet", "-q", action="store_true", help="no progress bar or summary")
    sp.set_defaults(func=cmd_slice)


def cmd_devices(args) -> int:
    from . import runtime

    devs = runtime.list_devices()
    if not devs:
        runtime.platform_missing = True
        raise UserError(f"no OpenCL platform found: {runtime._INSTALL_HINT}")
    print("\n".join(devs))
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI's parser; with ``command`` (one of :data:`COMMANDS`) only that command's, so that a
    command's start does not wait on the others' modules (0.1 s)."""
    p = _Parser(prog="foamslicer", description="OpenCL procedural slicer for graded metamaterial foams.")
    p.add_argument("--version", action="version", version=f"foamslicer {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    adders = list(dict.fromkeys(COMMANDS.values()))           # each once, in order
    for add in [COMMANDS[command]] if command in COMMANDS else adders:
        add(sub)
    return p


def _add_foam_command(sub) -> None:
    foam = sub.add_parser("foam", help="write foam without a mesh (paths, previews, checks)")
    fsub = foam.add_subparsers(dest="foam_command", required=True, parser_class=_Parser)
    for name, func, helptext, out_default in (
            ("paths", cmd_foam_paths, "deposition paths of layers as GeoJSON", "foam-paths.geojson"),
            ("preview", cmd_foam_preview, "a PNG picture of one layer's cells and paths", "foam-layer.png"),
            ("check", cmd_foam_check, "check that the foam is fabricable over a box", None),
            ("connectivity", cmd_foam_connectivity,
             "graph foams: components not attached to the box's boundary, per layer", None)):
        sp = fsub.add_parser(name, help=helptext, description=helptext)
        add_foam_options(sp)
        sp.add_argument("--box", default="0,0,40,40", help="x0,y0,x1,y1 in mm (default 0,0,40,40)")
        sp.add_argument("--z", default="10" if name == "preview" else "0.2:20:0.2",
                        help="height, mm: the one layer drawn (default 10)" if name == "preview"
                        else "height(s), mm: Z, Z1,Z2,..., or START:STOP:STEP")
        if out_default:
            sp.add_argument("--out", "-o", default=out_default, help=f"output file (default {out_default})")
        if name == "preview":
            sp.add_argument("--color-by", default="none",
                            choices=("none", "stretch", "stretch_v", "angle", "density"),
                            help="graph foams: color beams by this parameter (default: black)")
        sp.add_argument("--quiet", "-q", action="store_true", help="no progress bar or summary")
        sp.set_defaults(func=func)
    __import__(f"{__package__}.beamcli", fromlist=["add_commands"]).add_commands(fsub)   # minima|mesh|sections


def _add_devices_command(sub) -> None:
    dv = sub.add_parser("devices", help="list OpenCL devices")
    dv.set_defaults(func=cmd_devices)


def _add_preview_command(sub) -> None:
    from .gcodeview import add_preview_command
    add_preview_command(sub)


def _add_postprocess_command(sub) -> None:
    from .postprocess import add_postprocess_command
    add_postprocess_command(sub)


def _add_estimate_command(sub) -> None:
    from .estimatecli import add_estimate_command
    add_estimate_command(sub)


def _add_printer_commands(sub) -> None:            # print, printer
    from printer import cli as printer_cli
    printer_cli.add_commands(sub)


def _add_lab_commands(sub) -> None:                # specimen, lab
    from printer import labcli
    labcli.add_commands(sub)


# Each top-level command and what adds it to the parser, in the order --help lists them.
COMMANDS = {"foam": _add_foam_command, "slice": add_slice_command, "devices": _add_devices_command,
            "preview": _add_preview_command, "postprocess": _add_postprocess_command,
            "estimate": _add_estimate_command, "print": _add_printer_commands, "printer": _add_printer_commands,
            "specimen": _add_lab_commands, "lab": _add_lab_commands}


# The commands that plan layers (``slicer.layerpool``): their own process runs its kernels as their
# workers do, on PoCL's basic driver (the kernels are built for that one device), and ends without
# the interpreter's teardown once its files are written (``_leave``).
SLICING = ("slice", "postprocess", "specimen")


def _refused(exc: UserError, argv) -> int:
    """Print a user's mistake in one line and give its exit code (main's one way to end on one)."""
    print(f"foamslicer: error: {exc}", file=sys.stderr)
    _release_workers()              # (before an os._exit below, where the finally would not run)
    runtime = sys.modules.get(f"{__package__}.runtime")    # imported once a command needed OpenCL
    if argv is None and getattr(runtime, "platform_missing", False):   # a real process, not a call from Python
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(exc.exit_code)        # skip the ICD loader's crashing teardown (runtime.platform_missing)
    return exc.exit_code


def main(argv=None) -> int:
    # Parallel work here is one process per core (layerpool), so numpy's OpenBLAS needs no threads of
    # its own: with them, each process that imports numpy (this one, the workers' server) spends
    # 0.08-0.1 s of CPU starting a thread pool, and the workers' few small matrix products would
    # contend with each other for the same cores.  Set before numpy is imported; a user's value wins.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    try:
        if argv is None:
            _readable_names()
        words = sys.argv[1:] if argv is None else list(argv)
        args = build_parser(words[0] if words else None).parse_args(argv)
        slicing = argv is None and args.command in SLICING  # this process, not a call from Python
        if slicing:
            from .layerpool import run_kernels_in_the_calling_thread

            run_kernels_in_the_calling_thread(getattr(args, "device", None))     # as its workers do
        refuse_overwriting_inputs(args)
        if isinstance(getattr(args, "out", None), str):
            name_fits(args.out)         # (ENAMETOOLONG: else only once the work is done)
        if argv is None:                # a process of its own, not a call from Python
            from .interrupts import end_on_termination

            end_on_termination()
        rc = args.func(args)
        sys.stdout.flush()              # (a reader gone is found here, not in the interpreter's teardown)
        if argv is None:
            _finished()
        if slicing and sys.getprofile() is None and sys.gettrace() is None:
            _leave(rc)                  # (not under a profiler or debugger, which report at the end)
        return rc
    except BrokenPipeError:
        if not _stdout_gone():
            raise
        _stdout_to_null()
        return 141                      # as cat's, killed by SIGPIPE: 128 + 13
    except OSError as exc:
        too_long = name_too_long(exc)   # (an input or --db path no file can have: the user's mistake)
        if too_long is not None:
            return _refused(too_long, argv)
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT) or exc.filename is not None:
            raise
        _stdout_to_null()               # (what is left in its buffer would fail the same way at exit)
        print(f"foamslicer: error: cannot write the standard output: {exc.strerror}", file=sys.stderr)
        _release_workers()
        return 1
    except UserError as exc:
        return _refused(exc, argv)
    except KeyboardInterrupt as exc:
        stop = exc
    except Exception as exc:
        if not _cut_by_ctrl_c(exc):
            raise
        stop = exc
    finally:
        _release_workers()              # a command that never reached its layers (a call from Python too)
    signum = getattr(_interrupt_of(stop), "signum", None)
    if signum is not None:              # SIGTERM, SIGHUP: ended as a shell reports a process they killed
        print(f"foamslicer: terminated ({signal.Signals(signum).name})", file=sys.stderr)
        return 128 + signum
    print("foamslicer: interrupted", file=sys.stderr)
    _forget_the_interrupt()
    return 130


def _name_bytes(exc: UnicodeError):
    """The ``foamslicer-names`` codec error handler: a file name's byte that is not UTF-8, which Python reads
    as a lone surrogate (``os.fsdecode``: ``\\udce9``), written as the byte's escape ``\\xe9``, as the
    G-code's header writes it (``gcode.comment_text``); anything else as ``backslashreplace`` writes it."""
    bad = exc.object[exc.start:exc.end] if isinstance(exc, UnicodeEncodeError) else ""
    if bad and all("\udc80" <= c <= "\udcff" for c in bad):
        from .gcode import comment_text

        return comment_text(bad), exc.end
    return codecs.backslashreplace_errors(exc)


def _readable_names() -> None:
    """Messages (on the standard error) that name a file whose name is not UTF-8 (a Latin-1 byte, from an
    old USB stick) show its byte as ``\\xe9``, not as Python's ``\\udce9`` (:func:`_name_bytes`)."""
    codecs.register_error("foamslicer-names", _name_bytes)
    with contextlib.suppress(AttributeError, ValueError):
        sys.stderr.reconfigure(errors="foamslicer-names")


def _finished() -> None:
    """The command's work is done and its output in place: a Ctrl-C (or SIGTERM, SIGHUP) from now on
    is ignored, as it would only cut the interpreter's teardown, and one that came in the part of it
    where Python's handlers are gone (``foam sections``' numpy and shapely objects, freed one by one)
    killed the process with exit status 130 and no message, over an output that was complete."""
    for sig in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None:
            signal.signal(sig, signal.SIG_IGN)


def _stdout_gone() -> bool:
    """Whether standard output is a pipe whose reader has gone (``foamslicer printer jobs | head -1``)."""
    import select

    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(event & select.POLLERR for _, event in poll.poll(0))
    except (OSError, ValueError, AttributeError):
        return False


def _stdout_to_null() -> None:
    """Point standard output at the null device, so that what is left in its buffer, and the
    interpreter's own flush at exit, go nowhere instead of failing on the closed pipe again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def _release_workers() -> None:
    """Stop the layer workers that ``layerpool.warm`` forked for layers this command never reached
    (it failed, or was interrupted, before them)."""
    pool = sys.modules.get(f"{__package__}.layerpool")
    if pool is not None:
        pool.release()


def _leave(rc: int) -> None:
    """End a slicing command's own process now that its work is done and its files are written and
    closed: the exit handlers run (multiprocessing's remove the workers' server's socket folder), the
    standard streams are flushed, and the interpreter's teardown, which frees every module's objects
    one by one (20-25 ms for numpy, shapely, Pillow and the slicer, on the clock of a user or of the
    slicer that waits for a post-processing script), is skipped."""
    import atexit

    _release_workers()
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def _forget_the_interrupt() -> None:
    """Keep ``python -m slicer.cli``'s exit status 130 after a Ctrl-C it handled.

    CPython notes a KeyboardInterrupt that ends a string ``exec``/``eval`` (``run_eval_code_obj``:
    ``dataclasses`` makes every class's methods so, in modules imported on first use) as unhandled,
    even once it is caught; for ``-m`` (``Py_RunMain``) that note turns the exit into death by
    SIGINT (status -2) however the program exits.  Each string eval clears the note as it starts,
    so one that ends normally forgets it.  A console script (``foamslicer``) exits through
    ``Py_Exit`` and never reads it.
    """
    exec("None")


def _cut_by_ctrl_c(exc: BaseException) -> bool:
    """Whether a Ctrl-C (or a SIGTERM or SIGHUP: ``interrupts.Terminated``) caused exc: Python wraps a
    KeyboardInterrupt raised while a class is made (a dataclass field's ``__set_name__``, in a module
    imported on first use) in a RuntimeError."""
    return _interrupt_of(exc) is not None


def _interrupt_of(exc: BaseException | None) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt in exc's chain of causes, if any."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


if __name__ == "__main__":
    sys.exit(main())
