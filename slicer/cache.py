"""The user's cache: what is worked out once and kept between runs.

``$XDG_CACHE_HOME/foamslicer/<kind>/`` (``~/.cache`` without it) holds the
OpenCL programs as the device's binaries (``kernels``: ``runtime.Runtime``)
and the foams' measured densities (``density``: ``foam.make_foam``).  A
file is written to a temporary one and renamed, so that processes writing
at once each write the same file whole and none waits on a lock that a
killed one could leave behind.  A file that cannot be read, or a folder that
cannot be written, is no error: the caller works the value out again.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from functools import lru_cache


def folder(kind: str) -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "foamslicer", kind)


def load(kind: str, name: str) -> bytes | None:
    """The cached file ``name`` of ``kind``, or None."""
    try:
        with open(os.path.join(folder(kind), name), "rb") as fh:
            return fh.read()
    except OSError:
        return None


def store(kind: str, name: str, data: bytes) -> None:
    """Keep ``data`` as the file ``name`` of ``kind`` (whole or not at all)."""
    where = folder(kind)
    try:
        os.makedirs(where, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=where, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.replace(tmp, os.path.join(where, name))
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError:
        pass


@lru_cache(maxsize=1)
def source_digest() -> str:
    """A digest of the slicer's modules and kernels as they are on disk: a cached result that they
    work out is kept under a key with it, so a changed program never reads an old one's."""
    from importlib import resources

    h = hashlib.sha256()
    for pkg in ("slicer", "kernels"):
        for entry in sorted(resources.files(pkg).iterdir(), key=lambda e: e.name):
            if entry.name.endswith((".py", ".cl")):
                h.update(entry.name.encode() + b"\0" + entry.read_bytes() + b"\0")
    return h.hexdigest()


def key(*parts: str) -> str:
    """A file name from ``parts`` and the source digest."""
    return hashlib.sha256("\0".join((source_digest(), *parts)).encode()).hexdigest()[:40]
