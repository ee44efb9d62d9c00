"""The user's cache: what is worked out once and kept between runs.

``$XDG_CACHE_HOME/foamslicer/<kind>/`` (``~/.cache`` without it) holds the
OpenCL programs as the device's binaries (``kernels``: ``runtime.Runtime``)
and the foams' measured densities (``density``: ``foam.make_foam``).  A
file is written to a temporary one, synced and renamed, so that processes
writing at once each write the same file whole and none waits on a lock that
a killed one could leave behind.  Each file starts with a line that gives its
payload's length and SHA-256 digest (:func:`store`): a file cut short (a crash
before its data reached the disk, a full disk) or otherwise damaged is found
as it is read (:func:`load`), where a short kernel binary crashed PoCL's
loader and a cut density (``0.5811`` read as ``0.5``) chose another cell.  A
file that cannot be read, or does not check, or a folder that cannot be
written (a full disk included), is no error: the caller works the value out
again, and the file is written anew.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from functools import lru_cache


def base() -> str:
    """The user's cache folder, which other programs' caches share (``runtime`` looks at PoCL's and
    pyopencl's there)."""
    return os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")


def folder(kind: str) -> str:
    return os.path.join(base(), "foamslicer", kind)


_MAGIC = b"foamslicer-cache"


def _header(data: bytes) -> bytes:
    """The first line of a kept file: what its payload must be for :func:`load` to give it."""
    return b"%s %d %s\n" % (_MAGIC, len(data), hashlib.sha256(data).hexdigest().encode())


def load(kind: str, name: str) -> bytes | None:
    """The payload of the cached file ``name`` of ``kind``, or None: missing, unreadable, or not what
    :func:`store` wrote (its length or digest differs: cut short or damaged; or no header, an older
    slicer's)."""
    try:
        with open(os.path.join(folder(kind), name), "rb") as fh:
            kept = fh.read()
    except OSError:
        return None
    head, _, data = kept.partition(b"\n")
    return data if head + b"\n" == _header(data) else None


def store(kind: str, name: str, data: bytes) -> None:
    """Keep ``data`` as the file ``name`` of ``kind``, after the line that lets :func:`load` check it,
    whole or not at all: written to a temporary file, synced (else a crash could leave the renamed
    file short), and renamed over the old one."""
    where = folder(kind)
    try:
        os.makedirs(where, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=where, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(_header(data) + data)
                fh.flush()
                os.fsync(fh.fileno())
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
