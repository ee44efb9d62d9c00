"""Output files written atomically: a temporary file next to the target, renamed on success.

DESIGN.md, "Errors": no partial output file is ever left.
"""

from __future__ import annotations

import contextlib
import os
import tempfile

from .errors import UserError


def open_input(path: str | os.PathLike, mode: str = "r", **kw):
    """Open a G-code (or other input) file, a missing or unreadable one being a one-line UserError."""
    try:
        return open(path, mode, **kw)
    except FileNotFoundError:
        raise UserError(f"G-code file not found: {path}; check the path") from None
    except IsADirectoryError:
        raise UserError(f"{path} is a directory, not a G-code file; name the .gcode file") from None
    except PermissionError:
        raise UserError(f"cannot read {path}: permission denied; check its permissions") from None


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, mode: str = "w", **kw):
    """Open a temporary sibling of ``path`` for writing; rename over ``path`` only if the block succeeds."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise UserError(f"{path}: folder {folder} does not exist (create it or choose another output path)")
    fd, tmp = tempfile.mkstemp(prefix=".foamslicer-", suffix=".part", dir=folder)
    try:
        with os.fdopen(fd, mode, **kw) as fh:
            yield fh
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
