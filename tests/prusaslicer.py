"""PrusaSlicer as the reference for tests and benchmarks: slice a mesh with its CLI, read its estimate.

The tests that use it run in CI, which installs PrusaSlicer (``apt-get install prusa-slicer``); where
it is missing, :func:`slice_mesh` raises :class:`PrusaSlicerMissing`, so those tests fail (not skip).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from printer.gcodeinfo import read_info
from slicer.mesh import Mesh, write_stl

PRUSA_SLICER = shutil.which("prusa-slicer")
# Marlin 2 G-code with the machine limits written into it (M201/M203/M204/M205), on a 200 mm bed.
BASE_OPTIONS = ("-g", "--gcode-flavor", "marlin2", "--machine-limits-usage", "emit_to_gcode", "--center", "100,100")


class PrusaSlicerMissing(RuntimeError):
    pass


def slice_mesh(mesh: Mesh, folder: Path, name: str, *options: str) -> Path:
    """Write ``mesh`` as ``folder/name.stl``, slice it with ``prusa-slicer`` and return the G-code's path."""
    if PRUSA_SLICER is None:
        raise PrusaSlicerMissing("prusa-slicer is not on PATH: install it (Debian: apt-get install -y prusa-slicer); "
                                 "the estimator is checked against its G-code")
    stl, out = Path(folder) / f"{name}.stl", Path(folder) / f"{name}.gcode"
    write_stl(stl, mesh)
    run = subprocess.run([PRUSA_SLICER, *BASE_OPTIONS, *options, "-o", str(out), str(stl)],
                         capture_output=True, text=True, timeout=300, check=False)
    if run.returncode != 0 or not out.exists():
        tail = "\n".join(line for line in run.stdout.splitlines()[-5:] + run.stderr.splitlines()[-5:]
                         if "[trace]" not in line)
        raise RuntimeError(f"prusa-slicer failed on {stl} with {options}: {tail}")
    return out


def prusa_estimate(gcode: Path) -> float:
    """PrusaSlicer's own estimate (``; estimated printing time (normal mode) = ...``), seconds."""
    est = read_info(str(gcode)).estimate_s
    if est is None:
        raise RuntimeError(f"{gcode}: no PrusaSlicer time estimate in the file")
    return est
