"""``foamslicer postprocess`` on real PrusaSlicer G-code (prusa-slicer must be installed: CI installs it)."""

import itertools
import re
import shutil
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
TOLD = re.compile(r"^(M73 |;TIME_ELAPSED:|;TIME:|;Filament used:|; model printing time:"
                  r"|; *(estimated printing time \((normal|silent) mode\)|(total )?filament (used \[|cost|length|weight)))")


def _outside_blocks(lines, dialect=PRUSA):
    """The lines outside the sparse-infill blocks, but for those of TOLD."""
    layers, _ = scan(lines, dialect)
    inside = set()
    for lay in layers:
        for b in lay.blocks:
            inside.update(range(b.start, b.end))
    return [ln for i, ln in enumerate(lines) if i not in inside and not TOLD.match(ln)]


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
    total = estimate(b).total_s
    assert total > estimate(a).total_s + 60                     # the foam takes minutes longer here
    assert new[0][1] != old[0][1]
    normal = [(i, w) for i, w in new if "R" in w]
    silent = {i: w for i, w in new if "S" in w}
    assert len(normal) > 10 and len(silent) > 10
    for i, w in normal:
        done = estimate(b[:i]).total_s
        assert abs((total - done) / 60.0 - w["R"]) <= 0.5 + 0.02
        assert w["P"] == 100 if done >= total - 1e-6 else 0 <= 100 * done / total - w["P"] < 1.02
        q = silent.get(i + 1)                                  # PrusaSlicer writes P R, then Q S
        if q is not None:
            assert q["Q"] == w["P"]
    # S (minutes left in stealth mode) scaled by the time left on the new file over the old, each the
    # estimate less the estimate of the file cut there (not by the R's, rounded to the minute: their
    # ratio is 15% off where they are 9 or 13 minutes).
    total_a = estimate(a).total_s
    for (i, w), (j, v) in zip(old, new):
        if "S" in w and w["S"] >= 10:
            scale = (total - estimate(b[:j]).total_s) / (total_a - estimate(a[:i]).total_s)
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

    src, dst = sliced["abs"]
    a, b = _lines(src), _lines(dst)
    ea, eb = estimate(a), estimate(b)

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

    csrc, cdst = tmp_path / "c.gcode", tmp_path / "c-foam.gcode"
    csrc.write_text(gcode_samples.cura(rel=True, settings=False))
    assert cli.main(["postprocess", str(csrc), "-o", str(cdst), *FOAM, "-q"]) == 0
    ca, cb = _lines(csrc), _lines(cdst)
    shift = estimate(cb).total_s - estimate(ca).total_s
    time = [int(next(ln for ln in x if ln.startswith(";TIME:"))[6:]) for x in (ca, cb)]
    assert time[1] == round(time[0] + shift) and abs(shift) > 1
    last = [float([ln for ln in x if ln.startswith(";TIME_ELAPSED:")][-1].split(":")[1]) for x in (ca, cb)]
    assert last[1] - last[0] == pytest.approx(shift, abs=0.5)

    osrc, odst = tmp_path / "o.gcode", tmp_path / "o-foam.gcode"         # Orca's header
    osrc.write_text(gcode_samples.orca(rel=True))
    assert cli.main(["postprocess", str(osrc), "-o", str(odst), *FOAM, "-q"]) == 0
    oa, ob = _lines(osrc), _lines(odst)
    shift = estimate(ob).total_s - estimate(oa).total_s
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
        assert len(err) == 1 and "--threads" in err[0] and "1..32" in err[0]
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
    monkeypatch.delenv("FOAMSLICER_POSTPROCESS_CONFIG")
    _refused_and_untouched(src, tmp_path, capsys, ["--infill-smoothing", "2"], "--infill-smoothing")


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
    assert mb[-1].e > ma[-1].e                          # more filament: the foam is denser than 2 mm lines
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
    assert cfg["retract_length"] == "6.5" and cfg["extrusion_multiplier"] == "0.95"
    assert cfg["infill_overlap"] == "10%" and cfg["retract_lift"] == "0" and cfg["travel_speed"] == "150"
    assert cura_config(gcode_samples.cura(rel=True, settings=False).split("\n"), env={}) == {"layer_height": "0.2"}
    # "Connect Infill Lines": the lines joined all along the wall, which the foam's ends then are too.
    assert "infill_anchor_max" not in cfg
    assert cura_config(lines, env={"CURA_ZIG_ZAGGIFY_INFILL": "True"})["infill_anchor_max"] == "1000"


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


def test_share_paths_islands_without_infill_go_to_the_nearest_block():
    from slicer.postprocess import Block, block_extrusion, share_paths

    def block(x0, x1, y):
        return Block(0, 0, 0, [Move(1, x0, y, 0.2, 0.0, x1, y, 0.2, 1.0, 1800, "G1", 0, "Internal infill")])

    region = shapely.MultiPolygon([shapely.box(0, 0, 10, 10), shapely.box(20, 0, 30, 10), shapely.box(40, 0, 45, 10)])
    paths = [np.array([[1.0, 1.0], [9.0, 9.0]]), np.array([[21.0, 5.0], [29.0, 5.0]]),
             np.array([[41.0, 2.0], [44.0, 2.0]])]
    a, b = block(1, 9, 5), block(21, 29, 5)          # nothing of either in the third island: b is nearer
    got = share_paths([block_extrusion(a), block_extrusion(b)], region, paths)
    assert [len(g) for g in got] == [1, 2]
    assert got[0][0] is paths[0] and got[1][0] is paths[1] and got[1][1] is paths[2]
    assert share_paths([block_extrusion(a)], region, paths) == [paths]


def test_streamed_layer_by_layer(sliced, tmp_path, monkeypatch):
    """The edit holds about one layer: lines read minus lines written stays under the longest
    layer; a file read as head and tail (big files) gives the same output."""
    from slicer import postprocess as pp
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
    rep = pp.postprocess_stream(lambda: (read.__setitem__(0, 0), source())[1], foam, cfg, PRUSA, emit)
    rep.time_after, after = timeline(out)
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
