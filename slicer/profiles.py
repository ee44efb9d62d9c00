"""Printer and material profiles: TOML files under profiles/, validated on load.

A profile gives the essentials (required keys) and may override any of the
rest, whose defaults are Marlin 2's stock values and middle-of-the-road FFF
settings.  Every key is documented in profiles/README.md; a missing or
unknown key, a value of the wrong type or out of range, or an unknown
placeholder in a G-code template (or one with a format spec or conversion:
placeholders are names only) is a one-line error naming the file.

The foams read ``min_wall_slope``: theta*, the lower bound on facet slopes of
seed 002 §4 (angle constraint).  The slicer reads the rest (speeds, machine
limits, temperatures, retraction, start and end G-code).
"""

from __future__ import annotations

import math
import string
import tomllib
from dataclasses import MISSING, dataclass, fields
from pathlib import Path

from .errors import UserError

# Placeholders a start or end template may use (filled by slicer.gcode).
TEMPLATE_KEYS = ("nozzle_temperature", "first_layer_nozzle_temperature", "bed_temperature",
                 "first_layer_bed_temperature", "bed_x", "bed_y", "bed_z", "nozzle_diameter",
                 "filament_diameter", "max_z", "z_feedrate", "purge", "purge_y", "purge_e", "printer", "material")

_START = """\
M140 S{first_layer_bed_temperature} ; bed
M104 S{first_layer_nozzle_temperature} ; nozzle
M190 S{first_layer_bed_temperature}
M109 S{first_layer_nozzle_temperature}
G28 ; home all axes
{purge}
"""
_END = """\
M104 S0 ; nozzle off
M140 S0 ; bed off
M107 ; fan off
G1 Z{max_z} F{z_feedrate} ; lift
G1 X0 Y{bed_y} F3000 ; present the print
M84 ; motors off
"""


def _nonneg(v):
    return v >= 0


def _within(lo, hi, zero_ok=False):
    """lo <= v <= hi (or v == 0 with ``zero_ok``): a value a printer can be given, not a typo's
    (1e-9 mm/s would take forever and write F0; 1e9 mm/s, F60000000000)."""
    return lambda v: lo <= v <= hi or (zero_ok and v == 0)


_SPEED = (_within(1, 1000), "a number between 1 and 1000 (mm/s)")
# Machine limits no printer's firmware is set outside of (Marlin 2 ships 5..300 mm/s and 100..10000 mm/s^2;
# fast printers run 1000 mm/s and 50000 mm/s^2): 1e308 wrote M203 X1e+308, a Z of 0.001 mm/s F0.
_FEEDRATE = (_within(0.1, 10000), "four numbers [x, y, z, e] between 0.1 and 10000 (mm/s)")
_ACCEL = (_within(1, 100000), "a number between 1 and 100000 (mm/s^2)")
_FEATURE_ACCEL = (_within(1, 100000, zero_ok=True), "a number: 0 (print_acceleration) or between 1 and 100000 (mm/s^2)")


# key: (kind, check, what the check means); defaults are in the dataclasses below.
_PRINTER_KEYS = {
    "name": ("line", None, ""),
    "firmware": ("line", None, ""),
    "bed_size": ("vec3", _within(1, 10000), "three numbers [x, y, z] between 1 and 10000 mm"),
    "nozzle_diameter": ("float", _within(0.05, 3), "a number between 0.05 and 3 mm"),
    "filament_diameter": ("float", _within(0.5, 5), "a number between 0.5 and 5 mm (1.75, 2.85)"),
    "min_wall_slope": ("float", lambda v: 0 < v <= 89, "a number of degrees, more than 0 and at most 89"),
    # Machine limits, as M201/M203/M204/M205 write them (Marlin 2 Configuration.h defaults).
    "max_feedrate": ("vec4", *_FEEDRATE),
    "max_acceleration": ("vec4", _within(1, 100000),
                         "four numbers [x, y, z, e] between 1 and 100000 (mm/s^2)"),
    "print_acceleration": ("float", *_ACCEL),
    "retract_acceleration": ("float", *_ACCEL),
    "travel_acceleration": ("float", *_ACCEL),
    # Per feature, written as M204 P where the feature starts (PrusaSlicer's keys; 0: print_acceleration).
    "perimeter_acceleration": ("float", *_FEATURE_ACCEL),
    "infill_acceleration": ("float", *_FEATURE_ACCEL),
    "bridge_acceleration": ("float", *_FEATURE_ACCEL),
    "first_layer_acceleration": ("float", *_FEATURE_ACCEL),
    "jerk": ("vec4", _within(0, 1000), "four numbers [x, y, z, e] between 0 and 1000 (mm/s)"),
    # Marlin's M205 J takes 0.01 to 0.3 mm and answers "?J out of range" otherwise.
    "junction_deviation": ("float", _within(0.01, 0.3, zero_ok=True),
                           "a number: 0 (classic jerk) or between 0.01 and 0.3 mm (what Marlin's M205 J takes)"),
    # Speeds, mm/s.
    "travel_speed": ("float", *_SPEED),
    "perimeter_speed": ("float", *_SPEED),
    "external_perimeter_speed": ("float", *_SPEED),
    "infill_speed": ("float", *_SPEED),
    "solid_infill_speed": ("float", *_SPEED),
    "top_solid_infill_speed": ("float", _within(1, 1000, zero_ok=True),
                               "a number: 0 (solid_infill_speed) or between 1 and 1000 (mm/s)"),
    "bridge_speed": ("float", *_SPEED),
    "first_layer_speed": ("float", *_SPEED),
    "z_speed": ("float", _within(0.1, 1000), "a number between 0.1 and 1000 (mm/s)"),
    # Retraction.
    "retract_length": ("float", _within(0, 50), "a number between 0 and 50 mm"),
    "retract_speed": ("float", *_SPEED),
    "retract_min_travel": ("float", _nonneg, "a number >= 0"),
    "z_hop": ("float", _within(0, 10), "a number between 0 and 10 mm"),
    "elephant_foot_compensation": ("float", lambda v: 0 <= v <= 1, "between 0 and 1 mm"),
    # G-code.
    "relative_e": ("bool", None, ""),
    "arc_fitting": ("bool", None, ""),
    # Marlin's ARC_SUPPORT: MAX_ARC_SEGMENT_MM 1, MIN_ARC_SEGMENT_MM 0.1, MIN_CIRCLE_SEGMENTS 72 (Prusa's 24);
    # a finer cut only slows the estimate (1e12 segments a circle, or 0.0001 mm ones, hung it; 360 and
    # 0.01 mm at most double a slice's time).
    "arc_max_segment": ("float", _within(0.01, 10), "a number between 0.01 and 10 (mm)"),
    "arc_min_segment": ("float", _within(0.01, 10, zero_ok=True), "a number: 0 (none) or between 0.01 and 10 (mm)"),
    "arc_segments_per_circle": ("int", _within(0, 360), "an integer between 0 and 360"),
    "remaining_times": ("bool", None, ""),
    "thumbnails": ("sizes", None, ""),
    "start_gcode": ("template", None, ""),
    "end_gcode": ("template", None, ""),
}

MAX_MIN_LAYER_TIME = 600.0       # s: the longest min_layer_time a material or --min-layer-time may ask

_MATERIAL_KEYS = {
    "name": ("line", None, ""),
    "density": ("float", _within(0.1, 25), "a number between 0.1 and 25 (g/cm^3)"),
    "min_wall_slope": ("float", lambda v: 0 < v <= 89, "a number of degrees, more than 0 and at most 89"),
    # A nozzle below 150 degrees C prints none of the usual filaments, and Marlin's stock cold-extrusion
    # guard (EXTRUDE_MINTEMP) refuses to extrude below 170: 0, "off", is a typo here (the first layer's 0 is
    # "as nozzle_temperature").
    "nozzle_temperature": ("float", _within(150, 450), "a number between 150 and 450 degrees C"),
    "first_layer_nozzle_temperature": ("float", _within(150, 450, zero_ok=True),
                                       "a number: 0 (as nozzle_temperature) or between 150 and 450 degrees C"),
    "bed_temperature": ("float", lambda v: 0 <= v <= 150, "between 0 and 150 degrees C"),
    "first_layer_bed_temperature": ("float", lambda v: 0 <= v <= 150,
                                    "between 0 and 150 degrees C (0: as bed_temperature)"),
    "fan_speed": ("float", lambda v: 0 <= v <= 100, "between 0 and 100 percent"),
    "bridge_fan_speed": ("float", lambda v: 0 <= v <= 100, "between 0 and 100 percent"),
    "disable_fan_first_layers": ("int", _nonneg, "an integer >= 0"),
    "max_volumetric_speed": ("float", _within(0.1, 500), "a number between 0.1 and 500 (mm^3/s)"),
    "extrusion_multiplier": ("float", lambda v: 0.5 <= v <= 1.5, "between 0.5 and 1.5"),
    "retract_length": ("float", lambda v: v == -1 or 0 <= v <= 50, "a number between 0 and 50 mm (-1: the printer's)"),
    "min_layer_time": ("float", lambda v: 0 <= v <= MAX_MIN_LAYER_TIME,
                       f"between 0 and {MAX_MIN_LAYER_TIME:g} seconds (0: no slowdown)"),
    "min_print_speed": ("float", *_SPEED),
}


@dataclass(frozen=True)
class Printer:
    name: str
    firmware: str
    bed_size: tuple[float, float, float]
    nozzle_diameter: float
    filament_diameter: float
    min_wall_slope: float
    max_feedrate: tuple[float, float, float, float] = (300.0, 300.0, 5.0, 25.0)
    max_acceleration: tuple[float, float, float, float] = (3000.0, 3000.0, 100.0, 10000.0)
    print_acceleration: float = 3000.0
    retract_acceleration: float = 3000.0
    travel_acceleration: float = 3000.0
    perimeter_acceleration: float = 0.0
    infill_acceleration: float = 0.0
    bridge_acceleration: float = 0.0
    first_layer_acceleration: float = 0.0
    jerk: tuple[float, float, float, float] = (10.0, 10.0, 0.3, 5.0)
    junction_deviation: float = 0.013
    travel_speed: float = 150.0
    perimeter_speed: float = 45.0
    external_perimeter_speed: float = 30.0
    infill_speed: float = 60.0
    solid_infill_speed: float = 50.0
    top_solid_infill_speed: float = 0.0
    bridge_speed: float = 25.0
    first_layer_speed: float = 20.0
    z_speed: float = 10.0
    retract_length: float = 1.0
    retract_speed: float = 35.0
    retract_min_travel: float = 2.0
    z_hop: float = 0.0
    elephant_foot_compensation: float = 0.0
    relative_e: bool = False
    arc_fitting: bool = False
    arc_max_segment: float = 1.0
    arc_min_segment: float = 0.1
    arc_segments_per_circle: int = 72
    remaining_times: bool = False
    thumbnails: tuple[tuple[int, int], ...] = ()
    start_gcode: str = _START
    end_gcode: str = _END

    @property
    def z_move_speed(self) -> float:
        """mm/s of the slicer's own Z moves (layer changes, z-hops, the default templates' lifts):
        ``z_speed``, at most the firmware's ``max_feedrate`` z, which would cap it anyway."""
        return min(self.z_speed, self.max_feedrate[2])

    @property
    def retract_move_speed(self) -> float:
        """mm/s of the slicer's retractions and primes: ``retract_speed``, at most the firmware's
        ``max_feedrate`` e, which would cap it anyway (Marlin's stock E25 against a 35 mm/s retraction)."""
        return min(self.retract_speed, self.max_feedrate[3])


@dataclass(frozen=True)
class Material:
    name: str
    density: float
    min_wall_slope: float
    nozzle_temperature: float = 210.0
    first_layer_nozzle_temperature: float = 0.0
    bed_temperature: float = 60.0
    first_layer_bed_temperature: float = 0.0
    fan_speed: float = 100.0
    bridge_fan_speed: float = 100.0
    disable_fan_first_layers: int = 1
    max_volumetric_speed: float = 15.0
    extrusion_multiplier: float = 1.0
    retract_length: float = -1.0
    min_layer_time: float = 5.0         # PrusaSlicer's slowdown_below_layer_time (and its default)
    min_print_speed: float = 10.0       # ... and min_print_speed

    @property
    def first_layer_nozzle(self) -> float:
        return self.first_layer_nozzle_temperature or self.nozzle_temperature

    @property
    def first_layer_bed(self) -> float:
        return self.first_layer_bed_temperature or self.bed_temperature


DEFAULT_MATERIAL = "pla"
DEFAULT_PRINTER = "generic-marlin"



def profiles_dir() -> Path:
    """The bundled profiles: ``slicer/bundled`` in an installed wheel (setup.cfg puts the project's
    ``profiles/`` there), else ``profiles/`` beside the package (a source tree, an editable install)."""
    here = Path(__file__).resolve().parent
    installed = here / "bundled"
    return installed if installed.is_dir() else here.parent / "profiles"


def available(kind: str) -> list[str]:
    return sorted(p.stem for p in (profiles_dir() / kind).glob("*.toml"))


def _number(val) -> bool:
    """A finite int or float (an int too large for a float, valid TOML, is none)."""
    if isinstance(val, int) and not isinstance(val, bool):
        return abs(val) <= 1e308
    return isinstance(val, float) and math.isfinite(val)


THUMBNAIL_PX = (16, 640)


def thumbnail_sizes(text: str) -> tuple[tuple[int, int], ...] | None:
    """``"160x120,16x16"`` -> ((160, 120), (16, 16)); "" -> (); None where a size is malformed or out of
    range (PrusaSlicer's ``thumbnails`` syntax)."""
    out = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        w, sep, h = part.lower().partition("x")
        if not (sep and w.isdigit() and h.isdigit()):
            return None
        size = (int(w), int(h))
        if not all(THUMBNAIL_PX[0] <= v <= THUMBNAIL_PX[1] for v in size):
            return None
        out.append(size)
    return tuple(out)


def _value(path: Path, key: str, val, kind: str, check, what: str):
    def bad(need):
        shown = repr(val)
        if len(shown) > 60:                 # a 330-digit integer, say
            shown = f"{shown[:20]}... ({len(shown)} characters)"
        raise UserError(f"{path}: key '{key}' = {shown} must be {need}")
    if kind in ("str", "line", "template"):
        if not isinstance(val, str):
            bad("a string")
        if kind == "line" and any(c < " " or c == "\x7f" for c in val):
            bad("one line of text (it goes into the G-code's header comments)")
        if kind == "template":
            _check_template(path, key, val)
        return val
    if kind == "bool":
        if not isinstance(val, bool):
            bad("true or false")
        return val
    if kind == "sizes":
        sizes = thumbnail_sizes(val) if isinstance(val, str) else None
        if sizes is None:
            bad(f"sizes in pixels, WIDTHxHEIGHT, comma-separated, each {THUMBNAIL_PX[0]} to {THUMBNAIL_PX[1]} "
                "(e.g. \"160x120\"; \"\": none)")
        return sizes
    if kind == "int":
        if not isinstance(val, int) or isinstance(val, bool) or not check(val):
            bad(what)
        return val
    if kind == "float":
        if not _number(val) or not check(val):
            bad(what)
        return float(val)
    n = int(kind[-1])
    if not isinstance(val, list) or len(val) != n or not all(_number(v) and check(v) for v in val):
        bad(what)
    return tuple(float(v) for v in val)


def _check_template(path: Path, key: str, text: str) -> None:
    try:
        parts = [(name, spec, conv) for _, name, spec, conv in string.Formatter().parse(text) if name is not None]
    except ValueError as exc:
        raise UserError(f"{path}: key '{key}': bad template ({exc}; write literal braces as {{{{ and }}}})") from None
    for name, spec, conv in parts:          # str.format would apply them to the text of the value
        if spec or conv:
            raise UserError(f"{path}: key '{key}': placeholder {{{name}{'!' + conv if conv else ''}"
                            f"{':' + spec if spec else ''}}} has a format spec or conversion; placeholders are "
                            f"names only (write {{{name}}})")
    names = {name for name, _, _ in parts}
    unknown = names - set(TEMPLATE_KEYS)
    if unknown:
        raise UserError(f"{path}: key '{key}': unknown placeholder(s) {', '.join('{' + n + '}' for n in sorted(unknown))}"
                        f" (known: {', '.join(TEMPLATE_KEYS)})")


def _read(kind: str, ref: str, cls, keys: dict) -> tuple[Path, dict]:
    # A bundled name (with or without .toml), else the file at that path, whatever its name ends with.
    bundled = available(kind)
    name = ref[:-5] if ref.lower().endswith(".toml") else ref
    path = Path(ref)
    if ref in bundled or (name in bundled and not path.is_file()):
        path = profiles_dir() / kind / f"{name}.toml"
    if not path.is_file():
        raise UserError(f"{kind[:-1]} profile '{ref}' not found (bundled: {', '.join(bundled)}; "
                        "or give the path of a TOML file)")
    try:
        data = tomllib.loads(path.read_text())
    except ValueError as exc:           # TOMLDecodeError, UnicodeDecodeError, an integer of over 4300 digits
        raise UserError(f"{path}: not valid TOML ({exc})") from None
    unknown = set(data) - set(keys)
    if unknown:
        raise UserError(f"{path}: unknown key(s) {', '.join(sorted(unknown))} (see profiles/README.md)")
    missing = [f.name for f in fields(cls) if f.default is MISSING and f.name not in data]
    if missing:
        raise UserError(f"{path}: missing key(s) {', '.join(missing)} (see profiles/README.md)")
    out = {k: _value(path, k, v, *keys[k]) for k, v in data.items()}
    return path, out


def load_printer(ref: str) -> Printer:
    path, d = _read("printers", ref, Printer, _PRINTER_KEYS)
    if d["firmware"] != "marlin2":
        raise UserError(f"{path}: firmware '{d['firmware']}' is not supported (use marlin2)")
    return Printer(**d)


def load_material(ref: str) -> Material:
    return Material(**_read("materials", ref, Material, _MATERIAL_KEYS)[1])


def theta_star(printer: Printer | None, material: Material | None) -> float | None:
    """The foam's theta*: the stricter of the printer's and the material's min_wall_slope."""
    vals = [p.min_wall_slope for p in (printer, material) if p is not None]
    return max(vals) if vals else None
