"""``foamslicer postprocess`` on real PrusaSlicer G-code (prusa-slicer must be installed: CI installs it)."""

import itertools
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import gcode_samples
import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from prusaslicer import BASE_OPTIONS, slice_mesh

from slicer import cli
from slicer import postprocess as pp
from slicer.gcodeparse import Move, read_moves
from slicer.mesh import box_mesh, write_stl
from slicer.postprocess import (
    CURA,
    HEADER,
    ORCA,
    PRUSA,
    Settings,
    _e_per_mm,
    _runs,
    cura_config,
    cura_settings,
    detect,
    feature_widths,
    layer_regions,
    read_config,
    scan,
    sparse_density,
)

FOAM = ("--foam", "cone", "--label", "0.1")


def _lines(path):
    return Path(path).read_bytes().decode().split("\n")


@pytest.fixture(scope="module")
def sliced(tmp_path_factory):
    """{mode: (original G-code, post-processed G-code)} for absolute and relative E."""
    folder = tmp_path_factory.mktemp("pp")
    out = {}
    for mode, opts in (("abs", ()), ("rel", ("--use-relative-e-distances", "--layer-gcode", "G92 E0")),
                       ("lift", ("--retract-lift", "0.4")), ("fw", ("--use-firmware-retraction",))):
        src = slice_mesh(box_mesh((20, 20, 6)), folder, f"box-{mode}", "--fill-density", "20%", *opts)
        dst = folder / f"box-{mode}-foam.gcode"
        assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM]) == 0
        out[mode] = (src, dst)
    return out


def _machine_at_block_ends(lines, dialect=PRUSA):
    """Per sparse block: (x, y, z, retracted, E axis, relative, feedrate) at its end."""
    layers, state_at = scan(lines, dialect)
    moves = sorted((m for lay in layers for m in lay.moves), key=lambda m: m.line)
    out = []
    for lay in layers:
        for b in lay.blocks:
            before = [m for m in moves if m.line <= b.end]
            peak = max([0.0] + [max(m.e0, m.e) for m in before])
            last = before[-1]
            out.append((last.x, last.y, last.z, peak - last.e, *state_at[b.end]))
    return out


# What a file says of its own time and filament, which postprocess makes true of the new file.
TOLD = re.compile(r"^(M73 |;TIME_ELAPSED:|;TIME:|;Filament used:|; model printing time:|;PRINT\.TIME:"
                  r"|;EXTRUDER_TRAIN\.\d+\.MATERIAL\.VOLUME_USED:"
                  r"|; *(estimated printing time \((normal|silent) mode\)|(total )?filament (used \[|cost|length|weight)))")


def _outside_blocks(lines, dialect=PRUSA):
    """The lines outside the sparse-infill blocks, but for those of TOLD."""
    layers, _ = scan(lines, dialect)
    inside = set()
    for lay in layers:
        for b in lay.blocks:
            inside.update(range(b.start, b.end))
    return [ln for i, ln in enumerate(lines) if i not in inside and not TOLD.match(ln)]


def _kept_around_blocks(a, b, dialect=PRUSA):
    """Whether ``b`` (its header line left out) is ``a`` with each of ``a``'s blocks replaced: every run
    of lines between them whole and in order (TOLD's lines but for their values). Unlike comparing
    ``_outside_blocks`` of both, this holds where a block of ``a`` begins at its first extrusion (the
    type carried over a layer change), which the foam's own travel before its first extrusion
    does not."""
    def mask(lines):
        return ["<told>" if TOLD.match(ln) else ln for ln in lines]

    layers, _ = scan(a, dialect)
    runs, at = [], 0
    for start, end in sorted((blk.start, blk.end) for lay in layers for blk in lay.blocks):
        runs.append(mask(a[at:start]))
        at = end
    runs.append(mask(a[at:]))
    rest, pos = mask(_without_header(b)), 0
    for k, run in enumerate(runs):
        at = next((j for j in range(pos, len(rest) - len(run) + 1) if rest[j:j + len(run)] == run), None)
        if at is None or (k == 0 and at != 0):
            return False
        pos = at + len(run)
    return pos == len(rest)


@pytest.mark.parametrize("mode", ["abs", "rel", "lift", "fw"])
def test_lines_outside_replaced_blocks_unchanged(sliced, mode):
    src, dst = sliced[mode]
    a, b = _lines(src), _lines(dst)
    assert b[1].startswith(HEADER + " foam=cone")
    assert b[0] == a[0]
    assert a != b[:1] + b[2:]                   # something was replaced
    assert _outside_blocks(a) == _outside_blocks(b[:1] + b[2:])
    assert sum(ln.startswith(";LAYER_CHANGE") for ln in a) == sum(ln.startswith(";LAYER_CHANGE") for ln in b)
    assert [ln for ln in a if ln.startswith(";Z:")] == [ln for ln in b if ln.startswith(";Z:")]


def test_bytes_that_are_not_utf8_are_carried_through(sliced, tmp_path):
    """A Latin-1 byte in a comment (a model or a user named in another code page), which estimate and
    preview read past: the file is edited in place as its UTF-8 twin is, those bytes kept as they are."""
    src, dst = sliced["abs"]

    def latin1(data):
        data = data.replace(b"; generated by PrusaSlicer", b"; generated by PrusaSlicer caf\xe9", 1)
        return data.replace(b";LAYER_CHANGE\n", b";LAYER_CHANGE\n; cr\xe8me br\xfbl\xe9e\n", 1)

    work = tmp_path / "box.gcode"
    work.write_bytes(latin1(src.read_bytes()))
    with pytest.raises(UnicodeDecodeError):
        work.read_bytes().decode()
    assert cli.main(["postprocess", str(work), *FOAM, "-q"]) == 0
    assert work.read_bytes() == latin1(dst.read_bytes())


@pytest.mark.parametrize("mode", ["abs", "rel", "lift", "fw"])
def test_machine_state_restored_after_each_block(sliced, mode):
    src, dst = sliced[mode]
    ea, eb = _machine_at_block_ends(_lines(src)), _machine_at_block_ends(_lines(dst))
    assert len(ea) == len(eb) > 0
    for s, t in zip(ea, eb):
        assert np.allclose(s[:4], t[:4], atol=1e-4), (s, t)        # position and retraction
        assert s[5:] == t[5:]                                         # E mode and feedrate
        if mode != "rel":
            assert s[4] == pytest.approx(t[4], abs=1e-9)             # the E the next line counts from


def test_foam_inside_region_and_perimeters(sliced):
    src, dst = sliced["abs"]
    orig, _ = scan(_lines(src), PRUSA)
    new, _ = scan(_lines(dst), PRUSA)
    cfg = read_config(_lines(src), PRUSA)
    assert cfg["infill_overlap"] == "25%"
    checked = 0
    for lo, ln in zip(orig, new):
        segs = [m for b in ln.blocks for m in b.moves if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0)]
        if not lo.blocks:
            assert not segs
            continue
        width = next(m.width for b in lo.blocks for m in b.moves if m.e > m.e0)
        region, rim = layer_regions(lo, PRUSA, width, 0.25)
        assert not region.is_empty and rim is not None
        lines = shapely.linestrings([[(m.x0, m.y0), (m.x, m.y)] for m in segs])
        assert shapely.covers(region.buffer(2e-3), lines).all()
        assert all(abs(m.z - lo.z) < 1e-9 for m in segs)
        # inside the innermost perimeter loop, overlapping it by at most the overlap
        walls = _runs(lo.moves, lambda f: f in PRUSA.walls)
        inner = min((shapely.Polygon(p) for p, _ in walls if len(p) >= 4), key=lambda p: p.area)
        assert shapely.covers(inner.buffer(-(width / 2 - 0.25 * width) + 2e-3), lines).all()
        checked += 1
    assert checked >= 5


@pytest.mark.parametrize("foam", [("--foam", "knearest"), ("--foam", "cone", "--cell", "22")])
def test_a_block_of_one_foam_path(sliced, tmp_path, foam):
    """The k-nearest foam's long chains, or cone cells larger than the part, give a sparse-infill block
    one path: it is written like any other (it once stopped the command with a traceback), inside the
    block's region."""
    src, _ = sliced["abs"]
    dst = tmp_path / "one.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *foam, "-q"]) == 0
    orig, _ = scan(_lines(src), PRUSA)
    new, _ = scan(_lines(dst), PRUSA)
    singles = 0
    for lo, ln in zip(orig, new):
        if not lo.blocks:
            continue
        runs = _runs([m for b in ln.blocks for m in b.moves], lambda f: True)
        singles += len(runs) == 1
        width = next(m.width for b in lo.blocks for m in b.moves if m.e > m.e0)
        region, _ = layer_regions(lo, PRUSA, width, 0.25)
        segs = [m for b in ln.blocks for m in b.moves if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0)]
        assert segs and shapely.covers(region.buffer(2e-3), shapely.linestrings(
            [[(m.x0, m.y0), (m.x, m.y)] for m in segs])).all()
    assert singles >= 1

def test_filament_and_time_change(sliced):
    src, dst = sliced["abs"]
    ma = [m for m in read_moves(_lines(src)) if isinstance(m, Move)]
    mb = [m for m in read_moves(_lines(dst)) if isinstance(m, Move)]
    assert mb[-1].e != pytest.approx(ma[-1].e)
    assert (mb[-1].x, mb[-1].y, mb[-1].z) == (ma[-1].x, ma[-1].y, ma[-1].z)


def test_prusaslicers_remaining_times_are_retimed_for_the_foam(tmp_path):
    """PrusaSlicer's ``--remaining-times`` writes ``M73 P R`` (and, with ``--silent-mode``, ``M73 Q S``)
    every minute of its estimate; the foam prints slower, so each is rewritten: the time an ``M73 P R``
    says is left is, within half a minute (the rounding), the new file's estimate less the estimate of
    the new file cut at that line, the percent likewise; Q is that percent and S keeps its ratio to R.
    The same M73 lines in the same order, and every other line outside the blocks as it was."""
    from slicer.estimate import estimate

    src = slice_mesh(box_mesh((30, 30, 8)), tmp_path, "timed", "--fill-density", "20%", "--remaining-times",
                     "--silent-mode")
    dst = tmp_path / "timed-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "--quiet"]) == 0
    a, b = _lines(src), _lines(dst)

    def m73(lines):
        return [(i, dict((w[0], int(w[1:])) for w in ln.split(";")[0].split()[1:]))
                for i, ln in enumerate(lines) if ln.startswith("M73")]

    old, new = m73(a), m73(b)
    assert len(old) == len(new) > 10
    assert [sorted(w) for _, w in old] == [sorted(w) for _, w in new]
    fa, fb = pp.file_firmware(a), pp.file_firmware(b)    # as `foamslicer estimate` plans each file
    assert fb.junction_deviation is None                       # PrusaSlicer's Marlin 2: classic jerk
    total = estimate(b, fb).total_s
    assert total > estimate(a, fa).total_s + 60                     # the foam takes minutes longer here
    assert new[0][1] != old[0][1]
    normal = [(i, w) for i, w in new if "R" in w]
    silent = {i: w for i, w in new if "S" in w}
    assert len(normal) > 10 and len(silent) > 10
    for i, w in normal:
        done = estimate(b[:i], fb).total_s
        assert abs((total - done) / 60.0 - w["R"]) <= 0.5 + 0.02
        assert w["P"] == 100 if done >= total - 1e-6 else 0 <= 100 * done / total - w["P"] < 1.02
        q = silent.get(i + 1)                                  # PrusaSlicer writes P R, then Q S
        if q is not None:
            assert q["Q"] == w["P"]
    # S (minutes left in stealth mode) scaled by the time left on the new file over the old, each the
    # estimate less the estimate of the file cut there (not by the R's, rounded to the minute: their
    # ratio is 15% off where they are 9 or 13 minutes).
    total_a = estimate(a, fa).total_s
    for (i, w), (j, v) in zip(old, new):
        if "S" in w and w["S"] >= 10:
            scale = (total - estimate(b[:j], fb).total_s) / (total_a - estimate(a[:i], fa).total_s)
            assert abs(v["S"] - w["S"] * scale) <= 0.5 + 0.05, (w, v, scale)
    assert _outside_blocks(a) == _outside_blocks(b[:1] + b[2:])


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.01, 500.0), min_size=1, max_size=40), st.integers(0, 5), st.floats(0.0, 30.0))
def test_a_mark_with_nothing_after_it_is_the_whole_estimate(times, idle, before):
    """Past the last layer that takes any time, the time elapsed is the whole estimate, not per-layer
    sums that rounding leaves a hair short of it: M73 P100 R0 there (PrusaSlicer's seams vary from run
    to run, and one of its files had the retimed end mark at P99)."""
    import math

    from slicer.estimate import Estimate
    from slicer.remaining import elapsed_at, progress_line

    per = [*times, *[0.0] * idle]
    est = Estimate(total_s=before + math.fsum(times), per_layer_s=per)
    elapsed = elapsed_at(est, len(per))
    assert (elapsed[len(times):] == est.total_s).all()
    assert (elapsed[:len(times)] < est.total_s).all()
    assert all(progress_line(t, est.total_s) == "M73 P100 R0" for t in elapsed[len(times):])
    ten = Estimate(total_s=1.0, per_layer_s=[0.1] * 10 + [0.0])      # 0.1 ten times sums to 0.9999999999999999
    assert progress_line(elapsed_at(ten, 11)[-1], 1.0) == "M73 P100 R0"


def test_the_files_summary_of_time_and_filament_is_made_true_of_the_foam(sliced, tmp_path):
    """PrusaSlicer's ``; estimated printing time (normal mode)`` is moved by what the foam adds to the
    estimate, the silent mode's scaled by it, the filament figures scaled by the filament of the moves
    (new over old); the print host plans by the new time. Cura's ``;TIME:`` likewise, and its last
    ``;TIME_ELAPSED:`` by the whole difference."""
    from printer.gcodeinfo import read_info
    from slicer.durations import parse_duration
    from slicer.estimate import estimate
    from slicer.estimatecli import estimate_file

    src, dst = sliced["abs"]
    a, b = _lines(src), _lines(dst)
    ea, eb = estimate(a, pp.file_firmware(a)), estimate(b, pp.file_firmware(b))

    def told(lines, key):
        return next(ln.split("=", 1)[1].strip() for ln in lines if ln.startswith(f"; {key} = "))

    normal = [parse_duration(told(x, "estimated printing time (normal mode)")) for x in (a, b)]
    assert normal[1] == pytest.approx(normal[0] + eb.total_s - ea.total_s, abs=1.0)
    assert abs(normal[1] - normal[0]) > 20
    silent = [parse_duration(told(x, "estimated printing time (silent mode)")) for x in (a, b)]
    assert silent[1] == pytest.approx(silent[0] * eb.total_s / ea.total_s, abs=1.0)
    ratio = eb.filament_mm / ea.filament_mm
    assert ratio != pytest.approx(1.0, abs=1e-3)
    for key in ("filament used [mm]", "filament used [cm3]"):
        old, new = (float(told(x, key)) for x in (a, b))
        assert new == pytest.approx(old * ratio, rel=2e-3, abs=0.011)
    assert read_info(str(dst)).estimate_s == normal[1]
    # what `foamslicer estimate` (no --printer) tells of the two files differs as the header's times do
    assert (estimate_file(str(dst)).total_s - estimate_file(str(src)).total_s
            == pytest.approx(normal[1] - normal[0], abs=1.0))

    csrc, cdst = tmp_path / "c.gcode", tmp_path / "c-foam.gcode"
    csrc.write_text(gcode_samples.cura(rel=True, settings=False))
    assert cli.main(["postprocess", str(csrc), "-o", str(cdst), *FOAM, "-q"]) == 0
    ca, cb = _lines(csrc), _lines(cdst)
    shift = estimate(cb, pp.file_firmware(cb)).total_s - estimate(ca, pp.file_firmware(ca)).total_s
    time = [int(next(ln for ln in x if ln.startswith(";TIME:"))[6:]) for x in (ca, cb)]
    assert time[1] == round(time[0] + shift) and abs(shift) > 1
    last = [float([ln for ln in x if ln.startswith(";TIME_ELAPSED:")][-1].split(":")[1]) for x in (ca, cb)]
    assert last[1] - last[0] == pytest.approx(shift, abs=0.5)

    osrc, odst = tmp_path / "o.gcode", tmp_path / "o-foam.gcode"         # Orca's header
    osrc.write_text(gcode_samples.orca(rel=True))
    assert cli.main(["postprocess", str(osrc), "-o", str(odst), *FOAM, "-q"]) == 0
    oa, ob = _lines(osrc), _lines(odst)
    shift = estimate(ob, pp.file_firmware(ob)).total_s - estimate(oa, pp.file_firmware(oa)).total_s
    times = [re.match(r"; model printing time: (.*); total estimated time: (.*)$",
                      next(ln for ln in x if ln.startswith("; model printing"))).groups() for x in (oa, ob)]
    for k in (0, 1):
        assert parse_duration(times[1][k]) == pytest.approx(parse_duration(times[0][k]) + shift, abs=1.0)
    ratio = estimate(ob).filament_mm / estimate(oa).filament_mm
    length = [float(told(x, "filament used [mm]")) for x in (oa, ob)]
    assert length[1] == pytest.approx(length[0] * ratio, abs=0.06)
    header = [float(next(ln for ln in x if ln.startswith("; total filament length")).split(":")[1]) for x in (oa, ob)]
    assert header[1] == pytest.approx(header[0] * ratio, abs=0.006) and header[1] != header[0]


def test_through_prusaslicer_post_process_hook(tmp_path):
    """PrusaSlicer runs our hook on its output; outside the infill blocks the file is left as PrusaSlicer
    handed it over. A first script keeps a copy of that file: two PrusaSlicer runs may place a square's
    seam at different corners (once seen in CI), so the copy, not a second plain run, is the reference."""
    exe = shutil.which("prusa-slicer")
    assert exe is not None, "prusa-slicer is not on PATH: install it (Debian: apt-get install -y prusa-slicer)"
    stl = tmp_path / "box.stl"
    write_stl(stl, box_mesh((20, 20, 6)))
    keep, handed = tmp_path / "keep.py", tmp_path / "handed.gcode"
    keep.write_text(f"import shutil, sys\nshutil.copy(sys.argv[1], {str(handed)!r})\n")   # from wherever it is given
    hooked = tmp_path / "hooked.gcode"
    ours = f"{sys.executable} -m slicer.cli postprocess {' '.join(FOAM)}"
    run = subprocess.run([exe, *BASE_OPTIONS, "--fill-density", "20%", "--post-process", f"{sys.executable} {keep}",
                          "--post-process", ours, "-o", str(hooked), str(stl)], check=False,
                         capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    a, b = _lines(handed), _lines(hooked)
    assert not a[1].startswith(HEADER) and b[1].startswith(HEADER)
    assert sum(len(lay.blocks) for lay in scan(a, PRUSA)[0]) > 0
    assert _outside_blocks(a) == _outside_blocks(b[:1] + b[2:])


def test_config_from_environment_toml(sliced, tmp_path, monkeypatch, capsys):
    src, _ = sliced["abs"]
    conf = tmp_path / "pp.toml"
    conf.write_text('foam = "cone"\nmu = 0.5\nlabel = 0.1\n')
    monkeypatch.setenv("FOAMSLICER_POSTPROCESS_CONFIG", str(conf))
    work = tmp_path / "in-place.gcode"
    shutil.copy(src, work)
    assert cli.main(["postprocess", str(work)]) == 0
    head = _lines(work)[1]
    assert "mu=0.5" in head and "label=0.1" in head
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "infill blocks replaced" in err[0] and "filament" in err[0] and "estimated" in err[0]


@pytest.mark.parametrize("value, ok", [("1", True), ("2", True), ('"many"', False), ("0", False), ("2.5", False)])
def test_threads_from_the_toml_config(sliced, tmp_path, monkeypatch, capsys, value, ok):
    """``threads`` in the FOAMSLICER_POSTPROCESS_CONFIG file sets the workers (PrusaSlicer's hook passes
    no options); a bad value is one line, exit 2, and the file is left as it was."""
    src, dst = sliced["abs"]
    conf = tmp_path / "pp.toml"
    conf.write_text(f'threads = {value}\n')
    monkeypatch.setenv("FOAMSLICER_POSTPROCESS_CONFIG", str(conf))
    work = tmp_path / "in-place.gcode"
    shutil.copy(src, work)
    assert cli.main(["postprocess", str(work), *FOAM, "-q"]) == (0 if ok else 2)
    err = capsys.readouterr().err.strip().splitlines()
    if ok:
        assert _lines(work) == _lines(dst)              # the same file for any number of workers
    else:
        assert len(err) == 1 and f"FOAMSLICER_POSTPROCESS_CONFIG={conf}: threads = " in err[0] and "1..32" in err[0]
        assert work.read_bytes() == Path(src).read_bytes()


def test_infill_smoothing_rounds_the_foam_and_bad_values_change_nothing(sliced, tmp_path, monkeypatch, capsys):
    """--infill-smoothing 0 keeps the foam's corners (fewer, longer moves); the TOML key sets it too;
    an out-of-range value is one line, exit 2, and the file untouched."""
    src, smooth = sliced["abs"]
    exact = tmp_path / "exact.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(exact), *FOAM, "--infill-smoothing", "0", "-q"]) == 0
    n_smooth, n_exact = len(_lines(smooth)), len(_lines(exact))
    assert n_smooth > 1.5 * n_exact
    conf = tmp_path / "pp.toml"
    conf.write_text("infill_smoothing = 0\n")
    monkeypatch.setenv("FOAMSLICER_POSTPROCESS_CONFIG", str(conf))
    via_toml = tmp_path / "toml.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(via_toml), *FOAM, "-q"]) == 0
    assert via_toml.read_bytes() == exact.read_bytes()
    assert "infill_smoothing=0 " in _lines(exact)[1] + " " and "infill_smoothing=0.1" in _lines(smooth)[1]
    conf.write_text("infill_smoothing = 2\n")             # a bad value named where it was written
    _refused_and_untouched(src, tmp_path, capsys, [], f"FOAMSLICER_POSTPROCESS_CONFIG={conf}: infill_smoothing = 2 "
                                                      "is out of range")
    monkeypatch.delenv("FOAMSLICER_POSTPROCESS_CONFIG")
    _refused_and_untouched(src, tmp_path, capsys, ["--infill-smoothing", "2"], "--infill-smoothing 2 is out of range")


def _refused_and_untouched(src, tmp_path, capsys, options, message):
    """Post-processing a copy of src in place with options is one line naming message, exit 2, and
    the copy as it was."""
    work = tmp_path / "work.gcode"
    shutil.copy(src, work)
    before = work.read_bytes()
    capsys.readouterr()
    assert cli.main(["postprocess", str(work), *FOAM, *options]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and work.read_bytes() == before


def _foam_runs(lines):
    """The continuous foam extrusions of a post-processed file, per layer (count), and their segments
    (x0, y0, x1, y1) per layer."""
    layers, _ = scan(lines, PRUSA)
    runs, segs = {}, {}
    for k, lay in enumerate(layers):
        for b in lay.blocks:
            cur = False
            for m in b.moves:
                if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0):
                    runs[k] = runs.get(k, 0) + (not cur)
                    segs.setdefault(k, []).append((m.x0, m.y0, m.x, m.y))
                    cur = True
                elif (m.x, m.y) != (m.x0, m.y0) or m.e < m.e0:
                    cur = False
    return runs, segs


def test_foam_ends_join_along_the_perimeters_as_the_files_own_infill_did(sliced, tmp_path, capsys):
    """PrusaSlicer's file says infill_anchor_max = 50 (its default): the foam's ends are joined along the
    innermost perimeter as its own infill's were, fewer separate extrusions than with
    --infill-anchor-max 0, the joins on the foam's region; the header says which; a bad value is one
    line, exit 2, the file untouched."""
    src, anchored = sliced["abs"]
    assert "; infill_anchor_max = 50" in Path(src).read_text()
    free = tmp_path / "free.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(free), *FOAM, "--infill-anchor-max", "0", "-q"]) == 0
    a, b = _lines(anchored), _lines(free)
    assert "infill_anchor_max=50" in a[1] and "infill_anchor_max=0" in b[1]
    (ra, sa), (rb, _) = _foam_runs(a), _foam_runs(b)
    assert sum(ra.values()) < 0.9 * sum(rb.values())
    orig, _ = scan(_lines(src), PRUSA)
    cfg = read_config(_lines(src), PRUSA)
    joined = 0
    for k, lay in enumerate(orig):
        if k not in sa:
            continue
        width = next(m.width for blk in lay.blocks for m in blk.moves if m.e > m.e0)
        region, rim = layer_regions(lay, PRUSA, width, 0.25)
        assert cfg["infill_overlap"] == "25%"
        lines = shapely.linestrings([[(x0, y0), (x1, y1)] for x0, y0, x1, y1 in sa[k]])
        assert shapely.covers(region.buffer(2e-3), lines).all()
        xy = np.array(sa[k])
        on = [shapely.dwithin(rim, shapely.points(p), 1e-3) for p in (xy[:, :2], xy[:, 2:], (xy[:, :2] + xy[:, 2:]) / 2)]
        long = np.hypot(*(xy[:, 2:] - xy[:, :2]).T) > 0.05
        joined += int((on[0] & on[1] & on[2] & long).sum())           # segments along the rim: the joins
    assert joined > 100
    _refused_and_untouched(src, tmp_path, capsys, ["--infill-anchor-max", "-3"], "--infill-anchor-max -3")


def _garbage(tmp_path, sliced):
    src, dst = sliced["abs"]
    real = Path(src).read_bytes()
    rng = np.random.default_rng(5)
    return {
        "random": rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(),
        "truncated": real[: len(real) // 2],
        "no-markers": b"G28\nG1 X10 Y10 E1\nG1 X20 Y10 E2\n",
        "empty": b"",
        "already-done": Path(dst).read_bytes(),
        "latin1": b"; generated by PrusaSlicer \xe9\n",
        "bgcode": gcode_samples.BGCODE,
        "foamslicer's": b"; generated by foamslicer 0.1.0\n; foamslicer: foam = cone\n;LAYER:0\nG1 X1 Y1 E1\n",
        # a tool change inside a sparse-infill block: which tool would print the foam?
        "tool-change": real.replace(b";TYPE:Internal infill\n", b";TYPE:Internal infill\nT1\n", 3),
    }


def test_unrecognisable_files_left_untouched(sliced, tmp_path, capsys):
    for name, data in _garbage(tmp_path, sliced).items():
        f = tmp_path / f"{name}.gcode"
        f.write_bytes(data)
        capsys.readouterr()
        assert cli.main(["postprocess", str(f), *FOAM]) == 2, name
        assert f.read_bytes() == data, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "left untouched" in err[0], (name, err)
        assert ("binary G-code (.bgcode)" in err[0]) == (name == "bgcode"), (name, err)
        assert ("foamslicer's own G-code" in err[0]) == (name == "foamslicer's"), (name, err)
        assert err[0].startswith(f"foamslicer: error: {f}"), (name, err)      # which file, the tool change's too
        assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".foamslicer")] == []


def test_arcs_do_not_break_the_parser(sliced, tmp_path):
    """Full-circle G2/G3 travels (no XY: start = end) in a perimeter and in an infill block."""
    src, _ = sliced["abs"]
    lines = _lines(src)
    out, done = [], set()
    for ln in lines:
        out.append(ln)
        for marker, arc in ((";TYPE:Perimeter", "G2 I0.5 J0 F3000"), (";TYPE:Internal infill", "G3 I0 J-0.5")):
            if ln == marker and marker not in done:
                out.append(arc)
                done.add(marker)
    assert len(done) == 2
    f, g = tmp_path / "arcs.gcode", tmp_path / "arcs-foam.gcode"
    f.write_text("\n".join(out))
    assert cli.main(["postprocess", str(f), "-o", str(g), *FOAM]) == 0
    b = _lines(g)
    assert "G2 I0.5 J0 F3000" in b
    assert _outside_blocks(out) == _outside_blocks(b[:1] + b[2:])
    ea, eb = _machine_at_block_ends(out), _machine_at_block_ends(b)
    assert all(np.allclose(s[:5], t[:5], atol=1e-4) for s, t in zip(ea, eb))


def test_settings_environment_wins_and_units():
    from slicer.postprocess import Settings

    cfg = Settings({"infill_overlap": "25%", "retract_length": "2,3", "extrusion_multiplier": "1"},
                   env={"SLIC3R_EXTRUSION_MULTIPLIER": "0.9"})
    assert cfg.number("extrusion_multiplier", 1.0) == 0.9
    assert cfg.number("retract_length", 0.8) == 2.0
    assert cfg.number("retract_length", 0.8, index=1) == 3.0 and cfg.number("retract_length", 0.8, index=4) == 2.0
    assert cfg.number("infill_overlap", 0.0, of=0.4) == pytest.approx(0.1)
    assert Settings({"infill_overlap": "0.1"}, env={}).number("infill_overlap", 0.0, of=0.4) == 0.1
    assert Settings({}, env={}).number("travel_speed", 130.0) == 130.0


@pytest.mark.parametrize("var, value, message", [
    ("SLIC3R_FILL_DENSITY", "abc", "fill_density = 'abc' (from the environment's SLIC3R_FILL_DENSITY) is not a number"),
    ("SLIC3R_EXTRUSION_MULTIPLIER", "0", "extrusion_multiplier = '0' (from the environment's "
     "SLIC3R_EXTRUSION_MULTIPLIER) must be more than 0"),
    ("SLIC3R_FILAMENT_DIAMETER", "-1.75", "filament_diameter = '-1.75'"),
    ("SLIC3R_FILAMENT_DIAMETER", "abc", "filament_diameter = 'abc'"),
    ("SLIC3R_TRAVEL_SPEED", "0", "travel_speed = '0'"),
    ("SLIC3R_RETRACT_LENGTH", "nan", "retract_length = 'nan'"),
    ("SLIC3R_LAYER_HEIGHT", "-0.2", "layer_height = '-0.2'"),
])
def test_a_setting_that_is_no_number_or_out_of_range_is_refused(sliced, tmp_path, capsys, monkeypatch, var, value,
                                                                 message):
    """A slicer setting the foam is written from (from the environment, as PrusaSlicer passes its
    settings to a post-processing script, or from the file) that is not a number, or one that would
    write nothing or travel at F0: one line naming it and where it came from, exit 2, the file as it
    was (once a silent default, or a file whose foam extruded nothing)."""
    monkeypatch.setenv(var, value)
    _refused_and_untouched(sliced["abs"][0], tmp_path, capsys, [], message)


# -- OrcaSlicer / Bambu Studio and Cura, on hand-written G-code (tests/gcode_samples.py) ----------

SAMPLES = {
    "orca-abs": lambda: gcode_samples.orca(rel=False),
    "orca-rel": lambda: gcode_samples.orca(rel=True),
    "bambu-rel-hop": lambda: gcode_samples.orca(rel=True, feature_style=True),
    "bambu-abs-hop": lambda: gcode_samples.orca(rel=False, feature_style=True),
    "cura-rel-fw": lambda: gcode_samples.cura(rel=True, firmware=True),
    "cura-abs": lambda: gcode_samples.cura(rel=False),
    "cura-abs-nosettings": lambda: gcode_samples.cura(rel=False, settings=False),
}


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    """{name: (dialect, original lines, post-processed lines)}."""
    folder = tmp_path_factory.mktemp("samples")
    out = {}
    for name, make in SAMPLES.items():
        src, dst = folder / f"{name}.gcode", folder / f"{name}-foam.gcode"
        src.write_text(make())
        assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0, name
        dialect = CURA if name.startswith("cura") else ORCA
        out[name] = (dialect, _lines(src), _lines(dst))
    return out


def _without_header(lines):
    return [ln for ln in lines if not ln.startswith(HEADER)]


def _widths(lines, dialect):
    return feature_widths(Settings(read_config(lines, dialect, env={}), env={}, dialect=dialect), dialect)


@pytest.mark.parametrize("name", SAMPLES)
def test_sample_dialect_and_unchanged_outside_blocks(samples, name):
    dialect, a, b = samples[name]
    assert detect(a, name) is dialect
    k = next(i for i, ln in enumerate(b) if ln.startswith(HEADER))
    assert b[k - 1].startswith(dialect.signatures)          # the header follows the slicer's own line
    assert a != _without_header(b)
    assert _outside_blocks(a, dialect) == _outside_blocks(_without_header(b), dialect)
    layers_a, _ = scan(a, dialect)
    layers_b, _ = scan(b, dialect)
    assert len(layers_a) == len(layers_b) == 8
    assert [lay.z for lay in layers_a] == pytest.approx([0.2 * (k + 1) for k in range(8)])
    assert [lay.height for lay in layers_a] == pytest.approx([0.2] * 8)
    assert sum(len(lay.blocks) for lay in layers_a) == 4
    assert sum(ln == "M106 S200" for ln in a) == sum(ln == "M106 S200" for ln in b) == 4
    if dialect is ORCA:
        arcs = [ln for ln in a if ln.startswith("G3 ")]
        assert arcs and arcs == [ln for ln in b if ln.startswith("G3 ")]


@pytest.mark.parametrize("name", SAMPLES)
def test_sample_machine_state_restored(samples, name):
    dialect, a, b = samples[name]
    ea, eb = _machine_at_block_ends(a, dialect), _machine_at_block_ends(b, dialect)
    assert len(ea) == len(eb) == 4
    for s, t in zip(ea, eb):
        assert np.allclose(s[:4], t[:4], atol=1e-4), (s, t)
        assert s[5:] == t[5:]
        if "abs" in name:
            assert s[4] == pytest.approx(t[4], abs=1e-9)
    ma = [m for m in read_moves(a) if isinstance(m, Move)]
    mb = [m for m in read_moves(b) if isinstance(m, Move)]
    assert (mb[-1].x, mb[-1].y, mb[-1].z) == (ma[-1].x, ma[-1].y, ma[-1].z)
    # The samples' settings give no infill density: the foam's cell is chosen for that of their own
    # 2 mm lines (object_infill), so the print takes about the filament it did.
    assert mb[-1].e != ma[-1].e and mb[-1].e == pytest.approx(ma[-1].e, rel=0.05)
    if "fw" in name:                                    # firmware retraction, and no E retraction added
        assert sum(ln == "G10" for ln in b) > sum(ln == "G10" for ln in a)
        assert not any(ln.startswith("G1 E-") for ln in b[:-40] if ln not in a)


@pytest.mark.parametrize("name", SAMPLES)
def test_sample_foam_inside_region(samples, name):
    dialect, a, b = samples[name]
    cfg = Settings(read_config(a, dialect, env={}), env={}, dialect=dialect)
    orig, _ = scan(a, dialect, _widths(a, dialect))
    new, _ = scan(b, dialect, _widths(a, dialect))
    checked = 0
    for lo, ln in zip(orig, new):
        segs = [m for blk in ln.blocks for m in blk.moves if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0)]
        if not lo.blocks:
            assert not segs
            continue
        width = next(m.width for blk in lo.blocks for m in blk.moves if m.e > m.e0)
        overlap = cfg.number("infill_overlap", 0.15 * width, of=width) / width      # postprocess's default
        assert overlap == pytest.approx(0.10 if name in ("cura-abs", "cura-rel-fw") else 0.15)
        region, _ = layer_regions(lo, dialect, width, overlap)
        lines = shapely.linestrings([[(m.x0, m.y0), (m.x, m.y)] for m in segs])
        assert len(segs) > 50
        assert shapely.covers(region.buffer(2e-3), lines).all()
        assert all(abs(m.z - lo.z) < 1e-9 for m in segs)
        # inside the inner wall, overlapping its bead by at most the overlap
        walls = [p for p, _ in _runs(lo.moves, lambda f: f in dialect.walls) if len(p) >= 4]
        inner = min((shapely.Polygon(p) for p in walls), key=lambda p: p.area)
        assert shapely.covers(inner.buffer(-(width / 2 - overlap * width) + 2e-3), lines).all()
        assert inner.bounds[2] - inner.bounds[0] < 2 * (gcode_samples.HALF - gcode_samples.W)   # the inner wall
        # clear of the solid patch (layer 4) by half a width
        solid = [p for p, w in _runs(lo.moves, lambda f: f not in dialect.walls + dialect.sparse)]
        for p in solid:
            bead = shapely.buffer(shapely.linestrings(p), width / 2)
            assert shapely.intersection(bead, shapely.union_all(lines)).length < 1e-6
        checked += 1
    assert checked == 4


def test_cura_without_settings_keeps_infill_e_per_mm(samples):
    _, a, b = samples["cura-abs-nosettings"]
    orig, _ = scan(a, CURA)
    new, _ = scan(b, CURA)
    for lo, ln in zip(orig, new):
        if lo.blocks:
            assert _e_per_mm(ln.blocks[0].moves) == pytest.approx(_e_per_mm(lo.blocks[0].moves), rel=1e-3)


def test_fields_are_placed_in_the_parts_own_box(sliced, capsys):
    """The foam's frame is the part's box, to the walls' outer edges, as ``foamslicer slice`` places
    it: a field along the 20 mm box takes its values from x = 0 to 20 there (it was put half a bead
    in, over the walls' centre lines: 0.5..0.989 in the part)."""
    src, _ = sliced["abs"]
    capsys.readouterr()
    assert cli.main(["postprocess", str(src), "-o", str(Path(src).with_name("x.gcode")), "--foam", "knearest",
                     "--field", "stretch=linear from=0,0,0 to=20,0,0 values=0.5,1", "-q"]) == 2
    assert "field 'stretch' ranges 0.5..1 in the part" in capsys.readouterr().err


def test_orca_settings_names_and_environment():
    lines = gcode_samples.orca(rel=True).split("\n")
    cfg = read_config(lines, ORCA)
    assert cfg["retraction_length"] == "0.8" and cfg["filament_flow_ratio"] == "0.98"
    s = Settings(cfg, env={"SLIC3R_RETRACTION_LENGTH": "1.5"}, dialect=ORCA)
    assert s.number("retract_length", 0.0) == 1.5
    assert s.number("extrusion_multiplier", 1.0) == 0.98
    assert s.number("infill_overlap", 0.0, of=0.4) == pytest.approx(0.06)
    top = read_config(gcode_samples.orca(rel=True, feature_style=True).split("\n"), ORCA)   # block at the start
    assert top["z_hop"] == "0.4"


def test_cura_settings_block():
    lines = gcode_samples.cura(rel=True).split("\n")
    raw = cura_settings(lines)
    assert raw["material_diameter"] == "1.75" and raw["retraction_amount"] == "0.8"
    assert "infill_sparse_density" not in raw                 # a formula
    cfg = cura_config(lines, env={"CURA_RETRACTION_AMOUNT": "6.5", "CURA_MATERIAL_FLOW": "95"})
    assert cfg["retract_length"] == "6.5"
    assert "extrusion_multiplier" not in cfg and "filament_diameter" not in cfg     # Cura's own lines' E per mm
    assert cfg["infill_overlap"] == "10%" and cfg["retract_lift"] == "0" and cfg["travel_speed"] == "150"
    assert cura_config(gcode_samples.cura(rel=True, settings=False).split("\n"), env={}) == {"layer_height": "0.2"}
    # "Connect Infill Lines": the lines joined all along the wall, which the foam's ends then are too.
    assert "infill_anchor_max" not in cfg
    assert cura_config(lines, env={"CURA_ZIG_ZAGGIFY_INFILL": "True"})["infill_anchor_max"] == "1000"
    # Cura's infill density is a percentage, whatever its value: 1 is 1% (once the whole, the densest foam).
    for percent, fraction in (("1", 0.01), ("0.5", 0.005), ("20", 0.2), ("100", 1.0)):
        cfg = cura_config(lines, env={"CURA_INFILL_SPARSE_DENSITY": percent})
        assert sparse_density(Settings(cfg, env={})) == pytest.approx(fraction), percent


@pytest.mark.parametrize("name", ["orca-rel", "bambu-abs-hop", "cura-abs", "cura-abs-nosettings"])
def test_sample_truncated_or_done_left_untouched(samples, tmp_path, capsys, name):
    _, a, b = samples[name]
    for what, data in (("truncated", "\n".join(a[: len(a) * 2 // 3])), ("done", "\n".join(b)),
                       ("unknown", "\n".join(ln for ln in a if "generated" not in ln.lower()))):
        f = tmp_path / f"{what}.gcode"
        f.write_text(data)
        capsys.readouterr()
        assert cli.main(["postprocess", str(f), *FOAM]) == 2, what
        assert f.read_text() == data
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "left untouched" in err[0], (what, err)


# -- the Cura post-processing script (plugins/cura/FoamslicerFoam.py), Cura's base class stubbed ---

def _cura_layer_list(text):
    """A Cura-shaped list: the header, the start code, one element per ;LAYER:, the end code."""
    lines = text.splitlines(keepends=True)
    gen = next(k for k, ln in enumerate(lines) if ln.startswith(";Generated with"))
    marks = [k for k, ln in enumerate(lines) if ln.startswith(";LAYER:")]
    end = max(k for k, ln in enumerate(lines) if ln.startswith(";TIME_ELAPSED:")) + 1
    cuts = [0, gen + 1, *marks, end, len(lines)]
    return ["".join(lines[a:b]) for a, b in itertools.pairwise(cuts)]


@pytest.fixture
def cura_script(monkeypatch):
    import importlib.util
    import json
    import types

    class Script:                                    # the part of Cura's Script the plugin uses
        def __init__(self):
            self.values = {}

        def getSettingValueByKey(self, key):
            if key in self.values:
                return self.values[key]
            return json.loads(self.getSettingDataString())["settings"][key]["default_value"]

    pkg, scripts, base = (types.ModuleType(n) for n in ("PostProcessingPlugin", "PostProcessingPlugin.scripts",
                                                         "PostProcessingPlugin.Script"))
    pkg.__path__, scripts.__path__ = [], []
    base.Script = Script
    for m in (pkg, scripts, base):
        monkeypatch.setitem(sys.modules, m.__name__, m)
    path = Path(__file__).resolve().parents[1] / "plugins" / "cura" / "FoamslicerFoam.py"
    spec = importlib.util.spec_from_file_location("PostProcessingPlugin.scripts.FoamslicerFoam", path)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, mod)
    spec.loader.exec_module(mod)
    return mod


def test_cura_script_settings_json(cura_script):
    import json

    data = json.loads(cura_script.FoamslicerFoam().getSettingDataString())
    assert data["key"] == "FoamslicerFoam" and data["version"] == 2
    assert set(data["settings"]) == {"foam", "mu", "theta", "cell", "label", "fields", "executable"}
    assert data["settings"]["foam"]["type"] == "enum" and data["settings"]["executable"]["default_value"] == "foamslicer"
    assert all("label" in v and "type" in v and "default_value" in v for v in data["settings"].values())


@pytest.mark.parametrize("kind", ["relative-fw", "absolute"])
def test_cura_script_execute(cura_script, kind):
    text = gcode_samples.cura(rel=kind != "absolute", firmware=kind != "absolute", settings=False)
    data = _cura_layer_list(text)
    assert "".join(data) == text and sum(d.startswith(";LAYER:") for d in data) == 8
    script = cura_script.FoamslicerFoam()
    script.values = {"executable": f"{sys.executable} -m slicer.cli", "mu": 0.5, "label": 0.1}
    out = script.execute(list(data))
    assert out is not data and len(out) == len(data)
    assert [d.split("\n", 1)[0] for d in out] == [d.split("\n", 1)[0] for d in data]   # same elements
    assert out[0].splitlines()[-1].startswith(HEADER + " foam=cone") and "mu=0.5" in out[0]
    assert out[-1] == data[-1] and out[1] == data[1]
    changed = [k for k, (a, b) in enumerate(zip(data, out)) if a != b]
    layers, _ = scan(text.split("\n"), CURA)
    # The header (;TIME:, ;Filament used:), the layers with foam, and from the first of them on each
    # layer's ;TIME_ELAPSED:, moved by the time the foam added before it.
    first = min(lay.index for lay in layers if lay.blocks)
    assert changed == [0] + [2 + lay.index for lay in layers if lay.index >= first]
    joined = "".join(out).split("\n")
    assert _outside_blocks(text.split("\n"), CURA) == _outside_blocks(_without_header(joined), CURA)
    ea, eb = _machine_at_block_ends(text.split("\n"), CURA), _machine_at_block_ends(joined, CURA)
    n = 5 if kind == "absolute" else 4                # the E axis counts only in absolute mode
    assert len(ea) == len(eb) == 4 and all(np.allclose(s[:n], t[:n], atol=1e-4) for s, t in zip(ea, eb))


def test_cura_script_cell_follows_curas_infill_density_and_takes_a_path_with_spaces(cura_script, tmp_path,
                                                                                   monkeypatch):
    """Cell size 0 (the default) has the engine choose the cell for Cura's Infill Density, which the
    script passes on (the cell was 2 mm whatever the density); the executable may be a path with
    spaces, unquoted (it was split at the space)."""
    tool = tmp_path / "my tools" / "foamslicer"
    tool.parent.mkdir()
    tool.write_text(f"#!/bin/sh\nexec '{sys.executable}' -m slicer.cli \"$@\"\n")
    tool.chmod(tool.stat().st_mode | stat.S_IXUSR)
    data = _cura_layer_list(gcode_samples.cura(rel=True, settings=False))
    cells = {}
    for density in ("10", "40"):
        monkeypatch.setenv("CURA_INFILL_SPARSE_DENSITY", density)
        script = cura_script.FoamslicerFoam()
        script.values = {"executable": str(tool), "label": 0.1}
        out = script.execute(list(data))
        assert out is not data
        header = next(ln for ln in out[0].splitlines() if ln.startswith(HEADER))
        cells[density] = float(header.split(" cell=")[1].split()[0])
    assert cells["10"] > 1.5 * cells["40"]
    monkeypatch.setattr(cura_script.os, "name", "nt")
    assert cura_script.executable_words('"C:\\Program Files\\Py\\python.exe" -m slicer.cli') == \
        ["C:\\Program Files\\Py\\python.exe", "-m", "slicer.cli"]


def test_cura_script_leaves_default_mu_and_theta_to_a_fields_file(cura_script, tmp_path):
    """mu and theta at their defaults are not passed: a fields file's constant mu applies (it met the
    script's --mu 0.6 and was refused as a second value, the G-code left unchanged); a mu set in
    Cura is passed."""
    fields = tmp_path / "f.toml"
    fields.write_text('[mu]\ntype = "constant"\nvalue = 0.5\n')
    script = cura_script.FoamslicerFoam()
    script.values = {"executable": f"{sys.executable} -m slicer.cli", "fields": str(fields), "label": 0.1}
    assert "--mu" not in script._command("a", "b") and "--theta" not in script._command("a", "b")
    data = _cura_layer_list(gcode_samples.cura(rel=True, settings=False))
    out = script.execute(list(data))
    assert out is not data and "mu=0.5" in out[0]
    script.values.update(mu=0.7, theta=50.0)
    cmd = script._command("a", "b")
    assert cmd[cmd.index("--mu"):][:4] == ["--mu", "0.7", "--theta", "50.0"]


def test_cura_script_failure_leaves_data(cura_script, tmp_path):
    data = _cura_layer_list(gcode_samples.cura(rel=True, settings=False))
    script = cura_script.FoamslicerFoam()
    script.values = {"executable": str(tmp_path / "no-such-foamslicer")}
    assert script.execute(data) is data
    script.values = {"executable": f"{sys.executable} -m slicer.cli"}
    broken = [data[0].replace("Cura_SteamEngine", "something")] + data[1:]    # foamslicer refuses it
    assert script.execute(broken) is broken


@pytest.mark.parametrize("name", ["orca-abs", "bambu-rel-hop", "cura-rel-fw", "cura-abs-nosettings"])
def test_reported_filament_matches_file(samples, name):
    from slicer.postprocess import postprocess

    dialect, a, _ = samples[name]
    foam = cli.foam_from_args(cli.build_parser().parse_args(["postprocess", "x", *FOAM]))
    out, rep = postprocess(a, foam, Settings(read_config(a, dialect, env={}), env={}, dialect=dialect), dialect)
    moves = [m for m in read_moves(out) if isinstance(m, Move)]
    assert rep.filament_after == pytest.approx(moves[-1].e, abs=1e-4)
    assert rep.filament_before == pytest.approx([m for m in read_moves(a) if isinstance(m, Move)][-1].e)


def _island_of(moves, islands):
    """The indices of the islands the extrusions' midpoints are nearest."""
    ext = [m for m in moves if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0)]
    pts = shapely.points([((m.x0 + m.x) / 2, (m.y0 + m.y) / 2) for m in ext])
    return {int(np.argmin([shapely.distance(i, p) for i in islands])) for p in pts}


def test_foam_split_between_the_blocks_of_a_layer(tmp_path):
    """Two copies of a box: PrusaSlicer prints each one's infill as its own block; each block's foam
    stays in the island its own infill was in."""
    src = slice_mesh(box_mesh((15, 15, 4)), tmp_path, "two", "--fill-density", "20%", "--duplicate", "2")
    dst = tmp_path / "two-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    a, b = _lines(src), _lines(dst)
    orig, _ = scan(a, PRUSA)
    new, _ = scan(b, PRUSA)
    checked = 0
    for lo, ln in zip(orig, new):
        if len(lo.blocks) < 2:
            continue
        assert len(lo.blocks) == len(ln.blocks) == 2
        width = next(m.width for blk in lo.blocks for m in blk.moves if m.e > m.e0)
        region, _ = layer_regions(lo, PRUSA, width, 0.25)
        islands = list(region.geoms)
        assert len(islands) == 2
        for bo, bn in zip(lo.blocks, ln.blocks):
            mine = _island_of(bo.moves, islands)
            assert len(mine) == 1 and _island_of(bn.moves, islands) == mine
        checked += 1
    assert checked >= 3
    assert _outside_blocks(a) == _outside_blocks(b[:1] + b[2:])
    ea, eb = _machine_at_block_ends(a), _machine_at_block_ends(b)
    assert all(np.allclose(s[:5], t[:5], atol=1e-4) for s, t in zip(ea, eb))


def test_share_paths_an_island_without_infill_gets_foam_only_from_a_block_in_its_walls():
    """An island of the foam region with none of a block's infill in it: once the nearest block's,
    which filled an object without infill (0%, or combined onto another layer) with another object's
    foam. It is left out, unless the wall island (outer walls' outline) around it holds a block's
    infill: then that block's (a pocket of the same object)."""
    from slicer.postprocess import Block, block_extrusion, island_owners, share_paths

    def block(x0, x1, y):
        return Block(0, 0, 0, [Move(1, x0, y, 0.2, 0.0, x1, y, 0.2, 1.0, 1800, "G1", 0, "Internal infill")])

    region = shapely.MultiPolygon([shapely.box(0, 0, 10, 10), shapely.box(20, 0, 30, 10), shapely.box(40, 0, 45, 10)])
    paths = [np.array([[1.0, 1.0], [9.0, 9.0]]), np.array([[21.0, 5.0], [29.0, 5.0]]),
             np.array([[41.0, 2.0], [44.0, 2.0]])]
    a, b = block(1, 9, 5), block(21, 29, 5)          # nothing of either in the third island
    got = share_paths([block_extrusion(a), block_extrusion(b)], region, paths)
    assert [len(g) for g in got] == [1, 1]
    assert got[0][0] is paths[0] and got[1][0] is paths[1]
    assert share_paths([block_extrusion(a)], region, paths) == [[paths[0]]]
    # The third island inside the walls around b's (one object, its interior cut in two).
    walls = shapely.MultiPolygon([shapely.box(-1, -1, 11, 11), shapely.box(19, -1, 46, 11)])
    assert island_owners([block_extrusion(a), block_extrusion(b)], region, walls).tolist() == [0, 1, 1]
    got = share_paths([block_extrusion(a), block_extrusion(b)], region, paths, material=walls)
    assert [len(g) for g in got] == [1, 2] and got[1][1] is paths[2]
    assert share_paths([block_extrusion(a)], region, paths, material=walls) == [[paths[0]]]


def test_streamed_layer_by_layer(sliced, tmp_path, monkeypatch):
    """The edit holds about one layer: lines read minus lines written stays under the longest
    layer; a file read as head and tail (big files) gives the same output."""
    from slicer.remaining import timeline

    src, dst = sliced["abs"]
    lines = _lines(src)
    layers, _ = scan(lines, PRUSA)
    longest = max(lay.end - lay.start for lay in layers)
    read = [0]

    def source():
        for ln in lines:
            read[0] += 1
            yield ln

    lag, out = [], []

    def emit(ln):
        out.append(ln)
        lag.append(read[0] - len(out))

    cfg = Settings(read_config(lines, PRUSA), env={}, dialect=PRUSA)
    foam = pp.foam_for(cli.build_parser().parse_args(["postprocess", "x", *FOAM]), cfg)
    fw = pp.file_firmware(lines)
    rep = pp.postprocess_stream(lambda: (read.__setitem__(0, 0), source())[1], foam, cfg, PRUSA, emit, limits=fw)
    rep.time_after, after = timeline(out, fw)
    assert list(pp.retime(out, rep, after)) == _lines(dst)                # as the command writes it
    assert 0 < max(lag) <= longest + 2 < len(lines) / 2
    # Two worker processes (slicer.layerpool): the same lines, read at most 2 x 2 layers further ahead.
    lag, out = [], []
    pp.postprocess_stream(lambda: (read.__setitem__(0, 0), source())[1], foam, cfg, PRUSA, emit, threads=2)
    assert list(pp.retime(out, rep, after)) == _lines(dst)
    assert 0 < max(lag) <= 5 * (longest + 2)
    monkeypatch.setattr(pp, "_PEEK", 12000)          # the config block (8 kB) in the last 12 kB
    assert Path(src).stat().st_size > 2 * 12000
    big = tmp_path / "big.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(big), *FOAM, "-q"]) == 0
    assert _lines(big) == _lines(dst)


def test_retraction_from_the_file_where_settings_are_silent(tmp_path):
    """A Cura file without its settings block: the foam's travels retract as the file does (5 mm at
    35 mm/s here), not by the 0.8 mm default."""
    src, dst = tmp_path / "c.gcode", tmp_path / "c-foam.gcode"
    src.write_text(gcode_samples.cura(rel=True, settings=False, retract=5.0))
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    a, b = _lines(src), _lines(dst)
    layers, _ = scan(b, CURA)
    new = [ln for lay in layers for blk in lay.blocks for ln in b[blk.start:blk.end]]
    retracts = {ln for ln in new if ln.startswith("G1 E-")}
    assert retracts == {"G1 E-5 F2100"}
    ea, eb = _machine_at_block_ends(a, CURA), _machine_at_block_ends(b, CURA)
    assert all(np.allclose(s[:4], t[:4], atol=1e-4) for s, t in zip(ea, eb))


def test_object_labels_end_a_block(tmp_path):
    """With --gcode-label-objects an object's infill is followed by '; stop printing object' and the
    next object's label, in the same feature: those lines stay, where they were."""
    src = slice_mesh(box_mesh((15, 15, 4)), tmp_path, "lab", "--fill-density", "20%", "--duplicate", "2",
                     "--gcode-label-objects")
    dst = tmp_path / "lab-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    a, b = _lines(src), _lines(dst)
    labels = [ln for ln in a if "printing object" in ln or ln.startswith("M486")]
    assert labels and [ln for ln in b if "printing object" in ln or ln.startswith("M486")] == labels
    layers, _ = scan(a, PRUSA)
    assert all(not any("printing object" in ln for ln in a[blk.start:blk.end]) for lay in layers for blk in lay.blocks)
    assert _outside_blocks(a) == _outside_blocks(b[:1] + b[2:])
    ea, eb = _machine_at_block_ends(a), _machine_at_block_ends(b)
    assert len(ea) == len(eb) > 0 and all(np.allclose(s[:5], t[:5], atol=1e-4) for s, t in zip(ea, eb))


def _block_lifts(lines, dialect=PRUSA):
    """(z, height) of each lift inside the sparse-infill blocks: a move up in Z alone."""
    layers, _ = scan(lines, dialect)
    return [(round(m.z0, 3), round(m.z - m.z0, 3)) for lay in layers for blk in lay.blocks for m in blk.moves
            if m.z > m.z0 + 1e-9 and (m.x, m.y) == (m.x0, m.y0)]


@pytest.mark.parametrize("option, env, allowed", [
    (("--retract-lift-below", "2"), {}, lambda z: z <= 2),
    (("--retract-lift-above", "3"), {}, lambda z: z >= 3),
    (("--retract-lift-below", "2"), {"SLIC3R_RETRACT_LIFT_BELOW": "1.3"}, lambda z: z <= 1.3),
])
def test_the_foam_lifts_only_where_prusaslicer_does(tmp_path, monkeypatch, option, env, allowed):
    """PrusaSlicer lifts on retraction only where ``retract_lift_above <= z`` and, where
    ``retract_lift_below`` is more than 0, ``z <= retract_lift_below`` (the environment's SLIC3R_
    variable winning, as for every setting). The foam once lifted at every height: up to z 7.25 with
    lifts below 2 mm only, from z 1.25 with lifts above 5 mm only."""
    src = slice_mesh(box_mesh((20, 20, 6)), tmp_path, "lift", "--fill-density", "20%", "--retract-lift", "0.4",
                     *option)
    for var, value in env.items():
        monkeypatch.setenv(var, value)
    dst = tmp_path / "lift-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    old, new = _block_lifts(_lines(src)), _block_lifts(_lines(dst))
    if not env:
        assert old and all(allowed(z) for z, _ in old)          # PrusaSlicer's own, for the record
    assert new and all(allowed(z) and h == 0.4 for z, h in new), new


@pytest.mark.parametrize("extra, lifts", [
    ((), True),
    (("; retract_lift_enforce = Top Only",), False),             # the foam is no top surface
    (("; retract_lift_enforce = Bottom Only",), False),          # nor on the first layer (here)
    (("; retract_lift_below = 0.9",), True),                    # of the foam's 0.6 .. 1.2
    (("; retract_lift_above = 5",), False),
])
def test_orcas_lift_limits(tmp_path, extra, lifts):
    """Orca's z_hop is limited by the same ``retract_lift_above``/``retract_lift_below`` and, with
    ``retract_lift_enforce``, to top or bottom surfaces."""
    text = gcode_samples.orca(rel=True, feature_style=True)
    text = text.replace("; z_hop = 0.4", "\n".join(("; z_hop = 0.4", *extra)))
    src, dst = tmp_path / "o.gcode", tmp_path / "o-foam.gcode"
    src.write_text(text)
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    new = _block_lifts(_lines(dst), ORCA)
    assert bool(new) == lifts and all(z <= 0.9 for z, _ in new if "below" in "".join(extra)), new


TWO_TOOLS = ("--fill-density", "20%", "--nozzle-diameter", "0.4,0.4", "--filament-diameter", "1.75,2.85",
             "--infill-extruder", "2", "--retract-length", "0.8,1.5", "--extrusion-multiplier", "1,0.9",
             "--temperature", "210,215", "--first-layer-temperature", "210,215",
             "--retract-length-toolchange", "2,3", "--retract-lift", "0.4,0.3")


def test_infill_of_its_own_extruder(tmp_path, capsys):
    """Infill printed by a second extruder (--infill-extruder 2): PrusaSlicer writes the next
    feature's tool change (T0, after its retraction and lift) after the infill's last move, before
    the next ``;TYPE:``. That ends the block there (once refused: 'a tool change (T0) inside a
    sparse-infill block'): the foam is printed by T1 with T1's settings (its 2.85 mm filament and
    extrusion multiplier 0.9, its 1.5 mm retraction and 0.3 mm lift), the machine at the tool change
    as the file left it, the tool change and the lines after it as they were. A tool change between
    a block's extrusions is still refused."""
    from slicer import shells

    src = slice_mesh(box_mesh((20, 20, 6)), tmp_path, "tools", *TWO_TOOLS)
    dst = tmp_path / "tools-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    a, b = _lines(src), _lines(dst)
    tools = [ln for ln in a if re.fullmatch(r"T\d+", ln)]
    assert len(tools) > 4 and [ln for ln in b if re.fullmatch(r"T\d+", ln)] == tools
    layers_a, _ = scan(a, PRUSA)
    layers, state_at = scan(b, PRUSA)
    blocks = [blk for lay in layers for blk in lay.blocks]
    assert any(a[blk.end] == "T0" for lay in layers_a for blk in lay.blocks)
    assert blocks and all(state_at[blk.start][4] == 1 for blk in blocks)
    assert _kept_around_blocks(a, b)
    ea, eb = _machine_at_block_ends(a), _machine_at_block_ends(b)
    assert len(ea) == len(eb) and all(np.allclose(s[:5], t[:5], atol=1e-4) and s[5:] == t[5:]
                                      for s, t in zip(ea, eb))
    flow = shells.bead_area(0.45, 0.3) / (np.pi * 2.85 ** 2 / 4) * 0.9
    assert [_e_per_mm(blk.moves) for blk in blocks] == pytest.approx([flow] * len(blocks), rel=1e-3)
    moves = [m for blk in blocks for m in blk.moves]
    assert 1.5 in {round(m.e0 - m.e, 3) for m in moves if m.e < m.e0 and (m.x, m.y, m.z) == (m.x0, m.y0, m.z0)}
    assert {h for _, h in _block_lifts(b)} == {0.3}

    blk = layers_a[len(layers_a) // 2].blocks[0]
    k = next(m.line for m in blk.moves if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0))
    mid = tmp_path / "mid.gcode"
    mid.write_text("\n".join(a[:k] + ["T0"] + a[k:]))
    _refused_and_untouched(mid, tmp_path, capsys, [], f"line {k + 1}: a tool change (T0) between the extrusions")


def test_infill_type_carried_over_the_layer_change_is_replaced(tmp_path):
    """PrusaSlicer writes ``;TYPE:`` only where the type changes, across ``;LAYER_CHANGE`` too (as its
    G-code viewer reads it). With the infill on its own extruder and no wipe tower it alternates the
    tools' order from layer to layer, so every other layer begins with T1's infill and no
    ``;TYPE:Internal infill``: those layers once kept PrusaSlicer's infill (13 of 24 replaced, exit 0).
    Every layer with infill under the type in force is foam now, begun at its first extrusion: the
    layer's Z move, travel and unretraction before it stay as they were."""
    src = slice_mesh(box_mesh((20, 20, 6)), tmp_path, "carried", *TWO_TOOLS)
    a = _lines(src)
    infill = [m for m in read_moves(a) if m.feature == "Internal infill" and m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0)]
    firsts = {}
    for m in read_moves(a):
        if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0):
            firsts.setdefault(m.layer, m)
    carried = [n for n, m in firsts.items() if m.feature == "Internal infill"
               and not any(ln.startswith(";TYPE:") for ln in a[_layer_start(a, n):m.line])]
    assert len(carried) >= 5                            # layers that begin with the infill, no ;TYPE: before it
    layers, _ = scan(a, PRUSA)
    assert {lay.index for lay in layers if any(pp._extrudes(m) for b in lay.blocks for m in b.moves)} == \
        {m.layer for m in infill}
    dst = tmp_path / "carried-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    b = _lines(dst)
    assert not {a[m.line - 1] for m in infill} & set(b)     # none of PrusaSlicer's infill lines is left
    assert _kept_around_blocks(a, b)
    for n in carried:                                   # the lines before the layer's first extrusion kept
        k, kb, line = _layer_start(a, n), _layer_start(b, n), firsts[n].line - 1
        assert [ln for ln in b[kb:kb + line - k] if not TOLD.match(ln)] == [ln for ln in a[k:line] if not TOLD.match(ln)]


def _layer_start(lines, n):
    """The index of layer n's ``;LAYER_CHANGE`` line (0-based layers)."""
    return [i for i, ln in enumerate(lines) if ln == ";LAYER_CHANGE"][n]


def _infill_filament(lines):
    """The filament the sparse-infill blocks of a PrusaSlicer file extrude (mm)."""
    layers, _ = scan(lines, PRUSA)
    return sum(m.e - m.e0 for lay in layers for b in lay.blocks for m in b.moves if pp._extrudes(m))


@pytest.mark.parametrize("options", [("--infill-extrusion-width", "250%"),
                                     ("--extrusion-width", "0.7", "--infill-extrusion-width", "0"),
                                     ("--infill-extrusion-width", "150%", "--extrusion-width", "0.5"),
                                     ("--infill-extrusion-width", "0.8")],
                         ids=["pct-of-layer", "extrusion-width", "pct-over-extrusion-width", "header"])
def test_the_cell_is_chosen_for_prusaslicers_infill_width(tmp_path, options):
    """The foam's cell is chosen for the width PrusaSlicer printed its infill at, so the foam uses about
    the filament of the infill it replaces (0.92 of it at the default width). PrusaSlicer 2.5 takes
    ``infill_extrusion_width = 250%`` of the layer height (0.5 mm at 0.2 mm), and where it is 0 takes
    ``extrusion_width``: the cell was once chosen for 250% of the nozzle (half the filament), or for
    its 1.125-nozzle default (1.33 times it at 0.7 mm). The header's ``; infill extrusion width =``
    is what PrusaSlicer resolved, for the first object: it wins over a settings block that does not
    hold it (here the block's 0.8 turned into 0, as for a 3MF project's per-object width)."""
    src = slice_mesh(box_mesh((20, 20, 6)), tmp_path, "w", "--fill-density", "20%", *options)
    if options[-1] == "0.8":
        text = src.read_text()
        assert "; infill extrusion width = 0.80mm" in text
        src.write_text(text.replace("; infill_extrusion_width = 0.8\n", "; infill_extrusion_width = 0\n"))
    dst = tmp_path / "w-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    assert 0.8 < _infill_filament(_lines(dst)) / _infill_filament(_lines(src)) < 1.1


def test_infill_spacing_and_anchor_as_prusaslicer_takes_them(tmp_path):
    """With both widths 0, PrusaSlicer's infill is 1.125 times the infill extruder's nozzle (0.675 mm
    for 0.6, its header rounding it to 0.68mm: the rule's exact width is kept where the header agrees
    to its two decimals), and ``infill_anchor_max = N%`` is N% of the infill's line spacing at the
    layer height (its ``group_fills``), not of the nozzle."""
    from slicer import shells

    src = slice_mesh(box_mesh((12, 12, 3)), tmp_path, "auto", "--fill-density", "20%", "--extrusion-width", "0",
                     "--infill-extrusion-width", "0", "--nozzle-diameter", "0.6", "--layer-height", "0.3",
                     "--infill-anchor-max", "200%")
    lines = _lines(src)
    assert "; infill extrusion width = 0.68mm" in lines and ";WIDTH:0.675" in lines
    cfg = Settings(read_config(lines), env={})
    spacing = shells.bead_spacing(0.675, 0.3)
    assert pp._infill_spacing(cfg) == pytest.approx(spacing)
    assert pp.infill_anchor_max(cfg) == pytest.approx(2 * spacing)


def test_a_solid_infill_is_left_as_it_is(tmp_path, capsys):
    """At ``fill_density = 100%`` PrusaSlicer 2.5 still types its infill ``Internal infill``: solid
    lines, which foam once replaced (12,872 paths, twice the print time). A 100% sparse infill is a
    solid part: the file gets the header and nothing else (its time and filament lines as they are
    for the estimate), and the summary says why."""
    src = slice_mesh(box_mesh((20, 20, 6)), tmp_path, "solid", "--fill-density", "100%", "--fill-pattern", "rectilinear")
    a = _lines(src)
    assert any(ln == ";TYPE:Internal infill" for ln in a)
    dst = tmp_path / "solid-foam.gcode"
    capsys.readouterr()
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM]) == 0
    b = _lines(dst)
    assert b[1].startswith(HEADER) and [ln for ln in a if not TOLD.match(ln)] == \
        [ln for ln in _without_header(b) if not TOLD.match(ln)]
    err = capsys.readouterr().err
    assert "0 infill blocks replaced" in err and "a sparse-infill density of 100% is solid" in err


def test_commands_after_the_last_extrusion_stay_after_the_foam(sliced, tmp_path):
    """A block's non-motion commands keep their order around its extrusions: those before its last
    extrusion go to the foam's start, those after it (the next feature's fan, temperature, ...) after
    the foam and its hand-over (they all went to the start)."""
    src, _ = sliced["abs"]
    a = _lines(src)
    layers, _ = scan(a, PRUSA)
    blk = next(blk for lay in layers for blk in lay.blocks)
    ext = [m.line for m in blk.moves if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0)]
    a[ext[-1]:ext[-1]] = ["M106 S77"]             # after the last extrusion (line numbers are 1-based)
    a[ext[1]:ext[1]] = ["M106 S66"]               # between the extrusions
    work, dst = tmp_path / "cmd.gcode", tmp_path / "cmd-foam.gcode"
    work.write_text("\n".join(a))
    assert cli.main(["postprocess", str(work), "-o", str(dst), *FOAM, "-q"]) == 0
    b = _lines(dst)
    new = next(blk for lay in scan(b, PRUSA)[0] for blk in lay.blocks)
    lines = b[new.start:new.end]
    extruding = [m.line - 1 - new.start for m in new.moves if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0)]
    assert lines.index("M106 S66") < extruding[0] and lines.index("M106 S77") > extruding[-1]
    assert lines[-1] == "M106 S77" and _outside_blocks(a) == _outside_blocks(b[:1] + b[2:])


def test_cancel_object_commands_end_a_block():
    lines = gcode_samples.orca(rel=True).split("\n")
    k = next(i for i, ln in enumerate(lines) if ln == ";TYPE:Sparse infill")
    lines[k + 6:k + 6] = ["M625", "EXCLUDE_OBJECT_END NAME=box"]
    layers, _ = scan(lines, ORCA)
    blk = next(b for lay in layers for b in lay.blocks)
    assert (blk.start, blk.end) == (k + 1, k + 6)


def test_cura_script_without_end_marker(cura_script):
    text = gcode_samples.cura(rel=True, settings=False)
    text = text.replace(";End of Gcode\n", "")
    data = _cura_layer_list(text)
    script = cura_script.FoamslicerFoam()
    script.values = {"executable": f"{sys.executable} -m slicer.cli"}
    out = script.execute(list(data))
    assert len(out) == len(data) and out[-1] == data[-1] and HEADER in out[0]
    layers, _ = scan(text.split("\n"), CURA)
    first = min(lay.index for lay in layers if lay.blocks)       # the header and the layers from there on
    assert [k for k, (a, b) in enumerate(zip(data, out)) if a != b] == [0] + [2 + lay.index for lay in layers
                                                                           if lay.index >= first]


@settings(max_examples=120, deadline=None)
@given(st.lists(st.lists(st.tuples(st.floats(0, 60), st.floats(0, 60)), min_size=1, max_size=5), min_size=1,
                max_size=6),
       st.booleans(), st.booleans(), st.floats(0, 0.8), st.booleans(), st.booleans())
def test_block_writer_chain_writes_what_travel_and_extrude_write(paths, rel, fw, retracted, lifted, joined):
    """BlockWriter.extrude_chain: the lines of travel + extrude path by path (retracted, lifted or
    firmware-retracted at the start), E equal within the printed digits, the same machine after."""
    from slicer.postprocess import BlockWriter, Machine

    paths = [np.array(p, float) for p in paths]
    if joined:                          # each path starts where the one before ended
        for a, b in itertools.pairwise(paths):
            b[0] = a[-1]
    cfg = Settings({"retract_lift": "0.4"}, env={})
    start = Machine(x=5.0, y=5.0, z=0.4, e_axis=12.5, rel=rel, f=1800.0, retracted=retracted, fw=fw)
    one, chain = BlockWriter(start, cfg, firmware=fw), BlockWriter(start, cfg, firmware=fw)
    for w in (one, chain):
        w.lifted = lifted
    for p in paths:
        one.travel(float(p[0][0]), float(p[0][1]), 0.6, retract=False)
        one.extrude(p, 0.6, 0.0333, 2400.0)
    chain.extrude_chain(paths, 0.6, 0.0333, 2400.0)

    def split(lines):
        return [(ln.split()[0], {w[0]: float(w[1:]) for w in ln.split()[1:]}) for ln in lines]

    a, b = split(one.lines), split(chain.lines)
    assert [(c, sorted(w)) for c, w in a] == [(c, sorted(w)) for c, w in b]
    for (_, wa), (_, wb) in zip(a, b):
        for k in wa:
            assert abs(wa[k] - wb[k]) <= (2e-5 if k == "E" else 0.0), (k, wa, wb)
    sa, sb = vars(one.s), vars(chain.s)
    assert {k: v for k, v in sa.items() if k not in ("e_axis", "fed")} == \
        {k: v for k, v in sb.items() if k not in ("e_axis", "fed")}
    assert abs(sa["e_axis"] - sb["e_axis"]) < 1e-9 and abs(sa["fed"] - sb["fed"]) < 1e-4
    assert abs(one.rounding - chain.rounding) < 1e-4


def test_out_naming_the_input_edits_it_in_place(sliced, tmp_path):
    """``-o`` naming the input file itself is the in-place edit, not an output over an input."""
    src = tmp_path / "box.gcode"
    src.write_bytes(sliced["abs"][0].read_bytes())
    assert cli.main(["postprocess", str(src), "-o", str(src), *FOAM, "-q"]) == 0
    assert src.read_bytes() == sliced["abs"][1].read_bytes()


def test_editing_in_place_keeps_the_files_permissions(sliced, tmp_path):
    """A private G-code (0600) stays private when edited in place: the new file takes the old one's mode."""
    src = tmp_path / "box.gcode"
    src.write_bytes(sliced["abs"][0].read_bytes())
    src.chmod(0o600)
    assert cli.main(["postprocess", str(src), *FOAM, "-q"]) == 0
    assert stat.S_IMODE(src.stat().st_mode) == 0o600 and src.read_bytes() == sliced["abs"][1].read_bytes()


@pytest.mark.parametrize("bad, words", [
    ("G1 E1e300 F100", "it feeds 1e+300 mm of filament in one move"),
    ("G4 P1e20", "a dwell of 1e+17 s is more than a day"),
    ("G1 X1e30 Y100", "X 1e+30 mm is beyond any printer"),
])
def test_a_number_no_printer_takes_leaves_the_file_untouched(sliced, tmp_path, capsys, bad, words):
    """A damaged line in PrusaSlicer's file (in its middle layer): refused with the file and the line,
    the file left as it was. (E1e300 once made the filament count 1e300, to which no later move's
    filament added anything: only the layers before it had their infill replaced, 23 of 50.)"""
    src, _ = sliced["abs"]
    lines = _lines(src)
    changes = [k for k, ln in enumerate(lines) if ln.startswith(";LAYER_CHANGE")]
    at = changes[len(changes) // 2] + 1
    lines.insert(at, bad)
    f = tmp_path / "damaged.gcode"
    data = "\n".join(lines).encode()
    f.write_bytes(data)
    assert cli.main(["postprocess", str(f), *FOAM]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"foamslicer: error: {f}, line {at + 1}: '{bad}': {words}"), err
    assert f.read_bytes() == data
    assert [p.name for p in tmp_path.iterdir()] == ["damaged.gcode"]


@pytest.mark.parametrize("offset", ["0.1", "-0.1"])
def test_the_foam_prints_where_the_files_own_infill_does_under_a_z_offset(sliced, tmp_path, offset):
    """PrusaSlicer's ``z_offset`` (Orca's too) is added to every Z the file moves to, not to its ``;Z:``
    comments: the foam prints at the height of the infill it replaces (it once printed at the ``;Z:``
    height, 0.1 mm below it or above it), and is the foam of the part's own heights, the same as
    without the offset but for its Z words."""
    folder = tmp_path / "zoff"
    folder.mkdir()
    src = slice_mesh(box_mesh((20, 20, 6)), folder, "box-abs", "--fill-density", "20%", "--z-offset", offset)
    dst = folder / "box-abs-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    orig, _ = scan(_lines(src), PRUSA)
    new, _ = scan(_lines(dst), PRUSA)

    def heights(lay):
        return {round(m.z, 4) for b in lay.blocks for m in b.moves if m.e > m.e0 and (m.x, m.y) != (m.x0, m.y0)}

    checked = 0
    for lo, ln in zip(orig, new):
        if heights(lo):
            assert heights(ln) == heights(lo) == {round(lo.z + float(offset), 4)}, (lo.z, heights(ln))
            checked += 1
    assert checked >= 5

    def without_z(lines):                 # (and without the lines that name the slicing's time and offset)
        return [re.sub(r" Z-?[0-9.]+", "", ln) for ln in lines if not ln.startswith(("; generated by", "; z_offset"))]
    assert without_z(_lines(dst)) == without_z(_lines(sliced["abs"][1]))


def test_out_dash_is_refused_and_writes_no_file(sliced, tmp_path, capsys, monkeypatch):
    """``-o -`` asks for standard output, which postprocess does not write: refused in one line (it
    once wrote a file named ``-`` in the current folder), the G-code untouched."""
    monkeypatch.chdir(tmp_path)
    _refused_and_untouched(sliced["abs"][0], tmp_path, capsys, ("-o", "-", "-q"),
                           "-o -: standard output is not supported; give a file name")
    assert [p.name for p in tmp_path.iterdir()] == ["work.gcode"]


# -- real CuraEngine 4.13 output (tests/data, see its README.md) ------------------------------------

CURA_DATA = Path(__file__).resolve().parent / "data"


def _sparse_rates(lines):
    """{layer: E per mm of its sparse-infill blocks} of a Cura file."""
    layers, _ = scan(lines, CURA)
    return {lay.index: _e_per_mm([m for b in lay.blocks for m in b.moves]) for lay in layers
            if any(pp._extrudes(m) for b in lay.blocks for m in b.moves)}


def _cell(lines):
    return float(next(ln for ln in lines if ln.startswith(HEADER)).split(" cell=")[1].split()[0])


def test_cura_infill_before_walls_is_replaced(tmp_path):
    """Cura's default "Infill Before Walls" writes ``;MESH:`` right after the ``;TYPE:FILL`` that
    begins a layer. That ended the block before its first extrusion, so nothing was replaced, and
    the file was stamped as post-processed (exit 0). Now the FILL run is the block, and the
    ``;MESH:`` line stays where it was."""
    src, dst = CURA_DATA / "cura-ender3-grid20.gcode", tmp_path / "foam.gcode"
    a = _lines(src)
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    b = _lines(dst)
    orig, _ = scan(a, CURA)
    new, _ = scan(b, CURA)
    blocks = [(lay.index, blk) for lay in orig for blk in lay.blocks if any(map(pp._extrudes, blk.moves))]
    assert len(blocks) == 6
    assert all(a[blk.start - 2].startswith(";TYPE:FILL") and a[blk.start - 1].startswith(";MESH:")
               for _, blk in blocks)
    for k, blk in blocks:
        (nb,) = new[k].blocks
        assert b[nb.start - 1] == a[blk.start - 1] and b[nb.start:nb.end] != a[blk.start:blk.end]
        assert len([m for m in nb.moves if pp._extrudes(m)]) > 20
    assert _outside_blocks(a, CURA) == _outside_blocks(_without_header(b), CURA)
    ea, eb = _machine_at_block_ends(a, CURA), _machine_at_block_ends(b, CURA)
    assert len(ea) == len(eb) == 6
    for s, t in zip(ea, eb):
        assert np.allclose(s[:5], t[:5], atol=1e-4) and s[5:] == t[5:]


def test_sparse_infill_none_of_which_is_replaced_is_refused(tmp_path, capsys):
    """A file with sparse infill that extrudes, none of which could be replaced (here its walls are
    all inner walls: no closed outer wall, no region for the foam), is refused in one line and left
    untouched: it was written with the header that says it is post-processed, exit 0. A file with
    no sparse infill at all still gets the header and exit 0."""
    src = tmp_path / "c.gcode"
    text = gcode_samples.cura(rel=True).replace(";TYPE:WALL-OUTER", ";TYPE:WALL-INNER")
    src.write_text(text)
    capsys.readouterr()
    assert cli.main(["postprocess", str(src), *FOAM, "-q"]) == 2
    assert src.read_text() == text
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "4 sparse-infill blocks (;TYPE:FILL) but none replaced" in err[0]
    assert "WALL-OUTER" in err[0] and "left untouched" in err[0]
    src.write_text(gcode_samples.cura(rel=True).replace(";TYPE:FILL", ";TYPE:SKIN"))
    assert cli.main(["postprocess", str(src), *FOAM, "-q"]) == 0
    assert _lines(src)[12].startswith(HEADER)


def test_combined_infill_layers_get_the_foam_of_their_thickness(tmp_path, monkeypatch):
    """Cura's "Infill Layer Thickness" of 0.4 mm on 0.2 mm layers: the infill every other layer (8,
    10; 6 and 11, by the skins, one layer thick), 0.4 mm thick, at twice the E per mm. The foam is
    extruded as Cura's own lines there, where it got one layer's E per mm (40% of what it needed,
    with the filament's diameter known, as the Cura script always passes it), and it is taken at the
    middle of its slab (0.2 mm below the layer's top, not 0.1)."""
    src, dst = CURA_DATA / "cura-ender3-combined.gcode", tmp_path / "foam.gcode"
    for key, value in (("MATERIAL_DIAMETER", "1.75"), ("INFILL_SPARSE_THICKNESS", "0.4"),
                       ("INFILL_SPARSE_DENSITY", "20")):
        monkeypatch.setenv("CURA_" + key, value)
    taken = []
    group = pp.FoamLayers.group

    def recorded(self, z, region, *rest):
        if region is not None:
            taken.append(z)
        return group(self, z, region, *rest)

    monkeypatch.setattr(pp.FoamLayers, "group", recorded)
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q", "--threads", "1"]) == 0
    cura, foam = _sparse_rates(_lines(src)), _sparse_rates(_lines(dst))
    assert sorted(cura) == sorted(foam) == [6, 8, 10, 11]
    assert cura[8] == pytest.approx(2 * cura[6], rel=1e-3) and cura[11] == pytest.approx(cura[6], rel=1e-3)
    for k in cura:
        assert foam[k] == pytest.approx(cura[k], rel=2e-3), k
    assert taken == pytest.approx([1.4, 1.7, 2.1, 2.4])


@pytest.mark.parametrize("diameter", [None, "1.75"])
def test_cura_foam_extrudes_as_curas_own_lines(tmp_path, monkeypatch, diameter):
    """Cura extrudes w x h over the filament's area (x its flow): 0.4 x 0.2 mm of 1.75 mm filament,
    0.03326 E per mm, a rectangle where ``bead_area``'s stadium is 11% less. The foam gets the E per
    mm of Cura's own lines whether the diameter is known or not (with it, it got the stadium's)."""
    if diameter:
        monkeypatch.setenv("CURA_MATERIAL_DIAMETER", diameter)
    src, dst = CURA_DATA / "cura-ender3-grid20.gcode", tmp_path / "foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    cura, foam = _sparse_rates(_lines(src)), _sparse_rates(_lines(dst))
    assert len(cura) == 6 and sorted(foam) == sorted(cura)
    for k in cura:
        assert cura[k] == pytest.approx(0.4 * 0.2 / (np.pi * 1.75 ** 2 / 4), rel=1e-3)
        assert foam[k] == pytest.approx(cura[k], rel=2e-3), k


def test_cura_without_an_infill_density_takes_that_of_its_own_infill(tmp_path, monkeypatch):
    """A Cura file whose settings do not give the infill density (CuraEngine's own output; Cura's
    ``;SETTING_3`` holds the profile's changes only, so a print at the profile's density has none):
    the foam's cell is chosen for the density of the file's own infill (a 20% grid here), not the
    2 mm default cell, which took 2.5 times Cura's filament."""
    src = CURA_DATA / "cura-ender3-grid20.gcode"
    out = {}
    for density in (None, "20"):
        if density:
            monkeypatch.setenv("CURA_INFILL_SPARSE_DENSITY", density)
        dst = tmp_path / f"foam-{density}.gcode"
        assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
        out[density] = _lines(dst)
    assert _cell(out[None]) == pytest.approx(_cell(out["20"]), rel=0.05)
    found = pp.object_infill(lambda: iter(_lines(src)), Settings({}, env={}, dialect=CURA), CURA)
    assert len(found) == 1 and found[0][1] / found[0][2] == pytest.approx(0.2, abs=0.01)
    a, b = ([m for m in read_moves(x) if isinstance(m, Move) and m.feature == "FILL"] for x in (_lines(src), out[None]))
    laid = [sum(m.e - m.e0 for m in ms if pp._extrudes(m)) for ms in (a, b)]
    assert laid[1] == pytest.approx(laid[0], rel=0.15)


def test_infill_of_a_second_nozzle_is_written_in_its_own_frame(tmp_path, monkeypatch, capsys):
    """An Ultimaker 3 with the infill on its second extruder: Cura writes T1's moves less its nozzle's
    offset (18 mm in X, "Offset with Extruder", its default). The foam goes where T1's own infill
    was; it was written in T0's frame, 18 mm beside the part. Where the settings do not give the
    offsets, the file is refused in one line, with the shift it measures."""
    src, dst = CURA_DATA / "cura-um3-t1-infill.gcode", tmp_path / "foam.gcode"
    monkeypatch.setenv("CURA_INFILL_SPARSE_DENSITY", "20")
    capsys.readouterr()
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the sparse infill of T1 lies outside the walls" in err[0], err
    assert "-18.0, 0.0 mm" in err[0] and "CURA_MACHINE_NOZZLE_OFFSET_X" in err[0] and not dst.exists()
    monkeypatch.setenv("CURA_MACHINE_NOZZLE_OFFSET_X", "0,18")
    monkeypatch.setenv("CURA_MACHINE_NOZZLE_OFFSET_Y", "0,0")
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    a, b = _lines(src), _lines(dst)
    orig, _ = scan(a, CURA, _widths(a, CURA))
    new, _ = scan(b, CURA)
    checked = 0
    for lo, ln in zip(orig, new):
        cura = np.array([(m.x, m.y) for blk in lo.blocks for m in blk.moves if pp._extrudes(m)]).reshape(-1, 2)
        segs = [m for blk in ln.blocks for m in blk.moves if pp._extrudes(m)]
        if not len(cura):
            continue
        assert len(segs) > 20
        foam = np.array([(m.x, m.y) for m in segs])
        assert (foam.min(axis=0) > cura.min(axis=0) - 0.5).all() and (foam.max(axis=0) < cura.max(axis=0) + 0.5).all()
        region, _ = layer_regions(lo, CURA, 0.4, 0.15)         # T0's walls, in T0's frame
        lines = shapely.linestrings([[(m.x0 + 18, m.y0), (m.x + 18, m.y)] for m in segs])
        assert shapely.covers(region.buffer(2e-3), lines).all()
        checked += 1
    assert checked == 6
    ea, eb = _machine_at_block_ends(a, CURA), _machine_at_block_ends(b, CURA)
    assert len(ea) == len(eb) == 6
    for s, t in zip(ea, eb):
        assert np.allclose(s[:5], t[:5], atol=1e-4) and s[5:] == t[5:]
    # Cura's "Offset with Extruder" off: the moves are all in one frame.
    cfg = cura_config([], env={"CURA_MACHINE_NOZZLE_OFFSET_X": "0,18",
                               "CURA_MACHINE_USE_EXTRUDER_OFFSET_TO_OFFSET_COORDS": "False"})
    assert cfg["extruder_offset"] == "0x0"
    assert cura_config([], env={"CURA_MACHINE_NOZZLE_OFFSET_X": "0,18"})["extruder_offset"] == "0x0,18x0"


@pytest.mark.parametrize("env", [{}, {"CURA_RETRACTION_ENABLE": "False", "CURA_RETRACTION_AMOUNT": "6.5",
                                      "CURA_RETRACTION_HOP_ENABLED": "True", "CURA_MACHINE_FIRMWARE_RETRACT": "True"}])
def test_curas_retraction_off_is_honoured(tmp_path, monkeypatch, env):
    """Cura's "Enable Retraction" off (as for flexible filament): the foam neither retracts nor lifts.
    With the Cura script's settings, which pass the retraction amount all the same (it retracted 6.5
    mm), and with none, where the file never retracts between its extrusions (it took the end code's
    2 mm retraction for the file's)."""
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    src, dst = CURA_DATA / "cura-ender3-noretract.gcode", tmp_path / "foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    b = _lines(dst)
    new, _ = scan(b, CURA)
    blocks = [(lay, blk) for lay in new for blk in lay.blocks if any(map(pp._extrudes, blk.moves))]
    assert len(blocks) == 6
    for lay, blk in blocks:
        assert not [m for m in blk.moves if m.e < m.e0 or m.z != lay.z or m.kind == "G10"]
    assert not [ln for ln in b if ln.startswith(("G10", "G11"))]
    assert [ln for ln in b if ln.startswith("G1 E-")] == [ln for ln in _lines(src) if ln.startswith("G1 E-")]


def test_griffin_header_time_and_material_are_made_true(tmp_path, monkeypatch):
    """Ultimaker's printers and Digital Factory take a Griffin file's time and material from its
    header (``;PRINT.TIME:``, ``;EXTRUDER_TRAIN.<n>.MATERIAL.VOLUME_USED:``; there is no ``;TIME:``):
    the time is moved by what the foam adds to the estimate, each volume scaled by its tool's
    filament, new over old (T1 prints the infill here, T0 the rest); they were left as they were.
    CuraEngine's command line leaves them out: they are put in as Cura writes them."""
    from slicer.estimate import estimate

    text = (CURA_DATA / "cura-um3-t1-infill.gcode").read_text()
    text = text.replace(";PRINT.GROUPS:1", ";PRINT.TIME:289\n;PRINT.GROUPS:1")
    for n, volume in ((0, 1250), (1, 150)):
        text = text.replace(f";EXTRUDER_TRAIN.{n}.NOZZLE.DIAMETER",
                            f";EXTRUDER_TRAIN.{n}.MATERIAL.VOLUME_USED:{volume}\n;EXTRUDER_TRAIN.{n}.NOZZLE.DIAMETER")
    src, dst = tmp_path / "u.gcode", tmp_path / "u-foam.gcode"
    src.write_text(text)
    monkeypatch.setenv("CURA_MACHINE_NOZZLE_OFFSET_X", "0,18")
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q", "--cell", "1.5"]) == 0
    a, b = _lines(src), _lines(dst)

    def told(lines, key):
        return int(next(ln for ln in lines if ln.startswith(key)).split(":")[1])

    shift = estimate(b, pp.file_firmware(b)).total_s - estimate(a, pp.file_firmware(a)).total_s
    assert abs(shift) > 5 and told(b, ";PRINT.TIME:") == round(289 + shift)
    laid = []
    for lines in (a, b):
        st = pp._Stream(lines, CURA)
        for _ in st.moves():
            pass
        laid.append(st.laid)
    assert laid[1][0] == pytest.approx(laid[0][0]) and laid[1][1] > 1.2 * laid[0][1]
    assert told(b, ";EXTRUDER_TRAIN.0.MATERIAL.VOLUME_USED:") == 1250
    assert told(b, ";EXTRUDER_TRAIN.1.MATERIAL.VOLUME_USED:") == round(150 * laid[1][1] / laid[0][1])
    assert _outside_blocks(a, CURA) == _outside_blocks(_without_header(b), CURA)


def test_curas_firmware_retraction_setting():
    """Cura's setting is ``machine_firmware_retract`` (fdmprinter.def.json); the one read,
    ``machine_firmware_retraction``, is none of Cura's, so the file's or the script's value was never
    seen."""
    assert cura_config([], env={"CURA_MACHINE_FIRMWARE_RETRACT": "True"})["use_firmware_retraction"] == "1"
    assert cura_config([], env={"CURA_MACHINE_FIRMWARE_RETRACT": "False"})["use_firmware_retraction"] == "0"
    assert "use_firmware_retraction" not in cura_config([], env={"CURA_MACHINE_FIRMWARE_RETRACTION": "True"})


def test_cura_script_passes_each_extruders_settings(cura_script, monkeypatch):
    """The Cura script passes every extruder's value, as a list where they differ (an Ultimaker 3's
    nozzle offsets, retraction), which the engine reads per tool; and the settings the engine reads
    for Cura now: retraction_enable, infill_sparse_thickness, machine_firmware_retract, the offsets.
    It passed extruder 0's values only, and machine_firmware_retraction, which Cura has not."""
    import types

    class Stack:                                   # the part of Cura's container stacks the script reads
        def __init__(self, values, extruders=()):
            self.values, self.extruderList = values, list(extruders)

        def getProperty(self, key, prop):
            assert prop == "value"
            return self.values.get(key)

    common = {"layer_height": 0.2, "infill_sparse_thickness": 0.4, "retraction_enable": True,
              "retraction_combing": "off", "machine_firmware_retract": False, "machine_use_extruder_offset_to_offset_coords": True,
              "infill_sparse_density": 20.0, "machine_nozzle_offset_y": 0.0}
    extruders = [Stack({**common, "machine_nozzle_offset_x": 0.0, "retraction_amount": 6.5}),
                 Stack({**common, "machine_nozzle_offset_x": 18.0, "retraction_amount": 4.5})]
    app = types.SimpleNamespace(getGlobalContainerStack=lambda: Stack({}, extruders))
    pkg, mod = types.ModuleType("cura"), types.ModuleType("cura.CuraApplication")
    pkg.__path__ = []
    mod.CuraApplication = types.SimpleNamespace(getInstance=lambda: app)
    monkeypatch.setitem(sys.modules, "cura", pkg)
    monkeypatch.setitem(sys.modules, "cura.CuraApplication", mod)
    env = cura_script._cura_environment()
    assert env == {"CURA_LAYER_HEIGHT": "0.2", "CURA_INFILL_SPARSE_THICKNESS": "0.4", "CURA_RETRACTION_ENABLE": "True",
                   "CURA_RETRACTION_COMBING": "off", "CURA_MACHINE_FIRMWARE_RETRACT": "False", "CURA_INFILL_SPARSE_DENSITY": "20.0",
                   "CURA_MACHINE_USE_EXTRUDER_OFFSET_TO_OFFSET_COORDS": "True", "CURA_MACHINE_NOZZLE_OFFSET_Y": "0.0",
                   "CURA_MACHINE_NOZZLE_OFFSET_X": "0.0,18.0", "CURA_RETRACTION_AMOUNT": "6.5,4.5"}
    cfg = cura_config([], env)
    assert cfg["extruder_offset"] == "0x0,18x0" and cfg["retract_length"] == "6.5,4.5"
    assert cfg["only_retract_when_crossing_perimeters"] == "0"          # combing off: every long travel retracts
    assert cfg["infill_every_layers"] == "2" and cfg["use_firmware_retraction"] == "0" and cfg["fill_density"] == "20%"
    s = Settings(cfg, env={}, dialect=CURA)
    assert [s.number("retract_length", 0.0, index=t) for t in (0, 1)] == [6.5, 4.5]
    assert pp.extruder_shifts(s)(1) == (18.0, 0.0)


def test_a_field_file_named_with_a_line_break_stays_in_the_header_comment(sliced, tmp_path):
    """The foam's header line names its fields, an image's file among them: a picture named
    ``"d\\nM104 S300.png"`` wrote ``M104 S300`` as a command of its own. Its break is escaped."""
    from PIL import Image

    src, _ = sliced["abs"]
    Image.new("L", (8, 8), 128).save(tmp_path / "d\nM104 S300.png")
    fields = tmp_path / "fields.toml"
    fields.write_text('[sigma]\ntype = "image"\nfile = "d\\nM104 S300.png"\nbox = [0, 0, 40, 40]\n'
                      'range = [0.5, 1.0]\n')
    out = tmp_path / "out.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(out), *FOAM, "-q", "--fields", str(fields)]) == 0
    lines = _lines(out)
    assert not [ln for ln in lines if ln.startswith("M104 S300")]
    head = next(ln for ln in lines if ln.startswith(HEADER))
    assert "d\\nM104 S300.png" in head


def test_a_pipe_input_is_refused_in_one_line(tmp_path):
    """postprocess reads its input three times (head and tail, the foam's density, the layers): from a pipe
    (``<(cat f.gcode)``, ``/dev/stdin``) the later reads found nothing (``no ;LAYER_CHANGE markers``, of
    a file that has them), and a named pipe's second open waited for ever. Refused before it is opened,
    in one line that says why, exit 2, nothing written."""
    import os

    src = slice_mesh(box_mesh((20, 20, 4)), tmp_path, "box", "--fill-density", "20%")
    fifo = tmp_path / "fifo.gcode"
    os.mkfifo(fifo)
    out = tmp_path / "out.gcode"
    for source, data in (("/dev/stdin", src.read_bytes()), (str(fifo), None)):
        r = subprocess.run([sys.executable, "-m", "slicer.cli", "postprocess", source, "-o", str(out), "-q"],
                           input=data, capture_output=True, timeout=60)
        err = r.stderr.decode().strip().splitlines()
        assert r.returncode == 2 and err == [f"foamslicer: error: {source}: not a regular file (a pipe or a device); "
                                             "postprocess reads its input several times: give a file, not a pipe"], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.gcode", "box.stl", "fifo.gcode"]


# -- PrusaSlicer 3MF projects with per-object settings; the file's own retraction rule --------------

def _prusa_3mf(path, objects):
    """A PrusaSlicer project: one box per ``(size, (x, y), settings)`` of ``objects``, at (x, y) on the
    bed, with its own settings (``{"fill_density": "60%"}``) in Metadata/Slic3r_PE_model.config, as
    PrusaSlicer writes an object's settings there."""
    import zipfile

    core = "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"
    resources, items, config = [], [], []
    for k, (size, (x, y), own) in enumerate(objects, start=1):
        m = box_mesh(size)
        verts = "".join(f'<vertex x="{a}" y="{b}" z="{c}"/>' for a, b, c in m.vertices)
        tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in m.faces)
        resources.append(f'<object id="{k}" type="model"><mesh><vertices>{verts}</vertices>'
                         f'<triangles>{tris}</triangles></mesh></object>')
        items.append(f'<item objectid="{k}" transform="1 0 0 0 1 0 0 0 1 {x} {y} 0" printable="1"/>')
        meta = "".join(f'  <metadata type="object" key="{a}" value="{b}"/>\n' for a, b in own.items())
        config.append(f' <object id="{k}" instances_count="1">\n{meta}  <volume firstid="0" lastid="{len(m.faces) - 1}">\n'
                      '   <metadata type="volume" key="volume_type" value="ModelPart"/>\n  </volume>\n </object>\n')
    model = (f'<?xml version="1.0" encoding="UTF-8"?>\n<model unit="millimeter" xml:lang="en-US" xmlns="{core}" '
             'xmlns:slic3rpe="http://schemas.slic3r.org/3mf/2017/06">\n'
             ' <metadata name="slic3rpe:Version3mf">1</metadata>\n'
             f' <resources>{"".join(resources)}</resources>\n <build>{"".join(items)}</build>\n</model>\n')
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("[Content_Types].xml", '<?xml version="1.0" encoding="UTF-8"?>\n<Types xmlns="http://schemas.'
                   'openxmlformats.org/package/2006/content-types"><Default Extension="rels" ContentType="application/'
                   'vnd.openxmlformats-package.relationships+xml"/><Default Extension="model" ContentType="application/'
                   'vnd.ms-package.3dmanufacturing-3dmodel+xml"/></Types>')
        z.writestr("_rels/.rels", '<?xml version="1.0" encoding="UTF-8"?><Relationships xmlns="http://schemas.'
                   'openxmlformats.org/package/2006/relationships"><Relationship Target="/3D/3dmodel.model" Id="rel0" '
                   'Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/></Relationships>')
        z.writestr("3D/3dmodel.model", model)
        z.writestr("Metadata/Slic3r_PE_model.config",
                   '<?xml version="1.0" encoding="UTF-8"?>\n<config>\n' + "".join(config) + "</config>\n")
    return path


def _slice_twins(folder, name, second: dict, *options, first: dict | None = None):
    """Two 16 x 16 x 4 mm boxes of one PrusaSlicer project, object 1 at Y < 100 and object 2 at Y > 100
    on the bed, each with its own settings, sliced by prusa-slicer (as ``slice_mesh``)."""
    from prusaslicer import PRUSA_SLICER, PrusaSlicerMissing

    if PRUSA_SLICER is None:
        raise PrusaSlicerMissing("prusa-slicer is not on PATH: install it (Debian: apt-get install -y prusa-slicer)")
    project = _prusa_3mf(Path(folder) / f"{name}.3mf", [((16, 16, 4), (92, 80), first or {}),
                                                      ((16, 16, 4), (92, 104), second)])
    out = Path(folder) / f"{name}.gcode"
    run = subprocess.run([PRUSA_SLICER, *BASE_OPTIONS, *options, "-o", str(out), str(project)],
                         capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0 and out.exists(), run.stderr[-2000:]
    return out


def _objects_of(block):
    """The objects (1: Y < 100, 2: Y > 100) a block's extrusions lie in."""
    return {1 if (m.y0 + m.y) / 2 < 100 else 2 for m in block.moves if pp._extrudes(m)}


@pytest.mark.parametrize("second, options", [
    ({"fill_density": "0%"}, ()),
    ({"fill_density": "0%"}, ("--gcode-label-objects",)),
    ({"infill_every_layers": "2"}, ("--layer-height", "0.15", "--first-layer-height", "0.2")),
])
def test_an_object_without_infill_on_a_layer_gets_no_foam_from_another_objects_block(tmp_path, second, options):
    """Object 2 hollow (0% infill) or with its infill combined onto every other layer: on a layer
    where it has no sparse-infill block, its island of the foam region went to the nearest block,
    object 1's, which filled it (4784 foam lines in the hollow box; with labels, inside object 1's
    label; with combined infill, filled there and again by its own 0.3 mm foam on the next layer).
    Each block's foam now stays in the objects its own infill is in."""
    src = _slice_twins(tmp_path, "twins", second, "--fill-density", "20%", *options)
    dst = tmp_path / "twins-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q", "--threads", "1"]) == 0
    a, b = _lines(src), _lines(dst)
    orig, _ = scan(a, PRUSA)
    new, _ = scan(b, PRUSA)
    alone = 0
    for lo, ln in zip(orig, new):
        assert len(lo.blocks) == len(ln.blocks)
        for bo, bn in zip(lo.blocks, ln.blocks):
            assert _objects_of(bn) <= _objects_of(bo), lo.z
        alone += set().union(*(_objects_of(bo) for bo in lo.blocks)) == {1}
    assert alone >= 5
    if second["fill_density" if "fill_density" in second else "infill_every_layers"] == "0%":
        assert not any(2 in _objects_of(bn) for lay in new for bn in lay.blocks)
    if "--gcode-label-objects" in options:              # each block inside its object's label
        labels = [ln for ln in a if ln.startswith("; printing object") or ln.startswith("; stop printing object")]
        assert labels and labels == [ln for ln in b if ln.startswith(("; printing object", "; stop printing object"))]
    assert _outside_blocks(a) == _outside_blocks(_without_header(b))


@pytest.mark.parametrize("combined", [1, 2])
def test_each_block_is_extruded_and_taken_at_its_own_thickness(tmp_path, monkeypatch, combined):
    """Object ``combined`` prints its infill every other layer, 0.3 mm thick (PrusaSlicer's per-object
    infill_every_layers = 2), on 0.15 mm layers: a layer's two blocks, of 0.15 and 0.3 mm (each after
    its own ``;HEIGHT:``), both got the height of the layer's last ``;HEIGHT:``, one 1.85 times the
    filament it needed, the other half. Each is now extruded as its own infill was (E per mm), and
    its foam is taken at the middle of its own slab."""
    own = {"infill_every_layers": "2"}
    src = _slice_twins(tmp_path, "every", own if combined == 2 else {}, "--fill-density", "20%", "--layer-height",
                       "0.15", "--first-layer-height", "0.2", first=own if combined == 1 else None)
    taken = []
    group = pp.FoamLayers.group

    def recorded(self, z, region, *rest):
        taken.append((z, 1 if region.centroid.y < 100 else 2))
        return group(self, z, region, *rest)

    monkeypatch.setattr(pp.FoamLayers, "group", recorded)
    dst = tmp_path / "every-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q", "--threads", "1"]) == 0
    orig, _ = scan(_lines(src), PRUSA)
    new, _ = scan(_lines(dst), PRUSA)
    both = 0
    for lo, ln in zip(orig, new):
        heights = {}
        for bo, bn in zip(lo.blocks, ln.blocks):
            if not any(map(pp._extrudes, bo.moves)):
                continue
            (obj,) = _objects_of(bo)
            heights[obj] = bo.height
            assert bn.height == bo.height
            assert _e_per_mm(bn.moves) == pytest.approx(_e_per_mm(bo.moves), rel=2e-3), (lo.z, obj)
            assert (lo.z - bo.height / 2, obj) in [(pytest.approx(z), o) for z, o in taken]
        if len(heights) == 2:
            assert heights[combined] == pytest.approx(0.3) and heights[3 - combined] == pytest.approx(0.15)
            both += 1
    assert both >= 5


def test_each_object_gets_the_foam_of_its_own_infill_density(tmp_path, capsys):
    """A project at 20% infill whose object 2 is set to 60%: the file's settings hold only the 20%,
    which chose the foam of both objects: object 2 got 39% of its infill's filament. Each object's
    foam is now chosen for its own infill's density (measured; the objects at the settings' density
    get it exactly); ``--infill-density`` gives every object one."""
    src = _slice_twins(tmp_path, "dens", {"fill_density": "60%"}, "--fill-density", "20%", "--fill-pattern",
                       "rectilinear")

    def laid(lines):
        """{object: filament of its sparse-infill blocks}."""
        out = {1: 0.0, 2: 0.0}
        for lay in scan(lines, PRUSA)[0]:
            for blk in lay.blocks:
                for m in blk.moves:
                    if pp._extrudes(m):
                        out[1 if (m.y0 + m.y) / 2 < 100 else 2] += m.e - m.e0
        return out

    before = laid(_lines(src))
    assert before[2] > 2.5 * before[1]
    dst = tmp_path / "dens-foam.gcode"
    capsys.readouterr()
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q", "--threads", "1"]) == 0
    after = laid(_lines(dst))
    for obj in (1, 2):
        assert after[obj] == pytest.approx(before[obj], rel=0.2), obj
    assert re.search(r"foam paths \(each object's at its own infill's density: 20%, (59|6\d)[.\d]*%\); filament",
                     capsys.readouterr().err)
    head = next(ln for ln in _lines(dst) if ln.startswith(HEADER))
    densities = head.split(" infill_densities=")[1].split()[0].split(",")
    assert densities[0] == "20%" and float(densities[1].rstrip("%")) == pytest.approx(60, abs=3)
    one = tmp_path / "one-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(one), *FOAM, "-q", "--infill-density", "20%"]) == 0
    assert " infill_densities=" not in next(ln for ln in _lines(one) if ln.startswith(HEADER))
    assert laid(_lines(one))[2] < 0.6 * before[2]
    assert _cell(_lines(one)) == pytest.approx(_cell(_lines(dst)))
    capsys.readouterr()
    assert cli.main(["postprocess", str(src), "-o", str(one), *FOAM, "-q", "--infill-density", "150%"]) == 2
    assert "--infill-density 150% is out of range" in capsys.readouterr().err


def test_object_densities_around_the_setting():
    """Objects measuring alike are one group at the setting; several groups: the one nearest the
    setting (within 1.5 times) is at it and the others scaled as it is (a pattern that lays more
    lines than its density); none that near, or no setting: each at its measurement."""
    from slicer.postprocess import object_densities

    assert object_densities([(0.25, 1.0), (0.26, 1.0)], 0.2) == [0.2, 0.2]
    assert object_densities([(0.25, 1.0), (0.75, 1.0), (0.0, 1.0)], 0.2) == pytest.approx([0.2, 0.6, None])
    assert object_densities([(0.05, 1.0), (0.32, 1.0)], 0.2) == pytest.approx([0.05, 0.32])     # 0.32: 1.6 times
    assert object_densities([(0.05, 1.0), (0.2, 2.0)], 0.8) == pytest.approx([0.05, 0.1])
    assert object_densities([(0.21, 1.0), (0.19, 1.0)], None) == pytest.approx([0.2, 0.2])
    assert object_densities([(2.0, 1.0), (0.2, 1.0)], 0.2) == [1.0, 0.2]


def _unretracted_travels(lines, least: float):
    """(travels in the sparse-infill blocks longer than ``least`` mm, those of them not retracted)."""
    long = bare = 0
    for lay in scan(lines, PRUSA)[0]:
        index = {id(m): k for k, m in enumerate(lay.moves)}
        for blk in lay.blocks:
            for m in blk.moves:
                k = index[id(m)]
                if m.e == m.e0 and np.hypot(m.x - m.x0, m.y - m.y0) > least and k:
                    long += 1
                    bare += lay.peaks[k - 1] - m.e0 < 1e-6
    return long, bare


@pytest.mark.parametrize("crossing", [False, True])
def test_foam_travels_retract_as_the_slicer_would(tmp_path, crossing):
    """PrusaSlicer retracts a travel longer than retract_before_travel (2 mm), unless
    only_retract_when_crossing_perimeters is set and the travel stays inside the infill's region:
    the foam retracted only travels that left its region or were longer than 20 mm (77 of its
    travels over 2 mm not retracted on a 20 mm box, where the file's own infill retracted all)."""
    options = ("--only-retract-when-crossing-perimeters",) if crossing else ()
    src = slice_mesh(box_mesh((20, 20, 5)), tmp_path, "box", "--fill-density", "20%", *options)
    a = _lines(src)
    assert f"; only_retract_when_crossing_perimeters = {int(crossing)}" in a
    assert "; retract_before_travel = 2" in a
    dst = tmp_path / "box-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    long, bare = _unretracted_travels(_lines(dst), 2.0)
    assert long > 50
    if crossing:
        assert bare > long / 2                           # inside the region: as the slicer, not retracted
    else:
        assert bare == 0 and _unretracted_travels(a, 2.0)[1] == 0


def test_a_blocks_height_and_width_comments_stay_with_the_foam(tmp_path):
    """Combined infill (``--infill-every-layers 2``): PrusaSlicer writes ``;HEIGHT:0.3`` after the
    block's ``;TYPE:Internal infill``, and the foam, extruded 0.3 mm thick, lost it (a viewer showed
    it 0.15 mm high). The block's height and width comments before its first extrusion stay at the
    start of the foam, and those after it after the foam, so every line outside the blocks reads the
    same height and width in force as before."""
    src = slice_mesh(box_mesh((20, 20, 5)), tmp_path, "every", "--fill-density", "20%", "--infill-every-layers", "2",
                     "--layer-height", "0.15", "--first-layer-height", "0.2")
    dst = tmp_path / "every-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    a, b = _lines(src), _without_header(_lines(dst))
    assert sum(ln == ";HEIGHT:0.3" for ln in a) >= 10
    assert sum(ln == ";HEIGHT:0.3" for ln in a) == sum(ln == ";HEIGHT:0.3" for ln in b)
    new, _ = scan(b, PRUSA)
    blocks = [blk for lay in new for blk in lay.blocks if any(map(pp._extrudes, blk.moves))]
    assert sum(blk.height == pytest.approx(0.3) for blk in blocks) >= 10
    for blk in blocks:
        first = next(m.line for m in blk.moves if pp._extrudes(m))
        assert any(ln.startswith(";WIDTH:") for ln in b[blk.start:first - 1])

    def in_force(lines):
        """The height and width comments in force at each line outside the blocks."""
        inside = {i for lay in scan(lines, PRUSA)[0] for blk in lay.blocks for i in range(blk.start, blk.end)}
        h = w = None
        out = []
        for i, ln in enumerate(lines):
            h = ln if ln.startswith(";HEIGHT:") else h
            w = ln if ln.startswith(";WIDTH:") else w
            if i not in inside:
                out.append((h, w))
        return out

    assert in_force(a) == in_force(b)


@pytest.mark.parametrize("dialect, config, inside", [
    (PRUSA, {}, False), (PRUSA, {"only_retract_when_crossing_perimeters": "1"}, True),
    (ORCA, {}, True), (ORCA, {"reduce_infill_retraction": "0"}, False),
    (CURA, {}, True), (CURA, cura_config([], env={"CURA_RETRACTION_COMBING": "off"}), False),
    (CURA, cura_config([], env={"CURA_RETRACTION_COMBING": "noskin"}), True),
])
def test_which_travels_inside_the_region_stay_unretracted(dialect, config, inside):
    """The rule of each slicer, where its settings say nothing as where they do: PrusaSlicer's
    only_retract_when_crossing_perimeters (off by default), Orca's and Bambu Studio's
    reduce_infill_retraction (on), Cura's combing (on, but for "off")."""
    from slicer.postprocess import BlockWriter, Machine

    start = Machine(x=5.0, y=5.0, z=0.4, e_axis=0.0, rel=False, f=1800.0, retracted=0.0)
    w = BlockWriter(start, Settings(config, env={}, dialect=dialect))
    assert w.inside_unretracted is inside


def _mesh_blocks(lines):
    """{mesh: [(layer, filament of the block, its extrusions' ends)]} of a Cura file's sparse-infill blocks."""
    out: dict = {}
    for lay in scan(lines, CURA)[0]:
        for blk in lay.blocks:
            ext = [m for m in blk.moves if pp._extrudes(m)]
            if ext:
                out.setdefault(pp._mesh_of(lay, blk), []).append(
                    (lay.index, sum(m.e - m.e0 for m in ext), np.array([(m.x, m.y) for m in ext])))
    return out


def test_a_cura_infill_mesh_gets_foam_at_its_own_density(tmp_path, capsys):
    """Cura's infill mesh ("Modify settings for infill of other models"), a 6 mm box at 60% with
    walls of its own inside a 16 mm box at 20%, prints its own ``;TYPE:FILL`` under
    ``;MESH:modc.stl``. The material was the even-odd area of all the outer walls, so the modifier's
    inside was a hole: its blocks got no foam and were replaced by a travel (the core printed hollow,
    exit 0). Each mesh's walls are now a region of their own, filled with foam at the mesh's own
    infill's density, inside its walls."""
    src, dst = CURA_DATA / "cura-ender3-infill-mesh.gcode", tmp_path / "foam.gcode"
    capsys.readouterr()
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q", "--threads", "1"]) == 0
    assert re.search(r"own infill's density: 2\d[.\d]*%, (5[5-9]|6\d)[.\d]*%\)", capsys.readouterr().err)
    before, after = _mesh_blocks(_lines(src)), _mesh_blocks(_lines(dst))
    assert sorted(before) == sorted(after) == ["big.stl", "modc.stl"]
    assert [k for k, _, _ in before["modc.stl"]] == [k for k, _, _ in after["modc.stl"]] == [8, 9, 10]
    for mesh in before:
        for (_, e0, _), (_, e1, ends) in zip(before[mesh], after[mesh]):
            assert e1 == pytest.approx(e0, rel=0.3), mesh
            inside = (np.abs(ends - 117.5) < 3).all(axis=1)       # the modifier's walls: 6 mm at the bed's centre
            assert inside.all() if mesh == "modc.stl" else not inside.any()


def test_a_block_that_gets_no_foam_is_left_as_the_slicer_wrote_it(tmp_path, capsys, monkeypatch):
    """A block none of whose lines lie in the foam's region (as the infill mesh's did, with the file's
    mesh comments not read) was replaced by a travel: the part printed hollow there, exit 0. It is
    now left as the slicer wrote it, and the summary says so."""
    import dataclasses

    monkeypatch.setattr(pp, "DIALECTS", (PRUSA, ORCA, dataclasses.replace(CURA, mesh=())))
    src, dst = CURA_DATA / "cura-ender3-infill-mesh.gcode", tmp_path / "foam.gcode"
    capsys.readouterr()
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q", "--threads", "1"]) == 0
    assert "7 infill blocks replaced by" in (err := capsys.readouterr().err)
    assert "3 left as the slicer wrote them (no foam region of theirs)" in err
    a, b = _lines(src), _without_header(_lines(dst))
    (orig, _), (new, _) = scan(a, CURA), scan(b, CURA)
    kept = [(lay.index, blk, nb) for lay, nl in zip(orig, new) for blk, nb in zip(lay.blocks, nl.blocks)
            if pp._mesh_of(lay, blk) == "modc.stl" and any(map(pp._extrudes, blk.moves))]
    assert [k for k, _, _ in kept] == [8, 9, 10]
    assert all(a[blk.start:blk.end] == b[nb.start:nb.end] for _, blk, nb in kept)


def test_curas_gradual_infill_is_flattened_with_a_warning(tmp_path, capsys, monkeypatch):
    """Cura's "Gradual Infill Steps" (2 steps of 0.4 mm here): the infill halves in density at each
    step down from the top skins (all ``;TYPE:FILL``), which the foam, of one density, does not
    follow (Cura's densest layers, under the top skin, got half its filament), silently. It now
    says so in one line, where the settings give the steps (``;SETTING_3``, or the environment as
    the Cura script passes it)."""
    src, dst = CURA_DATA / "cura-ender3-gradual.gcode", tmp_path / "foam.gcode"
    rates = {lay.index: sum(m.e - m.e0 for b in lay.blocks for m in b.moves if pp._extrudes(m))
             for lay in scan(_lines(src), CURA)[0]}
    assert rates[11] == pytest.approx(2 * rates[9], rel=0.1) and rates[9] > 1.1 * rates[7]
    capsys.readouterr()
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    assert "warning" not in capsys.readouterr().err
    monkeypatch.setenv("CURA_GRADUAL_INFILL_STEPS", "2")
    assert cli.main(["postprocess", str(src), "-o", str(dst), *FOAM, "-q"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "warning" in err[0] and "Cura's gradual infill (2 steps" in err[0]
    assert "flattened: the foam has one density throughout" in err[0]
    assert cura_config([], env={"CURA_GRADUAL_INFILL_STEPS": "2"})["gradual_infill_steps"] == "2"


def test_no_foam_line_repeats_the_point_before_it(tmp_path):
    """The foam's points are written at 0.001 mm: two that print as one were both written, a line
    that moved nothing and fed filament in place (``G1 X124.530 Y96.612 E2.28317`` after the same X
    and Y at E2.28314), its E counted from the unrounded points."""
    src = slice_mesh(box_mesh((20, 20, 6)), tmp_path, "cube", "--fill-density", "20%")
    dst = tmp_path / "cube-foam.gcode"
    assert cli.main(["postprocess", str(src), "-o", str(dst), "-q"]) == 0
    moves = [m for m in read_moves(_lines(dst)) if isinstance(m, Move) and m.kind in ("G1", "G0")]
    still = [m for m in moves if m.e > m.e0 and (m.x, m.y) == (m.x0, m.y0) and m.z == m.z0]
    primes = {m.line for m in moves if m.e > m.e0 and (m.x, m.y) == (m.x0, m.y0)}
    text = _lines(dst)
    assert all("X" not in text[m.line - 1] for m in still), [text[m.line - 1] for m in still][:5]
    assert primes                                             # (PrusaSlicer's own primes, E only)
