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
