"""The firmware a G-code file was sliced for, as its slicer's settings say: the machine limits that
PrusaSlicer's own estimate plans with, and the kind of firmware (Marlin 2, Marlin 1, RepRapFirmware).
``foamslicer estimate`` without ``--printer`` and ``foamslicer postprocess`` (retiming the file it
writes) both plan with these, so their figures for one file agree."""

from __future__ import annotations

import math

from .estimate import MachineLimits

__all__ = ["file_limits"]

# PrusaSlicer's flavors whose machine limits its own estimate uses (GCodeProcessor::apply_config)
_LIMIT_FLAVORS = ("marlin", "marlin2", "reprapfirmware")


def file_limits(cfg: dict[str, str]) -> tuple[MachineLimits, str, list[str]]:
    """The limits of a file estimated without a printer profile: Marlin 2.1's defaults, or the
    machine limits of the slicer's settings (``cfg``, PrusaSlicer's names: the first of each
    normal,silent pair) where its own estimate uses them; the firmware's kind from its
    ``gcode_flavor``: Marlin 1 (``marlin``) and RepRapFirmware plan with jerk, RepRapFirmware's
    M203/M566 are in mm/min; for another, the file's jerk or junction deviation decides
    (``MachineLimits.junction_from_file``). Also the limits in words, and notes for the report."""
    lim, notes = MachineLimits(), []
    flavor, usage = cfg.get("gcode_flavor", ""), cfg.get("machine_limits_usage", "")

    def num(key: str, old: float, positive: bool = True) -> float:
        try:
            v = float(cfg.get(key, "").split(",")[0])
        except ValueError:
            return old
        return v if math.isfinite(v) and (v > 0 or not positive and v >= 0) else old

    def axes(what: str, old, positive: bool = True):
        return tuple(num(f"machine_max_{what}_{a}", v, positive) for a, v in zip("xyze", old))

    own = flavor in _LIMIT_FLAVORS and usage in ("emit_to_gcode", "time_estimate_only")
    if own:
        lim.max_feedrate = axes("feedrate", lim.max_feedrate)
        lim.max_acceleration = axes("acceleration", lim.max_acceleration)
        lim.jerk = axes("jerk", lim.jerk, positive=False)
        lim.acceleration = num("machine_max_acceleration_extruding", lim.acceleration)
        lim.retract_acceleration = num("machine_max_acceleration_retracting", lim.retract_acceleration)
        lim.travel_acceleration = (lim.acceleration if flavor == "marlin"      # Marlin 1: no travel's own
                                   else num("machine_max_acceleration_travel", lim.travel_acceleration))
        if flavor != "reprapfirmware":              # (RepRapFirmware has no minimum feedrates)
            lim.minimum_feedrate = num("machine_min_extruding_rate", 0.0, positive=False)
            lim.min_travel_feedrate = num("machine_min_travel_rate", 0.0, positive=False)
        lim.junction_deviation = num("machine_max_junction_deviation", 0.0) or None    # none set: jerk
        notes.append(f"the machine limits are those of the slicer's settings at the file's end (machine_max_*, "
                     f"machine_limits_usage = {usage}), then the file's own M201-M205 lines: give --printer "
                     "for your printer's own")
    if flavor == "reprapfirmware":
        lim.reprapfirmware, lim.junction_deviation = True, None
        notes.append("RepRapFirmware G-code (gcode_flavor = reprapfirmware): M203 and M566 (jerk) read in mm/min, "
                     "junctions planned with jerk (M566), as RepRapFirmware and PrusaSlicer's estimate do")
    elif flavor == "marlin":
        lim.junction_deviation = None
        notes.append("Marlin 1 G-code (gcode_flavor = marlin): junctions planned with classic jerk, as Marlin 1 "
                     "and PrusaSlicer's estimate do")
    else:
        lim.junction_from_file = True
    how = (f"junction deviation {lim.junction_deviation:g} mm" if lim.junction_deviation is not None
           else "classic jerk {:g}/{:g} mm/s".format(*lim.jerk[:2]))
    if own:
        return lim, f"the slicer's machine limits in the file ({flavor}): {how}, {lim.acceleration:g} mm/s²", notes
    return lim, f"Marlin 2.1's defaults: {how}, {lim.acceleration:g} mm/s²", notes
