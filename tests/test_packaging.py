"""The wheel a user installs with ``pip install foamslicer`` (not the editable install of a clone):
everything the commands read from the package travels in it, and its bundled profiles are found
wherever it is installed, from any folder."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _tracked(pattern: str) -> list[str]:
    return sorted(str(p.relative_to(ROOT)) for p in ROOT.glob(pattern))


def test_the_wheel_holds_the_profiles_kernels_and_demo_part_and_finds_its_profiles(tmp_path):
    """A wheel installed elsewhere had no printer or material profiles (``printer profile
    'generic-marlin' not found (bundled: ; ...)``): they lay beside the package in a clone only."""
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(tmp_path / "dist"), str(ROOT)], capture_output=True, text=True,
                           cwd=tmp_path, check=False)
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("foamslicer-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    profiles = _tracked("profiles/*/*.toml")
    assert len(profiles) >= 9
    assert {"slicer/bundled/" + p.removeprefix("profiles/") for p in profiles} <= names
    assert set(_tracked("kernels/*.cl")) | set(_tracked("slicer/data/*.stl")) <= names
    assert any(n.endswith("/LICENSE") for n in names)
    # Installed on its own (its dependencies those of this environment), run from another folder.
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)
    probe = ("import slicer, slicer.profiles as p; print(slicer.__file__); "
             "print(' '.join(p.available('printers') + p.available('materials'))); "
             "print(p.load_printer('prusa-mk3s').name, p.load_material('ninjaflex85a').name)")
    env = dict(os.environ, PYTHONPATH=str(site))
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=tmp_path, env=env,
                         check=False)
    assert run.returncode == 0, run.stderr[-2000:]
    where, found, loaded = run.stdout.splitlines()
    assert Path(where).is_relative_to(site)
    assert found.split() == [Path(p).stem for p in _tracked("profiles/printers/*.toml")] + \
        [Path(p).stem for p in _tracked("profiles/materials/*.toml")]
    assert loaded.startswith("Prusa")
