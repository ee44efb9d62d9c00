"""The one Foam interface, and the factory that builds a foam from user options.

Every foam, label foams (cone-Voronoi, seed 002) and graph foams alike,
answers ``paths(z, region)``: deposition polylines (N, 2) in mm inside a
shapely region at height z, deterministic for its parameters, fields and
seed.  ``check(box)`` validates parameters and fields over the part's box
before any slicing starts; ``describe()`` gives the header's key/values.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Protocol

import numpy as np

from .errors import UserError

MAX_CELL = 1000.0      # mm: the largest cell the foams take (ConeSettings.validate, KNearestSettings.validate)


class Foam(Protocol):
    name: str
    # True where a wall's place depends on the point alone, not on the region (a label foam: the
    # walls in any region are the slice's walls clipped to it), so that one call may fill several
    # regions at once (a plate of parts: ``Slicer.foam_walls``); a graph foam's beams join its nodes
    # inside the region it fills.
    pointwise: bool

    def paths(self, z: float, region) -> list[np.ndarray]:
        """Deposition polylines, each (N, 2) in mm, inside region, deterministic."""

    def check(self, box) -> None:
        """Raise UserError when the parameters or fields leave the fabricable family over box."""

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
    density is proportional to 1 / cell.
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
    if math.isfinite(value) and value >= 0:
        return value
    value = layerpool.apart(infill_density, foam, spacing)    # OpenCL kept out of this process
    cache.store("density", name, repr(value).encode())
    return value


def make_foam(name: str, params: dict[str, str] | None = None, fields: dict | None = None,
              defaults: dict[str, str] | None = None, density: float | None = None,
              spacing: float = 0.4) -> Foam:
    """Build foam ``name`` from parameters (strings or numbers) and fields.

    ``defaults`` (e.g. theta_star from a printer profile) apply only to foams
    that have such a parameter and only where ``params`` does not set it.
    With ``density`` (a fraction, as a slicer's infill density) and no
    ``cell`` in ``params``, the cell is chosen so that the foam fills that
    fraction of the sparse region with beads ``spacing`` mm apart
    (:func:`infill_density`, kept from an earlier run: :func:`measured_density`).
    """
    reg = _registry()
    if name not in reg:
        raise UserError(f"unknown foam '{name}' (choose one of: {', '.join(reg)})")
    foam_cls, settings_cls = reg[name]
    known = {f.name for f in dataclasses.fields(settings_cls)}
    merged = {k: v for k, v in (defaults or {}).items() if k in known}
    merged.update(params or {})
    settings = settings_from(settings_cls, merged)
    if density is not None and "cell" not in (params or {}) and "cell" in known:
        # Like a slicer's infill density: the cell that gives this much sparse infill (density ~ 1/cell),
        # measured on the foam of the constant parameters (its fields grade it from there; read on the
        # probe's square they would describe another place than the part), its cell the default or,
        # for a label coarser than the default cell allows, the finest that label allows.
        probe = settings
        label = getattr(settings, "label", None)
        if isinstance(label, float) and label > settings.cell / 4:
            probe = dataclasses.replace(settings, cell=4.0 * label)
        foam_cls(probe, fields or {})                      # parameters and fields refused before the probe
        got = measured_density(foam_cls(probe), spacing)
        if got > 0:
            cell = probe.cell * got / density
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
    return foam_cls(settings, fields or {})
