"""The user's cache (slicer/cache.py): foams' measured densities kept between runs, safely."""

import subprocess
import sys

import pytest
from cache_env import cache_env

from slicer import cache, foam
from slicer.mesh import box_mesh, write_stl


@pytest.fixture
def counted(monkeypatch, tmp_path):
    """A fresh cache folder, and the number of probes really labelled."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    calls = []
    real = foam.infill_density

    def probe(f, spacing):
        calls.append(f.settings)
        return real(f, spacing)

    monkeypatch.setattr(foam, "infill_density", probe)
    return calls


def test_a_foams_density_is_measured_once_and_read_back_after(counted, tmp_path):
    a = foam.make_foam("cone", {"label": "0.2"}, density=0.2)
    b = foam.make_foam("cone", {"label": "0.2"}, density=0.2)
    assert len(counted) == 1                                    # the second read it
    assert a.settings == b.settings
    (kept,) = (tmp_path / "foamslicer" / "density").iterdir()
    assert kept.suffix == ".txt" and float(cache.load("density", kept.name)) > 0
    foam.make_foam("cone", {"label": "0.2", "mu": "0.4"}, density=0.2)       # another foam: measured
    foam.make_foam("knearest", {}, density=0.2)                # probed again at the cells it finds (not scale-free)
    assert len(counted) == 5
    foam.make_foam("cone", {"label": "0.2"}, density=0.3)       # another density, the same probe
    assert len(counted) == 5
    foam.make_foam("knearest", {}, density=0.2)                # every probe of it read back
    assert len(counted) == 5


def test_a_changed_slicer_does_not_read_an_old_density(counted, monkeypatch):
    foam.make_foam("cone", {"label": "0.2"}, density=0.2)
    monkeypatch.setattr(cache, "source_digest", lambda: "another version of the slicer")
    foam.make_foam("cone", {"label": "0.2"}, density=0.2)
    assert len(counted) == 2


# Files that are not what cache.store wrote: an older slicer's, with no header (0 gave a 2 mm cell, twice
# the print time, 1e308 an OverflowError); the file cut short (0.5811... read as 0.5 chose a 5 mm cell
# instead of 5.811, silently), or its value edited under the header.
_RAW = (b"", b"not a number", b"nan", b"-1.0", b"inf", b"0", b"0.0", b"1e308", b"5000", b"0.5")


@pytest.mark.parametrize("damage", [
    *(lambda _, raw=raw: raw for raw in _RAW),
    lambda whole: whole[:-15], lambda whole: whole[:-1], lambda whole: whole[:len(whole) // 2],
    lambda whole: whole[:-3] + b"999",
], ids=[*(f"raw {raw!r}" for raw in _RAW), "cut to 0.5", "cut by a byte", "cut in half", "edited"])
def test_a_damaged_density_is_measured_again(counted, tmp_path, damage):
    want = foam.make_foam("cone", {"label": "0.2"}, density=0.2).settings
    (kept,) = (tmp_path / "foamslicer" / "density").iterdir()
    kept.write_bytes(damage(kept.read_bytes()))
    assert foam.make_foam("cone", {"label": "0.2"}, density=0.2).settings == want
    assert len(counted) == 2
    assert float(cache.load("density", kept.name)) > 0         # and kept again, whole


def test_a_kept_file_is_read_back_only_whole(monkeypatch, tmp_path):
    """cache.load gives what cache.store kept, and None for the file cut at any length, a byte of it
    changed, or one that another program wrote there; nothing half-written is left in the folder."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    data = bytes(range(256)) * 4 + b"\n\n"
    cache.store("kernels", "x.bin", data)
    assert cache.load("kernels", "x.bin") == data
    (kept,) = (tmp_path / "foamslicer" / "kernels").iterdir()
    whole = kept.read_bytes()
    for cut in range(len(whole)):
        kept.write_bytes(whole[:cut])
        assert cache.load("kernels", "x.bin") is None, cut
    for at in (0, 20, len(whole) - 1):
        kept.write_bytes(whole[:at] + bytes([whole[at] ^ 1]) + whole[at + 1:])
        assert cache.load("kernels", "x.bin") is None, at
    kept.write_bytes(data)
    assert cache.load("kernels", "x.bin") is None
    cache.store("kernels", "x.bin", b"")
    assert cache.load("kernels", "x.bin") == b""
    assert [p.name for p in kept.parent.iterdir()] == ["x.bin"]


def test_a_cache_that_cannot_be_written_is_no_error(counted, tmp_path):
    (tmp_path / "foamslicer").write_text("a file where the cache folder would go")
    a = foam.make_foam("cone", {"label": "0.2"}, density=0.2)
    b = foam.make_foam("cone", {"label": "0.2"}, density=0.2)
    assert a.settings == b.settings and len(counted) == 2


def test_a_foam_with_fields_is_measured_as_the_foam_of_its_constant_parameters(counted):
    """The cell of a foam with fields that vary is chosen on the foam without them (the fields read
    on the probe's square would describe another place than the part): it shares the kept density
    with that foam, whatever its fields, and gets the same cell. A field of one value everywhere is
    that parameter (``mu=0.4`` is ``--mu 0.4``): its foam's density, measured once, and cell."""
    from slicer.fields import parse_field_arg

    plain = foam.make_foam("cone", {"label": "0.2"}, density=0.2)
    graded = foam.make_foam("cone", {"label": "0.2"},
                            dict([parse_field_arg("mu=linear from=0,0,0 to=10,0,0 values=0.3,0.8")]), density=0.2)
    assert graded.settings == plain.settings and graded.fields
    assert len(counted) == 1
    const = foam.make_foam("cone", {"label": "0.2"}, dict([parse_field_arg("mu=0.4")]), density=0.2)
    param = foam.make_foam("cone", {"label": "0.2", "mu": "0.4"}, density=0.2)
    assert const.settings.cell == param.settings.cell != plain.settings.cell and const.fields
    assert len(counted) == 2


@pytest.mark.parametrize("command", [["slice", "STL", "--threads", "1", "-o", "OUT"], ["devices"]])
def test_commands_run_where_the_users_cache_cannot_be_written(tmp_path, command):
    """$XDG_CACHE_HOME a file (a read-only home, say): a slice still works, its kernels compiled
    in a temporary folder of its own, removed at its end (it ended in pyopencl's traceback from
    making its invoker cache's folder, or in "no OpenCL platform found" from PoCL's), and the same
    G-code as with a cache."""
    stl, out, tmp = tmp_path / "cube.stl", tmp_path / "x.gcode", tmp_path / "tmp"
    write_stl(str(stl), box_mesh((6.0, 6.0, 1.0)))
    tmp.mkdir()
    (tmp_path / "home").write_text("a file where the cache folder would go")
    env = {**cache_env(tmp_path / "home"), "TMPDIR": str(tmp)}
    env.pop("POCL_CACHE_DIR")
    argv = [{"STL": str(stl), "OUT": str(out)}.get(a, a) for a in command]
    run = subprocess.run([sys.executable, "-m", "slicer.cli", *argv, "-q"] if "slice" in argv else
                         [sys.executable, "-m", "slicer.cli", *argv], env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0 and run.stderr == "", run.stderr
    assert list(tmp.iterdir()) == []
    if "slice" in argv:
        again = tmp_path / "again.gcode"
        assert subprocess.run([sys.executable, "-m", "slicer.cli", *argv[:-1], str(again), "-q"],
                              env=cache_env(tmp_path / "cache"), timeout=600).returncode == 0
        assert again.read_bytes() == out.read_bytes()
    else:
        assert "Portable Computing Language" in run.stdout


def test_a_slice_is_the_same_with_its_density_read_back(tmp_path):
    """Byte-identical G-code from a cold cache and from the warm one the first run left."""
    stl = tmp_path / "cube.stl"
    write_stl(str(stl), box_mesh((8.0, 8.0, 2.0)))
    env = cache_env(tmp_path / "cache")
    outs = []
    for k in range(2):
        out = tmp_path / f"{k}.gcode"
        run = subprocess.run([sys.executable, "-m", "slicer.cli", "slice", str(stl), "--foam", "cone", "-q",
                              "--threads", "1", "-o", str(out)], env=env, capture_output=True, text=True,
                             timeout=300)
        assert run.returncode == 0, run.stderr
        outs.append(out.read_bytes())
    assert len(list((tmp_path / "cache" / "foamslicer" / "density").iterdir())) == 1
    assert outs[0] == outs[1]
