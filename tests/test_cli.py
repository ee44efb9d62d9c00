"""The foam CLI end to end: real files, real OpenCL, exit codes and one-line errors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from slicer.cli import main, parse_z
from slicer.errors import UserError


def run(*argv, env=None):
    return subprocess.run([sys.executable, "-m", "slicer.cli", *argv], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=300)


def test_foam_paths_writes_one_feature_per_layer(tmp_path):
    out = tmp_path / "paths.geojson"
    fields = tmp_path / "f.toml"
    fields.write_text('[mu]\ntype = "linear"\nfrom = [0, 0, 0]\nto = [0, 0, 2]\nvalues = [0.4, 0.8]\n')
    rc = main(["foam", "paths", "--foam", "cone", "--theta", "45", "--mu", "0.6", "--sigma", "1", "--zeta", "0",
               "--k", "8", "--cell", "2.0", "--box", "0,0,12,10", "--z", "0.2:2:0.2", "--label", "0.05",
               "--fields", str(fields), "--out", str(out), "--quiet"])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["type"] == "FeatureCollection"
    feats = doc["features"]
    assert [f["properties"]["z"] for f in feats] == pytest.approx([0.2 * i for i in range(1, 11)])
    for f in feats:
        assert f["geometry"]["type"] == "MultiLineString"
        pts = np.vstack([np.array(line) for line in f["geometry"]["coordinates"]])
        assert pts[:, 0].min() >= -1e-9 and pts[:, 0].max() <= 12 + 1e-9
        assert pts[:, 1].min() >= -1e-9 and pts[:, 1].max() <= 10 + 1e-9
        assert len(f["geometry"]["coordinates"]) > 10
    assert doc["foamslicer"]["foam"] == "cone" and "field mu" in doc["foamslicer"]
    # Same input, same bytes.
    out2 = tmp_path / "again.geojson"
    assert main(["foam", "paths", "--box", "0,0,12,10", "--z", "0.2:2:0.2", "--fields", str(fields),
                 "--out", str(out2), "-q"]) == 0
    assert out2.read_bytes() == out.read_bytes()


def test_foam_preview_draws_cells_and_paths(tmp_path):
    out = tmp_path / "layer.png"
    assert main(["foam", "preview", "--box", "0,0,10,10", "--z", "3", "--out", str(out), "-q"]) == 0
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] == img.shape[1] > 500
    colors = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colors) > 20                                   # cells in many colors
    assert np.mean(img.max(axis=2) < 60) > 0.02               # and dark paths


def test_foam_check_and_devices(capsys):
    assert main(["foam", "check", "--box", "0,0,10,10", "--z", "0:10:1", "--mu", "0.3"]) == 0
    assert "fabricable" in capsys.readouterr().out
    assert main(["devices"]) == 0
    assert "Portable Computing Language" in capsys.readouterr().out


@pytest.mark.parametrize("profiles, fabricable", [(["--printer", "prusa-mk3s"], False),
                                                 (["--printer", "prusa-mk3s", "--material", "pla"], False),
                                                 (["--printer", "prusa-mk3s", "--theta-star", "40"], True),
                                                 (["--material", "ninjaflex85a"], False), ([], False)])
def test_theta_star_is_the_stricter_of_the_printer_and_the_material_printed(capsys, profiles, fabricable):
    """θ* is the larger min_wall_slope of the printer and the material, the default one (PLA, 45°)
    where only the printer is named: the MK3S's 40° alone once let a 42° foam through, whose walls
    PLA does not print unsupported; --theta-star says otherwise."""
    rc = main(["foam", "check", "--box", "0,0,10,10", "--z", "0:4:1", "--theta", "42", *profiles])
    out, err = capsys.readouterr()
    assert (rc, "fabricable" in out) == ((0, True) if fabricable else (2, False)), err
    assert fabricable or "theta = 42.0 is out of range" in err


@pytest.mark.parametrize("argv, message", [
    (["--mu", "1.5"], "mu = 1.5 is out of range"),
    (["--theta", "30"], "theta = 30.0 is out of range"),
    (["--theta", "89.99"], "theta = 89.99 is out of range (degrees, theta* = 45.0 <= theta <= 89"),
    (["--theta-star", "89.9"], "theta_star = 89.9 is out of range"),
    (["--k", "two"], "not an integer"),
    (["--foam", "gyroid"], "unknown foam 'gyroid'"),
    (["--box", "5,5,1,1"], "empty box"),
    (["--z", "3:1:0.2"], "STOP >= START"),
    (["--z", "nan"], "--z 'nan' needs 1 to 100000 finite numbers"),
    (["--z", "0:inf:1"], "--z 0:inf:1: START:STOP:STEP are finite numbers"),
    (["--label", "0.0001", "--box", "0,0,400,400", "--cell", "2"], "would not fit in memory"),
    (["--foam-param", "nope=1"], "unknown foam parameter 'nope'"),
    (["--seed", "4294967296"], "seed = 4294967296 is out of range (an integer 0..2147483647)"),
    (["--seed", "-5"], "seed = -5 is out of range"),
    (["--cell", "1162"], "cell = 1162.0 is out of range (mm, 0 < cell <= 1000)"),      # once "(mm, > 0)"
    (["--seed", "99999999999999999999"], "seed = 99999999999999999999 is out of range"),
    (["--field", "mu=linear from=0,0,0 to=10,0,0 values=0.3,1.4"], "outside the fabricable range"),
    (["--field", "mu=linear from=0,0,0 to=10,0,0 values=0.3,0.8", "--sigma", "0.5",
      "--field", "zeta=linear from=0,0,0 to=0,10,0 values=0,90"], "leaves the fabricable family"),
    (["--fields", "missing.toml"], "missing.toml"),
])
def test_bad_input_gives_one_line_exit_2_and_no_output(tmp_path, argv, message):
    out = tmp_path / "out.geojson"
    res = run("foam", "paths", "--z", "1", "--out", str(out), *argv)
    assert res.returncode == 2
    assert message in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert not out.exists() and not list(tmp_path.iterdir())


@pytest.mark.parametrize("command, name, fix", [("preview", "layer.jpg", "layer.png"),
                                                ("paths", "paths.png", "paths.geojson")])
def test_foam_outputs_named_for_another_format_are_refused(tmp_path, capsys, command, name, fix):
    """A picture named .jpg would hold PNG data, paths named .png GeoJSON: refused before any work."""
    out = tmp_path / name
    assert main(["foam", command, "--z", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--out" in err and fix in err, err
    assert not out.exists()


@pytest.mark.parametrize("argv, env, message", [
    (["--device", "bogus"], {}, "--device bogus: no OpenCL device matches"),
    ([], {"FOAMSLICER_DEVICE": "bogus"}, "FOAMSLICER_DEVICE=bogus: no OpenCL device matches"),
    (["--printer", ""], {}, "printer profile '' not found"),
    (["--material", ""], {}, "material profile '' not found"),
    ([""], {}, "the model's path is empty"),
])
def test_a_slice_names_the_setting_it_cannot_use(tmp_path, argv, env, message):
    """An OpenCL device that matches none, named where the user named it (the environment's
    FOAMSLICER_DEVICE once read as --device); an empty profile or model name (once the defaults,
    silently): one line, exit 2, no file."""
    out = tmp_path / "o.gcode"
    res = run("slice", *argv, "-q", "-o", str(out), env=env)
    assert res.returncode == 2 and message in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not out.exists()


def test_malformed_fields_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[mu\ntype = 3\n")
    res = run("foam", "preview", "--fields", str(bad), "--out", str(tmp_path / "x.png"))
    assert res.returncode == 2 and "bad.toml" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.png").exists()


def test_no_opencl_platform_names_the_fix(tmp_path):
    res = run("foam", "paths", "--z", "1", "--out", str(tmp_path / "o.geojson"),
              env={"OCL_ICD_VENDORS": str(tmp_path / "none")})
    assert res.returncode == 2
    assert "no OpenCL platform" in res.stderr and "pocl-binary-distribution" in res.stderr
    assert not (tmp_path / "o.geojson").exists()


@pytest.mark.parametrize("argv", [[], ["--threads", "1"], ["--foam", "none"], ["--foam", "knearest"]])
def test_a_slice_without_pyopencl_names_the_fix(tmp_path, argv):
    """pyopencl that cannot be imported: one line that says what to install, exit code 2, no file,
    whichever foam and however many workers (the layers' code imports it in many places)."""
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "pyopencl.py").write_text(          # (as Python says of a module not there)
        'raise ModuleNotFoundError("No module named pyopencl", name="pyopencl")\n')
    out = tmp_path / "o.gcode"
    path = os.pathsep.join([str(tmp_path / "lib"), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    res = run("slice", "-q", "-o", str(out), *argv, env={"PYTHONPATH": path})
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip() == "foamslicer: error: pyopencl is not installed (No module named pyopencl): pip install pyopencl"
    assert not out.exists() and not any(p.name != "lib" for p in tmp_path.iterdir())


def test_unknown_device(tmp_path):
    res = run("foam", "paths", "--z", "1", "--device", "quantum", "--out", str(tmp_path / "o.geojson"))
    assert res.returncode == 2 and "no OpenCL device matches" in res.stderr
    # No GPU under PoCL: the message names the setting the user gave, the option or the variable.
    res = run("foam", "paths", "--z", "1", "--out", str(tmp_path / "o.geojson"), env={"FOAMSLICER_DEVICE": "gpu"})
    assert res.returncode == 2 and "FOAMSLICER_DEVICE=gpu: no OpenCL GPU device" in res.stderr
    assert "use FOAMSLICER_DEVICE with one of those" in res.stderr and "--device" not in res.stderr
    res = run("foam", "paths", "--z", "1", "--out", str(tmp_path / "o.geojson"), "--device", "gpu")
    assert res.returncode == 2 and "--device gpu: no OpenCL GPU device" in res.stderr
    # foam check needs no device, but one that is not there is still refused (it reported "fabricable").
    res = run("foam", "check", "--device", "9:9")
    assert res.returncode == 2 and "--device 9:9: no such platform:device" in res.stderr
    assert not (tmp_path / "o.geojson").exists()


def test_ctrl_c_stays_pythons_once_opencl_is_up():
    """PoCL's LLVM installs its own SIGINT handler with the context; the runtime puts Python's back,
    so a Ctrl-C during a kernel compile is a KeyboardInterrupt, not a compile error on stderr or a
    process killed by the signal.  Checked in a fresh interpreter: the C-level handler before and
    after the context is the same, and a SIGINT after it raises KeyboardInterrupt."""
    code = """
import ctypes, os, signal
libc = ctypes.CDLL(None)
class Action(ctypes.Structure):       # glibc's struct sigaction
    _fields_ = [("handler", ctypes.c_void_p), ("mask", ctypes.c_ulong * 16), ("flags", ctypes.c_int),
                ("restorer", ctypes.c_void_p)]
def c_handler():
    a = Action()
    assert libc.sigaction(signal.SIGINT, None, ctypes.byref(a)) == 0
    return a.handler
before = c_handler()
from slicer import runtime
runtime.get()
assert c_handler() == before, (hex(before), hex(c_handler()))
try:
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(1000):             # Python raises it at its next check
        pass
except KeyboardInterrupt:
    print("interrupted")
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 0 and res.stdout.strip() == "interrupted", res.stdout + res.stderr


def test_a_ctrl_c_wrapped_by_python_is_still_an_interrupt():
    """A KeyboardInterrupt raised while a class is made (a dataclass field's __set_name__, in a
    module imported on first use) reaches main wrapped in a RuntimeError on Python 3.11: main still
    takes it for Ctrl-C (one line, 130), and any other error for what it is."""
    from slicer.cli import _cut_by_ctrl_c

    class Cut:
        def __set_name__(self, owner, name):
            raise KeyboardInterrupt

    try:
        type("Made", (), {"field": Cut()})
    except BaseException as exc:            # RuntimeError caused by it (3.11), or itself (3.12+)
        caught = exc
    assert _cut_by_ctrl_c(caught)
    assert not _cut_by_ctrl_c(RuntimeError("a bug"))
    try:
        try:
            raise ValueError("first")
        except ValueError:
            raise RuntimeError("then") from None
    except RuntimeError as exc:
        assert not _cut_by_ctrl_c(exc)


def test_a_handled_ctrl_c_exits_130_under_python_m(tmp_path):
    """A Ctrl-C that lands in a string exec (as dataclasses makes every class's methods, in modules
    imported on first use) is handled by main (one line, 130), but CPython notes it as unhandled, and
    under ``python -m`` that note made the process die by SIGINT (status -2) after the line, about one
    Ctrl-C in ten in the first quarter second of a slice.  Here the SIGINT is sent from inside such an
    exec, run as ``python -m`` does."""
    (tmp_path / "ctrlc_probe.py").write_text(f"""
import sys
from slicer import cli, profiles

def interrupted(*args, **kwargs):
    exec("import os, signal\\nos.kill(os.getpid(), signal.SIGINT)\\nfor _ in range(10000): pass")

profiles.load_printer = interrupted
sys.exit(cli.main(["slice", "-o", {str(tmp_path / "x.gcode")!r}]))
""")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.path.dirname(os.path.dirname(__file__))])}
    res = subprocess.run([sys.executable, "-m", "ctrlc_probe"], capture_output=True, text=True, env=env,
                         timeout=120, check=False)
    assert res.returncode == 130 and res.stderr == "foamslicer: interrupted\n", (res.returncode, res.stderr)
    assert not list(tmp_path.glob("*.gcode"))


def test_z_ranges():
    assert parse_z("0.2:1:0.2") == [0.2, 0.4, 0.6, 0.8, 1.0]
    assert parse_z("5") == [5.0]
    assert parse_z("1,2.5") == [1.0, 2.5]
    assert len(parse_z("0:99999:1")) == 100000


@pytest.mark.parametrize("text, message", [
    ("0.2:1e308:0.2", "--z 0.2:1e308:0.2: over 1e+308 layers is too many (at most 100000)"),
    ("-1e308:1e308:1", "over 1e+308 layers"),
    ("0:1e308:1", "--z 0:1e308:1: about 1e+308 layers is too many"),
    ("0:100000:1", "--z 0:100000:1: 100001 layers is too many"),
])
def test_a_z_range_of_too_many_layers_says_how_many_readably(text, message):
    """A span over 1e308 gave an OverflowError traceback; 0:1e308:1 quoted a 309-digit count."""
    with pytest.raises(UserError) as err:
        parse_z(text)
    assert message in str(err.value) and len(str(err.value)) < 100, str(err.value)


@pytest.mark.parametrize("argv, message", [
    (["--infill-density", "1.0000001"], "--infill-density 1.0000001 is out of range (0 to 1"),
    (["--min-layer-time", "600.0000001"], "--min-layer-time 600.0000001 is out of range (0 to 600 s"),
])
def test_a_value_just_out_of_range_is_quoted_unrounded(tmp_path, capsys, argv, message):
    """"--infill-density 1 is out of range (0 to 1)": the value was rounded to the limit."""
    out = tmp_path / "o.gcode"
    assert main(["slice", "-q", "--threads", "1", "-o", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_foam_preview_help_asks_for_one_height(capsys):
    from slicer import cli

    preview = _help(cli.build_parser("foam"), ["foam", "preview", "--help"], capsys)
    assert "START:STOP:STEP" not in preview and "the one layer drawn" in preview
    assert "START:STOP:STEP" in _help(cli.build_parser("foam"), ["foam", "paths", "--help"], capsys)


def test_an_option_and_a_constant_field_of_the_same_parameter_are_refused(tmp_path, capsys):
    """``--mu 0.5 --field mu=0.6``: the foam took the field's 0.6 and its header said mu 0.5.  A field of
    one value everywhere is the parameter (docs/fields.md), so two values are refused as an option
    and a --foam-param are; the same value twice, and a field that varies, are not."""
    fields = tmp_path / "f.toml"
    fields.write_text("mu = 0.6\n")
    for argv, message in (
            (["--mu", "0.5", "--field", "mu=0.6"], "--mu 0.5 and --field mu=0.6 (0.6 everywhere) both set the foam's mu"),
            (["--mu", "0.5", "--fields", str(fields)], f"--mu 0.5 and the field mu of {fields} (0.6 everywhere)"),
            (["--foam-param", "zeta=10", "--field", "zeta=linear from=0,0,0 to=1,0,0 values=20,20"],
             "--foam-param zeta=10 and --field zeta=linear")):
        assert main(["foam", "check", "--z", "1", *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and "give it once" in err and len(err.splitlines()) == 1, err
    for argv in (["--mu", "0.6", "--field", "mu=0.6"], ["--mu", "0.6", "--fields", str(fields)],
                 ["--mu", "0.5", "--field", "mu=linear from=0,0,0 to=0,0,30 values=0.4,0.8"],
                 ["--mu", "0.5", "--fields", str(fields), "--field", "mu=0.5"]):     # the command line's wins
        assert main(["foam", "check", "--z", "1", *argv]) == 0, capsys.readouterr().err
        assert "fabricable" in capsys.readouterr().out


def test_knearest_foam_through_the_cli(tmp_path):
    out, png = tmp_path / "kn.geojson", tmp_path / "kn.png"
    assert main(["foam", "paths", "--foam", "knearest", "--foam-param", "stretch=4", "--box", "0,0,16,12",
                 "--field", "angle=linear from=0,0,0 to=16,0,0 values=0,90", "--z", "0.2:0.6:0.2",
                 "--printer", "prusa-mk3s", "--out", str(out), "-q"]) == 0
    feats = json.loads(out.read_text())["features"]
    assert len(feats) == 3 and all(len(f["geometry"]["coordinates"]) > 5 for f in feats)
    assert feats[0]["geometry"] == feats[2]["geometry"]          # 2D foam extruded: the same on every layer
    assert main(["foam", "preview", "--foam", "knearest", "--box", "0,0,16,12", "--z", "1", "--out", str(png),
                 "-q"]) == 0
    assert Image.open(png).size[0] == 1200
    res = run("foam", "check", "--foam", "knearest", "--theta", "50")
    assert res.returncode == 2 and "unknown foam parameter 'theta'" in res.stderr


def test_foam_connectivity_reports_per_layer(capsys):
    assert main(["foam", "connectivity", "--foam", "knearest", "--box", "0,0,20,20", "--z", "0.2,0.4"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["z"] for r in rows] == [0.2, 0.4]
    assert all(r["detached"] == 0 and r["components"] >= 1 and r["beams"] > 100 for r in rows)
    assert main(["foam", "connectivity", "--box", "0,0,20,20", "--z", "1"]) == 2
    assert "not a graph foam" in capsys.readouterr().err


def test_preview_colors_beams_by_stretch(tmp_path):
    png = tmp_path / "kn.png"
    assert main(["foam", "preview", "--foam", "knearest", "--box", "0,0,20,20", "--z", "1", "--color-by", "stretch",
                 "--field", "stretch=linear from=0,0,0 to=20,0,0 values=1,6", "--out", str(png), "-q"]) == 0
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    left, right = img[200:1000, :300], img[200:1000, -300:]
    drawn_l = left[(left.max(axis=2) < 235)]
    drawn_r = right[(right.max(axis=2) < 235)]
    assert drawn_l[:, 2].mean() > drawn_l[:, 0].mean()      # low stretch: blue
    assert drawn_r[:, 0].mean() > drawn_r[:, 2].mean()      # high stretch: red
    cone = tmp_path / "cone.png"                           # the cone foam has no beams to colour
    assert main(["foam", "preview", "--box", "0,0,10,10", "--z", "1", "--color-by", "stretch", "--out", str(cone),
                 "-q"]) == 2
    assert not cone.exists()


@pytest.mark.parametrize("command, what", [
    (lambda d: ["slice", str(d / "part.stl"), "-o", str(d / "part.stl")], "model"),
    (lambda d: ["slice", str(d / "link.stl"), "-o", str(d / "part.stl")], "model"),     # the same file by a link
    (lambda d: ["slice", str(d / "part.stl"), "--fields", str(d / "f.toml"), "-o", str(d / "f.toml")], "fields file"),
    (lambda d: ["slice", str(d / "part.stl"), "--printer", str(d / "p.toml"), "-o", str(d / "p.toml")],
     "printer profile"),
    (lambda d: ["preview", str(d / "part.gcode"), "--out", str(d / "part.gcode")], "G-code file"),
    (lambda d: ["foam", "paths", "--z", "1", "--fields", str(d / "f.toml"), "--out", str(d / "f.toml")],
     "fields file"),
], ids=["slice-model", "slice-model-by-link", "slice-fields", "slice-printer", "preview", "foam-paths-fields"])
def test_an_output_that_names_an_input_is_refused_and_the_input_kept(tmp_path, capsys, command, what):
    """``slice part.stl -o part.stl`` replaced the model with its G-code: now one line, exit 2, before any
    work, every file as it was."""
    from slicer import mesh

    mesh.write_stl(tmp_path / "part.stl", mesh.box_mesh((10, 10, 5)))
    (tmp_path / "link.stl").symlink_to(tmp_path / "part.stl")
    (tmp_path / "f.toml").write_text("density = 0.2\n")
    (tmp_path / "p.toml").write_bytes((Path(__file__).parents[1] / "profiles/printers/generic-marlin.toml").read_bytes())
    (tmp_path / "part.gcode").write_text(";LAYER:0\nG1 X1 Y1 E1\n")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert main(command(tmp_path)) == 2
    err = capsys.readouterr().err.strip()
    assert f"is the {what} this command reads" in err and len(err.splitlines()) == 1
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def _write_at_most(limit: int):
    """For a child process: writing past ``limit`` bytes of a file fails with EFBIG (RLIMIT_FSIZE,
    SIGXFSZ ignored), as writing to a full disk fails with ENOSPC."""
    import resource
    import signal

    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def test_an_output_through_a_link_or_into_a_pipe_keeps_the_link_and_the_pipe(tmp_path):
    """-o a symbolic link writes the file it points to (the link stays a link); -o a named pipe (or a
    device: /dev/stdout) writes into it as it is (renaming a temporary file over /dev/full once put a
    regular file in the device's place), the same bytes as a file gets."""
    import stat
    import threading

    plain, target, link, fifo = (tmp_path / n for n in ("plain.gcode", "target.gcode", "link.gcode", "pipe"))
    args = ("slice", "--foam", "none", "--quiet", "-o")
    assert run(*args, str(plain)).returncode == 0
    target.write_text("old")
    link.symlink_to(target)
    assert run(*args, str(link)).returncode == 0
    assert link.is_symlink() and target.read_bytes() == plain.read_bytes()
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()), daemon=True)
    reader.start()
    res = run(*args, str(fifo))
    reader.join(timeout=60)
    assert res.returncode == 0, res.stderr
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and got == [plain.read_bytes()]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.gcode", "pipe", "plain.gcode", "target.gcode"]


def test_an_output_that_cannot_be_written_is_one_line_and_leaves_nothing(tmp_path):
    """A folder that cannot be written in is the user's choice (exit 2); a disk that fills up while the
    G-code is written is not (exit 1): one line each, no traceback, no partial file, and a file edited
    in place keeps its bytes. The limit, 2 MiB, is under the outputs (3.5 and 8 MB) and over what PoCL
    writes as it builds a program (the preprocessed source, 1.1 MB); each command runs once unlimited
    first, elsewhere, so that PoCL has its kernels in its cache (a fresh compile writes more)."""
    from prusaslicer import slice_mesh

    from slicer.mesh import box_mesh

    res = run("slice", "-o", "/proc/demo.gcode", "--quiet")
    assert res.returncode == 2 and "cannot write in /proc" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    warm = tmp_path.parent / f"{tmp_path.name}-warm"
    warm.mkdir()
    assert run("slice", "-o", str(warm / "demo.gcode"), "--quiet").returncode == 0
    out = tmp_path / "demo.gcode"
    res = subprocess.run([sys.executable, "-m", "slicer.cli", "slice", "-o", str(out), "--quiet"],
                         capture_output=True, text=True, timeout=300, preexec_fn=_write_at_most(2 << 20))
    err = res.stderr.strip().splitlines()
    assert res.returncode == 1 and len(err) == 1, res.stderr[-2000:]
    assert "demo.gcode: File too large while writing; nothing was written" in err[0]
    assert list(tmp_path.iterdir()) == []
    src = slice_mesh(box_mesh((40, 40, 40)), tmp_path, "box", "--fill-density", "20%", "--layer-height", "0.3")
    before = src.read_bytes()
    assert len(before) < 1 << 20
    assert run("postprocess", str(src), "--label", "0.1", "-o", str(warm / "box.gcode"), "--quiet").returncode == 0
    res = subprocess.run([sys.executable, "-m", "slicer.cli", "postprocess", str(src), "--label", "0.1", "--quiet"],
                         capture_output=True, text=True, timeout=300, preexec_fn=_write_at_most(2 << 20))
    err = res.stderr.strip().splitlines()
    assert res.returncode == 1 and len(err) == 1 and "nothing was written" in err[0], res.stderr[-2000:]
    assert src.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.gcode", "box.stl"]


def _help(parser, argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args(argv)
    assert exit_.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("argv", [["slice"], ["foam", "paths"], ["preview"], ["postprocess"], ["estimate"],
                                  ["print"], ["printer", "send"], ["specimen"], ["lab", "import"], ["devices"]])
def test_a_commands_own_parser_is_the_whole_ones(argv, capsys):
    """main builds only the parser of the command it is given (cli.COMMANDS): the same options, help
    and defaults as the parser of every command."""
    from slicer import cli

    whole = _help(cli.build_parser(), [*argv, "--help"], capsys)
    assert _help(cli.build_parser(argv[0]), [*argv, "--help"], capsys) == whole
    assert set(cli.COMMANDS) == set(cli.build_parser()._subparsers._group_actions[0].choices)


def test_slice_starts_without_the_other_commands_modules():
    """Building slice's parser imports none of the other commands' modules (nor numpy): the fork
    server of its workers starts before the heavy imports."""
    code = ("import sys; from slicer import cli; cli.build_parser('slice'); "
            "print(sorted(m for m in ('numpy', 'slicer.postprocess', 'slicer.gcodeview', 'slicer.estimatecli', "
            "'printer.cli', 'printer.labcli', 'slicer.beamcli') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


_BLAS_PROBE = """
import os, sys
from slicer.cli import main
try:
    main(["--version"])
except SystemExit:
    pass
import numpy
print("threads:", os.environ.get("OPENBLAS_NUM_THREADS"), len(os.listdir("/proc/self/task")))
"""


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in Linux's /proc")
def test_the_command_keeps_numpy_to_one_thread_unless_the_user_says():
    """The layers run one process per core; numpy's OpenBLAS would start a thread pool per process."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", _BLAS_PROBE], capture_output=True, text=True, env=env,
                         timeout=60, check=True).stdout.split("threads:")[1].split()
    assert out == ["1", "1"]            # this process's only thread: no BLAS pool
    out = subprocess.run([sys.executable, "-c", _BLAS_PROBE], capture_output=True, text=True,
                         env={**env, "OPENBLAS_NUM_THREADS": "2"}, timeout=60, check=True).stdout.split("threads:")[1].split()
    assert out[0] == "2"


_DRIVER_PROBE = """
import atexit, sys
from slicer import cli, runtime
sys.argv = ["foamslicer", *sys.argv[1:]]
atexit.register(lambda: print("driver:", runtime.get().device.name.split("-")[0]))
sys.exit(cli.main())
"""


@pytest.mark.parametrize("argv, driver", [
    (["slice", "{part}", "--threads", "1", "-q", "-o", "{out}.gcode"], "basic"),     # a slicing command
    (["foam", "paths", "--box", "0,0,5,5", "--z", "1", "-q", "-o", "{out}.geojson"], "pthread"),
])
def test_a_slicing_command_runs_its_kernels_as_its_workers_do(tmp_path, argv, driver):
    """The commands that plan layers run their own kernels on PoCL's basic driver, as their workers
    do (slicer.layerpool); the others keep PoCL's default, whose threads share a big kernel."""
    from slicer.mesh import box_mesh, write_stl

    write_stl(tmp_path / "cube.stl", box_mesh((6.0, 6.0, 1.0)))
    words = [w.format(part=tmp_path / "cube.stl", out=tmp_path / "out") for w in argv]
    env = {k: v for k, v in os.environ.items() if k not in ("POCL_DEVICES", "FOAMSLICER_DEVICE")}
    run = subprocess.run([sys.executable, "-c", _DRIVER_PROBE, *words], capture_output=True, text=True, env=env,
                         timeout=300, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split("driver:")[1].split() == [driver]


_LEAVE_PROBE = """
import atexit, sys
from slicer import cli
class Teardown:
    def __del__(self):
        print("torn down", flush=True)
kept = Teardown()
atexit.register(lambda: print("exit handlers ran"))
sys.argv = ["foamslicer", *sys.argv[1:]]
rc = cli.main()
print("main returned", rc)
sys.exit(rc)
"""


@pytest.mark.parametrize("argv, leaves", [
    (["slice", "{part}", "--threads", "2", "-o", "{out}.gcode"], True),             # a slicing command
    (["slice", "{part}", "--printer", "no-such-printer", "-o", "{out}.gcode"], False),   # its user error
    (["foam", "paths", "--box", "0,0,5,5", "--z", "1", "-q", "-o", "{out}.geojson"], False),
])
def test_a_slicing_process_skips_the_interpreters_teardown(tmp_path, argv, leaves):
    """A slicing command's own process ends once its files are written: its exit handlers run (the
    workers' server's socket folder goes), its output is flushed, the exit status is its own, and the
    interpreter's teardown is skipped. Other commands, and errors, end as Python ends."""
    from slicer.mesh import box_mesh, write_stl

    write_stl(tmp_path / "cube.stl", box_mesh((6.0, 6.0, 1.0)))
    words = [w.format(part=tmp_path / "cube.stl", out=tmp_path / "out") for w in argv]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}     # stdout kept in a buffer
    env["TMPDIR"] = str(tmp_path)                           # where multiprocessing makes its folder
    run = subprocess.run([sys.executable, "-c", _LEAVE_PROBE, *words], capture_output=True, text=True,
                         env=env, timeout=300, check=False)
    lines = run.stdout.splitlines()
    assert "exit handlers ran" in lines, run.stderr        # printed to a pipe: flushed before the end
    if leaves:
        assert run.returncode == 0, run.stderr
        assert f"wrote {tmp_path / 'out.gcode'}: 5 layers" in run.stderr
        assert "main returned 0" not in lines and "torn down" not in lines
        again = [w.replace("out.gcode", "again.gcode") for w in words]
        again[again.index("--threads") + 1] = "1"
        assert main(again) == 0                                                     # the whole file
        assert (tmp_path / "out.gcode").read_bytes() == (tmp_path / "again.gcode").read_bytes()
        assert not list(tmp_path.glob("pymp-*"))
    else:
        assert lines[-3:] == [f"main returned {run.returncode}", "exit handlers ran", "torn down"]


def test_a_slicing_process_under_a_profiler_ends_as_python_ends(tmp_path):
    """Under cProfile (or a debugger) the slice returns, and the profiler prints its report."""
    from slicer.mesh import box_mesh, write_stl

    write_stl(tmp_path / "cube.stl", box_mesh((6.0, 6.0, 1.0)))
    run = subprocess.run([sys.executable, "-m", "cProfile", "-s", "tottime", "-m", "slicer.cli", "slice",
                          str(tmp_path / "cube.stl"), "-q", "-o", str(tmp_path / "out.gcode")],
                         capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stderr
    assert "function calls" in run.stdout and (tmp_path / "out.gcode").exists()


_LATE_CTRL_C = """
import os, signal, sys
from slicer import cli
class Late:
    def __del__(self, kill=os.kill, pid=os.getpid(), sig=signal.SIGINT, sleep=__import__("time").sleep):
        kill(pid, sig)              # a Ctrl-C as the interpreter tears the modules down, the output written
        sleep(0.2)
late = Late()
sys.argv = ["foamslicer", *sys.argv[1:]]
sys.exit(cli.main())
"""


def test_a_ctrl_c_once_the_output_is_in_place_leaves_the_exit_status_alone(tmp_path):
    """``foam sections`` hit by SIGINT just as it finished: where the signal came once Python's own handler
    was gone (the interpreter's teardown), the process was killed by it, exit status 130 and no message,
    over a folder that was complete. Once a command's work is done a Ctrl-C is ignored: exit 0."""
    out = tmp_path / "sec"
    r = subprocess.run([sys.executable, "-c", _LATE_CTRL_C, "foam", "sections", "--foam", "knearest", "--foam-param",
                        "dim=3", "--box", "0,0,5,5", "--z", "0:1:0.5", "-o", str(out), "-q"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stderr == "", (r.returncode, r.stderr)
    assert sorted(p.name for p in out.iterdir()) == ["layer_0000.png", "layer_0001.png", "layer_0002.png",
                                                      "sections.geojson"]


def test_foam_sections_on_a_full_disk_names_the_users_folder(tmp_path):
    """A disk that fills up while ``foam sections`` writes: one line, exit 1, that names the file in the
    user's ``-o`` folder (it named the temporary folder beside it, ``.foamslicer-XXXX.part``, which is
    gone by then); nothing left, the old folder as it was."""
    out = tmp_path / "sec"
    argv = [sys.executable, "-m", "slicer.cli", "foam", "sections", "--foam", "knearest", "--foam-param", "dim=3",
            "--box", "0,0,5,5", "--z", "0:1:0.5", "-o", "sec", "-q"]
    assert subprocess.run(argv, cwd=tmp_path, capture_output=True, timeout=120).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert len(before["sections.geojson"]) > 10000 > max(len(v) for k, v in before.items() if k.endswith(".png"))
    r = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=120,
                       preexec_fn=_write_at_most(10000))
    assert r.returncode == 1 and r.stderr.strip().splitlines() == [
        "foamslicer: error: sec/sections.geojson: File too large while writing; nothing was written (free some "
        "space, or choose another output path)"], r.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["sec"] and {p.name: p.read_bytes() for p in out.iterdir()} == before


@pytest.mark.parametrize("argv", [
    ["foam", "preview", "--box", "0,0,10,10"],
    ["foam", "paths", "--box", "0,0,5,5", "--z", "1,2"],
    ["foam", "mesh", "--foam", "knearest", "--foam-param", "dim=3", "--box", "0,0,5,5", "--z", "0,5"],
])
def test_a_picture_geojson_or_stl_goes_to_standard_output_or_null(tmp_path, argv):
    """``-o /dev/stdout`` (a pipe) and ``-o /dev/null`` for the outputs named for what they hold (.png,
    .geojson, .stl): written as they are, as docs/slicing.md says of a device or a pipe (they were
    refused: "name it .png (e.g. /dev/stdout.png)"); the pipe gets the file's bytes."""
    ext = {"preview": ".png", "paths": ".geojson", "mesh": ".stl"}[argv[1]]
    assert run(*argv, "-q", "-o", str(tmp_path / f"file{ext}")).returncode == 0
    for dev in ("/dev/stdout", "/dev/null"):
        r = subprocess.run([sys.executable, "-m", "slicer.cli", *argv, "-q", "-o", dev], capture_output=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr
        assert r.stdout == ((tmp_path / f"file{ext}").read_bytes() if dev == "/dev/stdout" else b"")
    assert [p.name for p in tmp_path.iterdir()] == [f"file{ext}"]


@pytest.mark.parametrize("argv", [["slice"], ["postprocess", "part.gcode"], ["preview", "part.gcode"],
                                  ["foam", "paths"], ["foam", "sections", "--foam", "knearest"]])
def test_an_output_name_too_long_is_one_line_before_any_work(tmp_path, monkeypatch, capsys, argv):
    """A name over NAME_MAX (255 bytes): ENAMETOOLONG was a traceback once all the work was done; one line
    and exit 2 before any, naming the part too long and the limit, and nothing written."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "part.gcode").write_text(";LAYER_CHANGE\nG1 X1 Y1 E1\n")
    assert main([*argv, "-o", "b" * 252 + ".png"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "foamslicer: error: bbbbbbbbbbbbbbbbbbbb...bbbbbbbb.png: a name of 256 bytes, more than the 255 a file or "
        "folder name may have (NAME_MAX); choose a shorter output name"]
    assert [p.name for p in tmp_path.iterdir()] == ["part.gcode"]


def test_the_progress_bar_fits_the_terminal(monkeypatch):
    """On a terminal of 20 columns (COLUMNS=20, or the terminal's own width) each update of the bar was a
    line of 64 characters, which wrapped over several lines; it keeps within the width (less one: a line
    that reaches the last column wraps on some terminals), the bar narrowed or left out."""
    import fcntl
    import select
    import struct
    import termios

    from slicer.progress import Progress

    def lines(width_env, cols, total=12, label="slicing"):
        master, slave = os.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, cols, 0, 0))
        if width_env is None:
            monkeypatch.delenv("COLUMNS", raising=False)
        else:
            monkeypatch.setenv("COLUMNS", str(width_env))
        with open(slave, "w") as tty:
            bar = Progress(total, label, stream=tty)
            for i in range(total):
                bar.step(f"z={0.2 * (i + 1):g}")
            bar.close()
        chunks = []
        while select.select([master], [], [], 0.5)[0]:
            try:
                chunks.append(os.read(master, 1 << 16))
            except OSError:                          # (EIO: the terminal's other end is closed, all read)
                break
        os.close(master)
        text = b"".join(chunks).decode()
        return text.replace("\r\n", "\n").rstrip("\n").split("\r")[1:]
    for env, cols, fit in ((20, 200, 19), (None, 30, 29), (None, 120, 119), (45, 80, 44)):
        got = lines(env, cols)
        assert len(got) == 12 and all(len(ln) == fit for ln in got), (env, cols, got)
    assert lines(None, 120)[-1].startswith("slicing [" + "#" * 30 + "] 12/12 z=2.4 ETA")
    assert lines(45, 80)[5].startswith("slicing [######")
    assert lines(20, 200)[0].startswith("slicing 1/12 z=0.2")


def test_foam_preview_on_one_value_says_so_and_draws_no_ramp(tmp_path, capsys):
    """``--color-by angle`` where the angle is 0 everywhere: one colour (the paths' black) and a title
    that says so, not a ramp whose ends are the same; ``--out pics/``: a file name in it to use."""
    png = tmp_path / "kn.png"
    assert main(["foam", "preview", "--foam", "knearest", "--box", "0,0,20,20", "--z", "1", "--color-by", "angle",
                 "--out", str(png), "-q"]) == 0
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    drawn = img[40:][img[40:].max(axis=2) < 200]                     # below the title
    assert len(drawn) > 1000 and (drawn.max(axis=1) - drawn.min(axis=1) <= 2).all()      # all grey
    folder = tmp_path / "pics"
    folder.mkdir()
    assert main(["foam", "preview", "--out", f"{folder}/"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"e.g. {folder}/layer.png" in err, err


def test_input_paths_over_name_max_and_an_empty_postprocess_input_are_one_line(tmp_path, capsys):
    """An input or profile path with a part over NAME_MAX (an OSError ENAMETOOLONG where each command
    first stats or opens it) is one line, exit 2, from slicer.cli.main; an empty postprocess input
    says it is empty (open('') named no file)."""
    long = str(tmp_path / ("x" * 300))
    cube = tmp_path / "cube.stl"
    cube.write_bytes(b"\0" * 84)
    cases = [(["slice", long], "(NAME_MAX)"), (["estimate", long], "(NAME_MAX)"),
             (["preview", long, "-o", str(tmp_path / "p.png")], "(NAME_MAX)"),
             (["slice", "--printer", long, str(cube), "-o", str(tmp_path / "c.gcode")], "(NAME_MAX)"),
             (["postprocess", ""], "the G-code file's path is empty"),
             (["postprocess", " "], "the G-code file's path is empty")]
    for argv, message in cases:
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and message in err, (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cube.stl"]
