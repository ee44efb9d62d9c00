"""The one Foam interface, and the factory that builds a foam from user options.

Every foam, label foams (cone-Voronoi, seed 002) and graph foams alike,
answers ``paths(z, region)``: deposition polylines (N, 2) in mm inside a
shapely region at height z, deterministic for its parameters, fields and
seed.  ``check(box)`` validates parameters and fields over the part's box
before any slicing starts; ``describe()`` gives the header's key/values.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from .errors import UserError


class Foam(Protocol):
    name: str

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


def make_foam(name: str, params: dict[str, str] | None = None, fields: dict | None = None,
              defaults: dict[str, str] | None = None) -> Foam:
    """Build foam ``name`` from parameters (strings or numbers) and fields.

    ``defaults`` (e.g. theta_star from a printer profile) apply only to foams
    that have such a parameter and only where ``params`` does not set it.
    """
    reg = _registry()
    if name not in reg:
        raise UserError(f"unknown foam '{name}' (choose one of: {', '.join(reg)})")
    foam_cls, settings_cls = reg[name]
    known = {f.name for f in dataclasses.fields(settings_cls)}
    merged = {k: v for k, v in (defaults or {}).items() if k in known}
    merged.update(params or {})
    return foam_cls(settings_from(settings_cls, merged), fields or {})
