"""``slicer.files``: the file ``atomic_output`` writes over keeps its permissions; no output is named ``-``."""

import os
import stat

import pytest

from slicer import cli
from slicer.errors import UserError
from slicer.files import atomic_output, temporary_beside


def _mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def test_a_file_written_over_keeps_its_permissions(tmp_path):
    for mode in (0o600, 0o755, 0o640):
        target = tmp_path / f"out-{mode:o}.gcode"
        target.write_text("old")
        target.chmod(mode)
        with atomic_output(target) as fh:
            fh.write("new")
        assert target.read_text() == "new" and _mode(target) == mode


def test_a_link_keeps_its_targets_permissions(tmp_path):
    target, link = tmp_path / "real.gcode", tmp_path / "link.gcode"
    target.write_text("old")
    target.chmod(0o600)
    link.symlink_to(target)
    with atomic_output(link) as fh:
        fh.write("new")
    assert link.is_symlink() and target.read_text() == "new" and _mode(target) == 0o600


def test_a_new_file_gets_the_umasks_permissions(tmp_path):
    old = os.umask(0o027)
    try:
        with atomic_output(tmp_path / "new.gcode") as fh:
            fh.write("new")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "new.gcode") == 0o640


def test_a_dash_is_no_output_file(tmp_path, monkeypatch, capsys):
    """``-o -`` means standard output to many tools; written here it was a file named ``-`` in the
    current folder (``slice -o -`` exited 0 and left one): refused by the check every output goes
    through, one line, exit 2, nothing written."""
    monkeypatch.chdir(tmp_path)
    for opener in (atomic_output, temporary_beside):
        with pytest.raises(UserError, match="standard output is not supported"), opener("-") as fh:
            fh.write("never")
    assert cli.main(["slice", "-q", "--threads", "1", "-o", "-"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["foamslicer: error: -o -: standard output is not supported; give a file name"], err
    assert list(tmp_path.iterdir()) == []


def test_dev_stdout_is_written_where_standard_output_is_a_pipe(tmp_path):
    """``-o /dev/stdout | ...``: the link leads through /proc/self/fd/1 to ``pipe:[...]``, no path to
    open, which was refused as a folder that cannot be written in; the pipe gets the bytes, for both
    kinds of output, and no temporary file is left."""
    import subprocess
    import sys

    code = ("from slicer.files import atomic_output, temporary_beside\n"
            "with temporary_beside('/dev/stdout') as body:\n"
            "    body.write('body\\n'); body.seek(0)\n"
            "    with atomic_output('/dev/stdout') as fh:\n"
            "        fh.write('head\\n' + body.read())\n")
    res = subprocess.run([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stdout == "head\nbody\n" and not list(tmp_path.iterdir())


def _feed(path, data: bytes):
    """A thread that writes ``data`` into the named pipe at ``path`` (it waits for a reader to open it)."""
    import threading

    def write():
        with open(path, "wb") as fh:
            fh.write(data)
    t = threading.Thread(target=write, daemon=True)
    t.start()
    return t


def test_a_pipe_input_is_read_once_whole(tmp_path):
    """``estimate <(...)``, ``preview /dev/stdin``, a named pipe: gcode_input opens it once and gives all its
    bytes, as often as they are read (its first 64 KiB were taken by a first open that checked them, and
    a named pipe's second open waited for ever); a file is given as it is, a binary stream refused before
    it is copied (/dev/zero never ends)."""
    from slicer.files import gcode_input

    data = b"".join(b"G1 X%d Y%d E0.1 ; line %d\n" % (i % 200, i % 170, i) for i in range(20000))
    assert len(data) > 4 * 65536
    fifo = tmp_path / "in.gcode"
    os.mkfifo(fifo)
    writer = _feed(fifo, data)
    with gcode_input(fifo) as fh:
        assert fh.read() == data
        fh.seek(0)
        assert fh.read(100) == data[:100]
        assert not stat.S_ISFIFO(os.fstat(fh.fileno()).st_mode)
    writer.join(timeout=10)
    assert not writer.is_alive() and sorted(os.listdir(tmp_path)) == ["in.gcode"]
    r, w = os.pipe()
    with os.fdopen(w, "wb") as fh:
        fh.write(data[:30000])                  # (within the pipe's buffer: nothing waits)
    with gcode_input(f"/dev/fd/{r}") as fh:
        assert fh.read() == data[:30000]
    os.close(r)
    plain = tmp_path / "plain.gcode"
    plain.write_bytes(data)
    with gcode_input(plain) as fh:
        assert os.path.samestat(os.fstat(fh.fileno()), os.stat(plain)) and fh.read() == data
    with pytest.raises(UserError, match="binary data, not G-code text"), gcode_input("/dev/zero"):
        pass


def test_a_name_too_long_is_refused_before_any_work(tmp_path, monkeypatch):
    """A part of an output's name over NAME_MAX (255 bytes) or a path over PATH_MAX: one line that says
    which part and the limit, from every output check (the output's folder, its name's suffix), before
    any file is made; 255 bytes is a name."""
    from slicer.files import name_fits, output_folder, output_named

    monkeypatch.chdir(tmp_path)
    long = "a" * 250 + ".gcode"
    for check in (name_fits, output_folder, lambda p: output_named(p, (".gcode",), "G-code"),
                  lambda p: atomic_output(p).__enter__(), lambda p: temporary_beside(p).__enter__()):
        with pytest.raises(UserError, match=r"^aaaaaaaaaaaaaaaaaaaa\.\.\.aaaaaa\.gcode: a name of 256 bytes, "
                                            r"more than the 255 a file or folder name may have \(NAME_MAX\)"):
            check(long)
        with pytest.raises(UserError, match="a name of 256 bytes"):
            check(str(tmp_path / ("é" * 128) / "part.gcode"))            # a folder's name, in bytes
    deep = "/".join(["b" * 200] * 21) + "/x.gcode"
    with pytest.raises(UserError, match=r"a path of \d+ bytes, more than the 4095 a path may have \(PATH_MAX\)"):
        output_folder(deep)
    assert list(tmp_path.iterdir()) == []
    with atomic_output("a" * 249 + ".gcode") as fh:
        fh.write("fits")
    assert [p.name for p in tmp_path.iterdir()] == ["a" * 249 + ".gcode"]


def test_a_device_or_pipe_output_needs_no_suffix(tmp_path):
    """``preview -o /dev/stdout``, ``foam mesh -o /dev/null``: written as they are, whatever their names
    (docs/slicing.md); a file is still named for what it holds."""
    from slicer.files import output_named

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for path in ("/dev/null", str(fifo)):
        output_named(path, (".png",), "the picture is written as PNG")
    with pytest.raises(UserError, match=r"--out .*x\.jpg: the picture is written as PNG; name it \.png"):
        output_named(str(tmp_path / "x.jpg"), (".png",), "the picture is written as PNG")
