"""The one Foam interface, and the factory that builds a foam from user options.

Every foam, label foams (cone-Voronoi, seed 002) and graph foams alike,
answers ``paths(z, region)``: deposition polylines (N, 2) in mm inside a
shapely region at height z, deterministic for its parameters, fields and
seed.  ``check(box)`` validates parameters and fields over the part's box
before any slicing starts, and for a slicer's foam what it fills there
(``check_fill``); ``describe()`` gives the header's key/values.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Protocol

import numpy as np

from .errors import UserError
from .sites import level_of

MAX_CELL = 1000.0      # mm: the largest cell the foams take (ConeSettings.validate, KNearestSettings.validate)


class Foam(Protocol):
    name: str
    # ``scale_free`` (optional, True where a foam has none): every length of its printed pattern
    # scales with the cell, so that the probe of the default cell gives the density of any cell
    # (``make_foam``); the k-nearest foam's is False, as it merges beams closer than half a bead
    # spacing (``with_spacing``), a length in mm.
    # True where a wall's place depends on the point alone, not on the region (a label foam: the
    # walls in any region are the slice's walls clipped to it), so that one call may fill several
    # regions at once (a plate of parts: ``Slicer.foam_walls``); a graph foam's beams join its nodes
    # inside the region it fills.
    pointwise: bool
    # What the foam fills of a slicer's sparse region (``make_foam`` with an infill density; None
    # otherwise): its ``check`` refuses a density field that asks for more there (``check_fill``).
    fill: Fill | None

    def paths(self, z: float, region) -> list[np.ndarray]:
        """Deposition polylines, each (N, 2) in mm, inside region, deterministic."""

    def check(self, box) -> None:
        """Raise UserError when the parameters or fields leave the fabricable family over box, or
        fill more than the sparse region holds (``check_fill``)."""

    def describe(self) -> dict:
        """Parameters as key/values for headers and logs."""


def _registry():
    from .conefoam import ConeFoam, ConeSettings
    from .knearest import KNearestFoam, KNearestSettings

    return {"cone": (ConeFoam, ConeSettings), "knearest": (KNearestFoam, KNearestSettings)}


def settings_from(cls, params: dict[str, str]):
    """Dataclass ``cls`` from string key/values, each parsed as its field's type."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, text in params.items():
        key_n = key.replace("-", "_")
        if key_n not in known:
            raise UserError(f"unknown foam parameter '{key}' (known: {', '.join(known)})")
        typ = type(known[key_n].default)
        try:
            values[key_n] = typ(text) if typ is not int else int(str(text), 10)
        except ValueError:
            raise UserError(f"foam parameter {key} = {text!r} is not {'an integer' if typ is int else 'a number'}") from None
    return cls(**values)


def infill_density(foam, spacing: float) -> float:
    """The sparse-infill density a foam gives: wall length per area x bead spacing.

    Measured on a probe square of 8 x 8 cells at a height of 4 cells (part
    coordinates), deterministic like the foam.  Both foams scale with their
    ``cell``: every length of the pattern is proportional to it, so the
    density is proportional to 1 / cell; but the k-nearest foam's printed
    beams are merged within half a bead spacing (a length in mm, not in
    cells), so ``make_foam`` probes it again at the cell it finds.
    """
    import shapely

    c = foam.settings.cell
    side = 8.0 * c
    paths = foam.paths(4.0 * c, shapely.box(0.0, 0.0, side, side))
    length = sum(float(np.hypot(*np.diff(p, axis=0).T).sum()) for p in paths)
    return length * spacing / (side * side)


def measured_density(foam, spacing: float) -> float:
    """:func:`infill_density`, kept in the user's cache (``slicer.cache``, kind ``density``) under the
    foam's name and settings, the spacing, the OpenCL device asked for and the slicer's source
    digest: a slice repeated with the same foam reads it instead of labelling the probe (0.1 s).  The
    foam is one without fields (``make_foam`` measures its constant parameters). The probe is
    labelled apart (``layerpool.apart``) where the slice's process forks its layer workers itself,
    which it no longer could once it had loaded OpenCL."""
    from . import layerpool

    if foam.fields:
        raise ValueError("measured_density: a foam without fields (its constant parameters)")
    import math
    import os

    from . import cache, runtime

    device = runtime.requested_device() or os.environ.get("FOAMSLICER_DEVICE", "cpu")
    name = cache.key("density", foam.name, repr(foam.settings), repr(float(spacing)), device) + ".txt"
    kept = cache.load("density", name)
    try:
        value = float(kept) if kept is not None else math.nan
    except ValueError:
        value = math.nan
    # A kept value no probe gives is a miss (a damaged or edited file): probe again and overwrite it.  At
    # most 1000 times the area in beads: the densest probe, the cone foam's 4 levels at density 1 and
    # k = 32, measures 8.4 at a 0.4 mm spacing; a foam without walls (0) is probed again too.
    if 0 < value <= 1000:
        return value
    value = layerpool.apart(infill_density, foam, spacing)    # OpenCL kept out of this process
    cache.store("density", name, repr(value).encode())
    return value


@dataclasses.dataclass(frozen=True)
class Fill:
    """What a foam fills of a slicer's sparse region (``make_foam`` with an infill density).

    ``fill``: the share of the region the beads cover where the sites are those of the constant
    parameters: the infill density the cell was chosen for (``chosen``), or, for a cell given, the
    probe's (:func:`infill_density`) scaled to it (density ~ 1 / cell); ``level``: the subdivision
    level of those sites (seed 002 §4.3.1: ``sites.level_of`` of the constant density).
    """

    fill: float
    level: int
    chosen: bool


def check_fill(foam, density_hi: float) -> None:
    """Refuse a foam that fills more than its sparse region holds anywhere in the part (beads laid on
    beads), ``density_hi`` the upper bound of its density over the part (the density field's
    ``bounds``, or the constant density).  Nothing to check without ``foam.fill``.

    Seed 002 §4.3.1: where the density asks for level l (``sites.level_of``), the sites' cells are
    cell / 2**l, and the foam's wall length per area, as every length of the pattern scales with the
    cell, is 2**(l - level) times the fill of the constant parameters' sites (``Fill``).  Refused
    where that exceeds 100% (to the percent, as the line reports it): one line with the fill asked
    for where the foam is densest and what fits: a lower infill density (a coarser cell), the least
    cell, or the density field's top value.
    """
    fill = foam.fill
    if fill is None:
        return
    s = foam.settings

    def at(level):                     # the fill where the sites are at this level
        return fill.fill * 2.0 ** (level - fill.level)

    top = int(level_of(density_hi, s.levels))
    peak = at(top)
    if round(100.0 * peak) <= 100:
        return
    subject = f"the {s.cell:g} mm cell chosen for {fill.fill:.0%} infill" if fill.chosen else f"--cell {s.cell:g}"
    if "density" in foam.fields and top > fill.level:
        where = (f"the density field asks for {peak:.0%} fill where it is densest (density {density_hi:g} in the "
                 f"part: cells {2 ** (top - fill.level)}x finer than at the constant density {s.density:g}, "
                 f"with {subject})")
    elif top > 0:                      # a constant density: cells 2**top finer than one site per cell
        where = f"{subject} at density {density_hi:g} (cells {2 ** top}x finer) asks for {peak:.0%} fill"
    else:
        where = f"{subject} asks for {peak:.0%} fill"
    fixes = []
    if fill.chosen:
        fixes.append(f"an infill density of {math.floor(100000.0 * fill.fill / peak) / 1000.0:g}% or less")
    fixes.append(f"--cell {math.ceil(1000.0 * s.cell * peak) / 1000.0:g} or more")
    fits = [level for level in range(top) if round(100.0 * at(level)) <= 100]
    if fits:
        below = f"{math.floor(1000.0 * (fits[-1] + 0.5) / s.levels) / 1000.0:g}"
        fixes.append(f"a density field below {below}" if "density" in foam.fields else f"a density below {below}")
    use = fixes[0] if len(fixes) == 1 else f"{', '.join(fixes[:-1])}, or {fixes[-1]}"
    raise UserError(f"{foam.name} foam: {where}, more than the beads can hold (they would lie on each "
                    f"other): use {use}")


def warn_cell_over_part(foam, box) -> None:
    """One line on stderr where the cell chosen for an infill density (``Fill.chosen``) is larger than
    the part's smaller side in x and y (``box`` (x0, y0, z0, x1, y1, z1), the part's): a foam
    whose cell does not fit in the part fills it far from the density asked for (the fill is
    the mean over many cells: a 54.7 mm k-nearest cell in a 40 mm box gave a third of it)."""
    import sys

    fill = getattr(foam, "fill", None)
    if fill is None or not fill.chosen:
        return
    sx, sy = float(box[3]) - float(box[0]), float(box[4]) - float(box[1])
    cell = float(foam.settings.cell)
    if cell > min(sx, sy):
        print(f"foamslicer: warning: the {foam.name} foam cell {cell:g} mm chosen for {100.0 * fill.fill:g}% sparse "
              f"infill is larger than the part ({sx:.4g} x {sy:.4g} mm): its fill will be far from that density "
              "(a higher --infill-density or a --cell smaller than the part fills it evenly)", file=sys.stderr)


def described(out: dict, fields: dict) -> dict:
    """A foam's ``describe()``: its parameters ``out``, each with a field of one value everywhere
    shown at that value (docs/fields.md: such a field is that parameter; the header said ``mu=0.6``
    beside ``field mu=constant 0.5``), then a ``field <name>`` line per field."""
    for name, f in sorted(fields.items()):
        if name in out and f.is_constant():
            out[name] = float(f(np.zeros((1, 3)))[0])
    for name, f in sorted(fields.items()):
        out[f"field {name}"] = f.describe()
    return out


def _probe_settings(settings, fields: dict):
    """The probe's settings (:func:`infill_density`): the foam's constant parameters, a field of one value
    everywhere counted as that parameter (``--field density=1`` is ``--density 1``, as a constant theta
    field is theta: ``ConeFoam.tandem``), at the settings' default cell or, for a label coarser than
    the default cell allows, the finest cell that label allows."""
    known = {f.name for f in dataclasses.fields(settings)}
    probe = dataclasses.replace(settings, cell=type(settings).cell, **{
        name: float(f(np.zeros((1, 3)))[0]) for name, f in fields.items() if name in known and f.is_constant()})
    label = getattr(probe, "label", None)
    if isinstance(label, float) and label > probe.cell / 4:
        probe = dataclasses.replace(probe, cell=4.0 * label)
    return probe


def make_foam(name: str, params: dict[str, str] | None = None, fields: dict | None = None,
              defaults: dict[str, str] | None = None, density: float | None = None,
              spacing: float = 0.4) -> Foam:
    """Build foam ``name`` from parameters (strings or numbers) and fields.

    ``defaults`` (e.g. theta_star from a printer profile) apply only to foams
    that have such a parameter and only where ``params`` does not set it.
    With ``density`` (a fraction, as a slicer's infill density) and no
    ``cell`` in ``params``, the cell is chosen so that the foam fills that
    fraction of the sparse region with beads ``spacing`` mm apart
    (:func:`infill_density`, kept from an earlier run: :func:`measured_density`),
    measured on the foam of the constant parameters (:func:`_probe_settings`).
    With ``density``, chosen cell or given, the foam knows what it fills
    (``Fill``), and its ``check`` over the part refuses a density field that
    asks for more than the beads hold (:func:`check_fill`).  The foam, and its probe, are told the
    bead spacing (:func:`with_spacing`).
    """
    reg = _registry()
    if name not in reg:
        raise UserError(f"unknown foam '{name}' (choose one of: {', '.join(reg)})")
    foam_cls, settings_cls = reg[name]
    known = {f.name for f in dataclasses.fields(settings_cls)}
    merged = {k: v for k, v in (defaults or {}).items() if k in known}
    merged.update(params or {})
    settings = settings_from(settings_cls, merged)
    fields = fields or {}
    if density is None or "cell" not in known:
        return with_spacing(foam_cls(settings, fields), spacing)
    given = "cell" in (params or {})
    # Like a slicer's infill density: the cell that gives this much sparse infill (density ~ 1/cell),
    # measured on the foam of the constant parameters (its fields that vary grade it from there; read
    # on the probe's square they would describe another place than the part).
    probe = _probe_settings(settings, fields)
    foam_cls(settings if given else probe, fields)      # parameters and fields refused before the probe
    if given:
        return with_fill(foam_cls(settings, fields), spacing)
    got = measured_density(with_spacing(foam_cls(probe), spacing), spacing)
    if got <= 0:
        return with_spacing(foam_cls(settings, fields), spacing)
    cell = probe.cell * got / density
    if not getattr(foam_cls, "scale_free", True):
        # Its beads do not all scale with the cell (the k-nearest foam merges beams closer than half a
        # bead spacing, a length in mm): probe again at the cell found, until it holds to 0.1%.
        for _ in range(4):
            if not 0 < cell <= MAX_CELL:
                break
            at = dataclasses.replace(probe, cell=float(f"{cell:.3f}"))
            got = measured_density(with_spacing(foam_cls(at), spacing), spacing)
            if got <= 0:
                break
            cell, was = at.cell * got / density, cell
            if abs(cell - was) <= 1e-3 * was:
                break
    if f"{cell:.3f}" != f"{min(cell, MAX_CELL):.3f}":
        # The foam's own check would say "cell = 1162.276 is out of range (mm, > 0)": say which
        # density is too low, and the least one whose cell a foam takes.
        least = probe.cell * got / MAX_CELL
        scale = 10.0 ** (2 - math.floor(math.log10(least)))          # three digits, rounded up
        least = math.ceil(least * scale) / scale
        raise UserError(f"--infill-density {density:g} is too low for the {name} foam: its cell would be "
                        f"{cell:.0f} mm, and a cell is at most {MAX_CELL:g} mm; the least density is "
                        f"{least:g} (or give the cell: --cell)")
    merged["cell"] = f"{cell:.3f}"
    settings = settings_from(settings_cls, merged)
    foam = with_spacing(foam_cls(settings, fields), spacing)
    foam.fill = Fill(density, int(level_of(probe.density, probe.levels)), True)
    return foam


def with_spacing(foam, spacing: float):
    """``foam``, told the spacing (mm) of the beads it is printed with where it has a ``spacing``: the
    k-nearest foam splits a beam at the nodes within half of it (``KNearestFoam.merge_tolerance``),
    so that no stretch of line is laid twice."""
    if hasattr(foam, "spacing"):
        foam.spacing = float(spacing)
    return foam


def with_fill(foam, spacing: float = 0.4):
    """``foam``, its cell given, knowing what it fills of a sparse region with beads ``spacing`` mm
    apart (``Fill``: the probe of its constant parameters, :func:`measured_density`, scaled to its
    cell), so that its ``check`` refuses more than the beads hold (:func:`check_fill`): a slice's
    ``--cell``, a specimen's foam.  A foam without a cell is returned as it is."""
    with_spacing(foam, spacing)
    if not hasattr(foam.settings, "cell"):
        return foam
    probe = _probe_settings(foam.settings, foam.fields)
    if not getattr(foam, "scale_free", True):           # probed at its own cell (make_foam)
        probe = dataclasses.replace(probe, cell=foam.settings.cell)
    got = measured_density(with_spacing(type(foam)(probe), spacing), spacing)
    if got > 0:
        foam.fill = Fill(got * probe.cell / foam.settings.cell, int(level_of(probe.density, probe.levels)), False)
    return foam
