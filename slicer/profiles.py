"""Printer and material profiles: TOML files under profiles/, validated on load.

The foams read the printer's and material's ``min_wall_slope``: theta*, the
lower bound on facet slopes of seed 002 §4 (angle constraint).  Keys are
documented in profiles/README.md.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .errors import UserError

_PRINTER_KEYS = {"name": str, "firmware": str, "bed_size": list, "nozzle_diameter": float,
                 "filament_diameter": float, "min_wall_slope": float}
_MATERIAL_KEYS = {"name": str, "density": float, "min_wall_slope": float}


@dataclass(frozen=True)
class Printer:
    name: str
    firmware: str
    bed_size: tuple[float, float, float]
    nozzle_diameter: float
    filament_diameter: float
    min_wall_slope: float


@dataclass(frozen=True)
class Material:
    name: str
    density: float
    min_wall_slope: float


def profiles_dir() -> Path:
    """The bundled profiles: ``profiles/`` next to the package (the project is installed editable)."""
    return Path(__file__).resolve().parent.parent / "profiles"


def available(kind: str) -> list[str]:
    return sorted(p.stem for p in (profiles_dir() / kind).glob("*.toml"))


def _read(kind: str, ref: str, keys: dict) -> tuple[Path, dict]:
    path = Path(ref)
    if path.suffix != ".toml":
        path = profiles_dir() / kind / f"{ref}.toml"
    if not path.is_file():
        raise UserError(f"{kind[:-1]} profile '{ref}' not found (bundled: {', '.join(available(kind))}; "
                        "or give a path to a .toml file)")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None
    unknown = set(data) - set(keys)
    if unknown:
        raise UserError(f"{path}: unknown key(s) {', '.join(sorted(unknown))} (known: {', '.join(keys)})")
    missing = set(keys) - set(data)
    if missing:
        raise UserError(f"{path}: missing key(s) {', '.join(sorted(missing))} (see profiles/README.md)")
    out = {}
    for key, typ in keys.items():
        val = data[key]
        if typ is float:
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) or val <= 0:
                raise UserError(f"{path}: key '{key}' = {val!r} must be a positive number")
            val = float(val)
        elif typ is list:
            if (not isinstance(val, list) or len(val) != 3
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in val)):
                raise UserError(f"{path}: key '{key}' = {val!r} must be three positive numbers [x, y, z]")
            val = tuple(float(v) for v in val)
        elif not isinstance(val, str):
            raise UserError(f"{path}: key '{key}' = {val!r} must be a string")
        out[key] = val
    if not 0 < out["min_wall_slope"] < 90:
        raise UserError(f"{path}: key 'min_wall_slope' = {out['min_wall_slope']:g} must be between 0 and 90 degrees")
    return path, out


def load_printer(ref: str) -> Printer:
    path, d = _read("printers", ref, _PRINTER_KEYS)
    if d["firmware"] != "marlin2":
        raise UserError(f"{path}: firmware '{d['firmware']}' is not supported (use marlin2)")
    return Printer(**d)


def load_material(ref: str) -> Material:
    return Material(**_read("materials", ref, _MATERIAL_KEYS)[1])


def theta_star(printer: Printer | None, material: Material | None) -> float | None:
    """The foam's theta*: the stricter of the printer's and the material's min_wall_slope."""
    vals = [p.min_wall_slope for p in (printer, material) if p is not None]
    return max(vals) if vals else None
