"""The OpenCL runtime: one device per process, each program built once.

The device is PoCL's CPU device by default (from the pocl-binary-distribution
wheel, so no system OpenCL is needed).  ``FOAMSLICER_DEVICE`` or the CLI's
``--device`` pick another: ``cpu``, ``gpu``, an index ``P:D`` into
platforms and their devices, or a substring of the device's name.  Kernel
sources live in the top-level ``kernels`` package and are concatenated with
the helpers they ``#include``.
"""

from __future__ import annotations

import os
import re
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from . import cache
from .errors import EnvironmentFailed, UserError
from .interrupts import ctrl_c_held

_INSTALL_HINT = "install an OpenCL driver: pip install pocl-binary-distribution (CPU) or your GPU vendor's OpenCL ICD"
# Bytes free that the user's cache folder needs for PoCL's compiled kernels to go there
# (:func:`_cache_writable`).  A slice writes a few MiB there (about 0.4 MiB a program, with LLVM's
# temporary files as it links), and a write that fails in LLVM aborts the process ("LLVM ERROR: IO
# failure on output stream: No space left on device"); 64 MiB leaves room for several commands at
# once and for whatever else fills the disk meanwhile, and a disk with less is full for most uses.
CACHE_ROOM = 64 << 20


@dataclass
class Runtime:
    ctx: object
    queue: object
    device: object
    _programs: dict
    _free: dict = field(default_factory=dict)       # scratch buffers by size class (log2 of bytes)
    _taken: list | None = None                      # those handed out in the open scratch scope

    @property
    def name(self) -> str:
        return f"{self.device.platform.name.strip()} / {self.device.name.strip()}"

    def program(self, source: str, defines: dict | None = None):
        """The built program of kernels/<source>.cl with -D defines, cached for the process and, as the
        device's binary, on disk (:meth:`_build`)."""
        import pyopencl as cl

        defs = tuple(sorted((defines or {}).items()))
        key = (source, defs)
        prg = self._programs.get(key)
        if prg is None:
            text = load_source(source)
            opts = " ".join([f"-D{k}={v}" for k, v in defs] + ["-cl-kernel-arg-info"])
            try:
                with ctrl_c_held():             # a binary file written whole or not at all
                    prg = self._build(text, opts)
            except cl.RuntimeError as exc:      # a build failure is a bug, not a user error
                raise RuntimeError(f"OpenCL build of {source}.cl failed on {self.name}: {exc}") from exc
            self._programs[key] = prg
        return prg

    def _build(self, text: str, opts: str):
        """The program of source ``text`` built with ``opts``: from the device's binary of it in the user's
        cache (``slicer.cache``, kind ``kernels``; keyed by the source, the options, the device, its
        target and its driver), else from the source, its binary then kept there.  A PoCL build from
        source costs 35-50 ms a program even when PoCL finds it compiled in its own cache, loading the
        binary 5-15 ms; each of a slice's workers builds two (its own process too, where it measures
        a foam's density).  A binary that cannot be read or loaded, or that is not whole (``cache.load``
        checks its length and digest: PoCL's loader crashed the process on one cut short), or a cache
        that cannot be written, is no error: the program is then built from source."""
        import hashlib

        import pyopencl as cl

        d = self.device
        key = hashlib.sha256("\0".join([text, opts, d.platform.name, d.platform.version, d.name, d.version,
                                        d.driver_version]).encode()).hexdigest()[:40]
        binary = cache.load("kernels", f"{key}.bin")
        if binary is not None:
            try:
                return cl.Program(self.ctx, [d], [binary]).build(options=opts)
            except cl.Error:
                pass
        prg = cl.Program(self.ctx, text).build(options=opts)
        cache.store("kernels", f"{key}.bin", prg.get_info(cl.program_info.BINARIES)[0])
        return prg

    def kernel(self, source: str, name: str, defines: dict | None = None):
        """A kernel object of kernels/<source>.cl, retrieved once per process and build options, its
        scalar arguments' types set from the kernel's signature (:func:`_scalar_dtypes`)."""
        import pyopencl as cl

        key = (source, tuple(sorted((defines or {}).items())), name)
        k = self._programs.get(key)
        if k is None:
            k = cl.Kernel(self.program(source, defines), name)
            try:
                k.set_scalar_arg_dtypes(_scalar_dtypes(k))
            except cl.Error:                    # a driver that keeps no argument info: pyopencl then
                pass                            # reads each call's numpy scalars itself
            self._programs[key] = k
        return k

    def buffer(self, array: np.ndarray, write: bool = False):
        import pyopencl as cl

        mf = cl.mem_flags
        flags = (mf.READ_WRITE if write else mf.READ_ONLY) | mf.COPY_HOST_PTR
        arr = np.ascontiguousarray(array)
        if arr.nbytes == 0:
            arr = np.zeros(1, dtype=arr.dtype)
        return cl.Buffer(self.ctx, flags, hostbuf=arr)

    def empty(self, nbytes: int):
        """A device buffer of at least ``nbytes`` (contents undefined): inside :meth:`scratch`, one
        of the scratch pool's."""
        import pyopencl as cl

        n = max(int(nbytes), 4)
        if self._taken is None:
            return cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, size=n)
        size_class = max(12, (n - 1).bit_length())
        free = self._free.get(size_class)
        buf = free.pop() if free else cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, size=1 << size_class)
        self._taken.append((size_class, buf))
        return buf

    @contextmanager
    def scratch(self):
        """A scope whose :meth:`empty` buffers come from a pool and go back to it at its end, for the
        next scope (a layer's work): a fresh buffer costs PoCL's CPU device its pages' first touch
        when a kernel writes it (0.2-0.3 ms for a layer's label grid), a reused one does not.  The
        buffers are powers of two of at least 4 KiB, and the pool holds of each size as many as one
        scope has taken at once: its memory is that of a layer's work, not of the part.  Reuse is
        safe on the runtime's in-order queue: a later scope's commands run after the earlier ones.
        Nothing taken in a scope may be used after it; a scope inside another is the outer one's."""
        if self._taken is not None:
            yield
            return
        self._taken = []
        try:
            yield
        finally:
            for size_class, buf in self._taken:
                self._free.setdefault(size_class, []).append(buf)
            self._taken = None


def _scalar_dtypes(kernel) -> list:
    """The numpy dtype of each scalar argument of ``kernel`` (None for buffers), from its signature.

    Given them, pyopencl packs a call's scalars itself: a numpy scalar passed without them costs
    about 9 us an argument (a dozen a kernel here), a buffer 0.1 us."""
    import pyopencl as cl
    import pyopencl.cltypes as ct

    info = cl.kernel_arg_info
    out = []
    for i in range(kernel.num_args):
        if kernel.get_arg_info(i, info.ADDRESS_QUALIFIER) != cl.kernel_arg_address_qualifier.PRIVATE:
            out.append(None)
            continue
        name = kernel.get_arg_info(i, info.TYPE_NAME).strip()
        dtype = getattr(ct, name, None)
        if name.endswith("*") or dtype is None:
            raise RuntimeError(f"kernel {kernel.function_name}: argument {i} of type {name!r} has no dtype")
        out.append(dtype)
    return out


def load_source(name: str) -> str:
    """kernels/<name>.cl with its local #include "x.cl" lines inlined (each once)."""
    seen: set[str] = set()

    def read(n):
        if n in seen:
            return ""
        seen.add(n)
        text = resources.files("kernels").joinpath(n).read_text()
        return re.sub(r'^#include "([\w.]+)"\s*$', lambda m: read(m.group(1)), text, flags=re.M)

    return read(f"{name}.cl")


_RUNTIME: Runtime | None = None
_REQUESTED: str | None = None
# Set once this process has asked the ICD loader for its platforms (the loader, and the drivers it
# loads then, hold state that a fork does not carry: slicer.layerpool forks workers only before).
platforms_queried = False
# Set when the OpenCL ICD loader found no platform.  The loader can then crash the interpreter at exit
# (SIGSEGV in about half the runs seen here), so the CLI leaves with os._exit after its one-line error.
platform_missing = False


def select_device(spec: str | None) -> None:
    """Choose the device for this process (before the first kernel runs)."""
    global _REQUESTED, _RUNTIME
    if spec != _REQUESTED:
        _REQUESTED = spec
        _RUNTIME = None


def requested_device() -> str | None:
    """The device chosen with select_device (None: FOAMSLICER_DEVICE or the CPU), for worker processes."""
    return _REQUESTED


def _pick(spec: str):
    import pyopencl as cl

    named = f"--device {spec}" if _REQUESTED is not None else f"FOAMSLICER_DEVICE={spec}"   # what the user gave

    global platforms_queried
    platforms_queried = True
    try:
        platforms = cl.get_platforms()
    except (cl.LogicError, cl.RuntimeError):
        platforms = []
    try:
        pairs = [(p, d) for p in platforms for d in p.get_devices()]
    except cl.Error as exc:             # (DEVICE_NOT_AVAILABLE, seen under a small ulimit -v)
        raise EnvironmentFailed(f"the OpenCL driver failed to list its devices: {exc}{address_space_hint()}") from None
    if not pairs:
        global platform_missing
        platform_missing = True
        limit = address_space_hint()
        raise UserError(f"no OpenCL platform found{limit}; else {_INSTALL_HINT}" if limit else
                        f"no OpenCL platform found: {_INSTALL_HINT}")
    spec_l = spec.lower()
    if spec_l in ("", "cpu", "gpu", "default"):
        want = cl.device_type.GPU if spec_l == "gpu" else cl.device_type.CPU
        for p, d in pairs:
            if d.type & want and (spec_l == "gpu" or "portable" in p.name.lower()):
                return d
        for _, d in pairs:
            if d.type & want:
                return d
        if spec_l in ("", "default"):
            return pairs[0][1]
        raise UserError(f"{named}: no OpenCL {spec_l.upper()} device (have: "
                        f"{', '.join(d.name.strip() for _, d in pairs)}); "
                        f"use {named.split('=')[0].split()[0]} with one of those")
    m = re.fullmatch(r"(\d+):(\d+)", spec)
    if m:
        pi, di = int(m.group(1)), int(m.group(2))
        if pi < len(platforms) and di < len(platforms[pi].get_devices()):
            return platforms[pi].get_devices()[di]
        raise UserError(f"{named}: no such platform:device (run 'foamslicer devices' to list them)")
    for _, d in pairs:
        if spec_l in d.name.lower():
            return d
    raise UserError(f"{named}: no OpenCL device matches (run 'foamslicer devices' to list them)")


def address_space_hint() -> str:
    """``": the address-space limit (ulimit -v N) may be too small for the OpenCL driver: raise it"``
    where this process has one (``RLIMIT_AS``), else ``""``: under a small one the driver lists no
    platform or fails as it starts (PoCL's threads, LLVM), which would read as a driver not
    installed, or as a bug."""
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    except (ImportError, OSError, ValueError):
        return ""
    if soft == resource.RLIM_INFINITY:
        return ""
    return f": the address-space limit (ulimit -v {soft // 1024}) may be too small for the OpenCL driver: raise it"


def get() -> Runtime:
    """The process's runtime, created on first use."""
    global _RUNTIME
    if _RUNTIME is None:
        spec = _REQUESTED if _REQUESTED is not None else os.environ.get("FOAMSLICER_DEVICE", "cpu")
        # Under the hold (interrupts.ctrl_c_held), a Ctrl-C waits until:
        # - pyopencl is imported, its classes whole;
        # - the driver's threads have started, with SIGINT blocked for good;
        # - the SIGINT handler that PoCL's LLVM puts in Python's place with the context is Python's
        #   again (LLVM's deletes LLVM's temporary files, a compile's source among them: "1 error
        #   generated.", and resets SIGINT to the default, which can kill the process);
        # - pyopencl's kernel-invoker cache, made on the first kernel call otherwise, is made.
        with ctrl_c_held():
            cl = import_pyopencl()
            dev = _pick(spec)
            ctx = cl.Context([dev])
            _RUNTIME = Runtime(ctx=ctx, queue=cl.CommandQueue(ctx), device=dev, _programs={})
    return _RUNTIME


def import_pyopencl():
    """pyopencl, imported whole under the Ctrl-C hold with the modules its program builds and kernel
    calls load on first use (pyopencl's characterization and invoker); opens nothing (no platform,
    no driver). Missing, it is the user's error, in one line. Where the user's cache folder cannot
    be written (``$XDG_CACHE_HOME`` read-only, a file, or on a disk with less than ``CACHE_ROOM``
    free: :func:`_cache_writable`): pyopencl's caches are left off
    (``PYOPENCL_NO_CACHE``; its kernel-invoker cache made its folder as it was imported, and failed
    there with a traceback), and PoCL's compiled kernels go to a temporary folder of this command's
    (``POCL_CACHE_DIR``; PoCL listed no platform without one), compiled again each run."""
    if "pyopencl" not in sys.modules and not _cache_writable("pytools"):
        os.environ.setdefault("PYOPENCL_NO_CACHE", "1")
    if "POCL_CACHE_DIR" not in os.environ and not _cache_writable("pocl"):
        _pocl_cache_apart()
    with ctrl_c_held():
        try:
            import pyopencl as cl
            import pyopencl.characterize  # noqa: F401
            import pyopencl.invoker  # noqa: F401
        except ImportError as exc:
            if exc.name in ("pyopencl", "pyopencl.characterize", "pyopencl.invoker"):
                raise UserError(f"pyopencl is not installed ({exc}): pip install pyopencl") from exc
            # Installed, but it does not load (pyopencl before 2024.3 under numpy 2: its extension
            # module was built against numpy 1).
            raise UserError(f"pyopencl is installed but does not load: {exc}; reinstall a pyopencl built for this "
                            "numpy (pip install --upgrade pyopencl)") from exc
    return cl


def _cache_writable(name: str) -> bool:
    """Whether the user's cache folder for ``name`` (``$XDG_CACHE_HOME/name``, ``~/.cache/name``)
    is, or can be made, a folder this process can write in, with ``CACHE_ROOM`` bytes free: PoCL
    aborted the process on a full disk (LLVM's error), where a folder apart lets the slice go on."""
    folder = os.path.join(cache.base(), name)
    try:
        os.makedirs(folder, exist_ok=True)
        room = os.statvfs(folder) if hasattr(os, "statvfs") else None
    except OSError:
        return False
    return os.access(folder, os.W_OK | os.X_OK) and (room is None or room.f_bavail * room.f_frsize >= CACHE_ROOM)


def _pocl_cache_apart() -> None:
    """``POCL_CACHE_DIR`` a temporary folder, for this process and the workers it starts, removed
    when it exits.  Without one (no temporary folder can be written either) it is the machine's
    failure, in one line: PoCL lists no device without a cache folder it can write, even with its
    kernel cache off (``POCL_KERNEL_CACHE=0``: its compiles' files go there too)."""
    import atexit
    import shutil
    import tempfile

    try:
        folder = tempfile.mkdtemp(prefix="foamslicer-pocl-")
    except OSError:
        raise EnvironmentFailed(f"no folder for the OpenCL driver's compiled kernels: the user's cache "
                                f"({os.path.join(cache.base(), 'pocl')}) cannot be written or has under "
                                f"{CACHE_ROOM >> 20} MiB free, and no temporary folder can be written; set TMPDIR "
                                "or XDG_CACHE_HOME to a writable folder") from None
    os.environ["POCL_CACHE_DIR"] = folder
    owner = os.getpid()
    atexit.register(lambda: os.getpid() == owner and shutil.rmtree(folder, ignore_errors=True))


def list_devices() -> list[str]:
    cl = import_pyopencl()

    global platforms_queried
    platforms_queried = True
    try:
        platforms = cl.get_platforms()
    except (cl.LogicError, cl.RuntimeError):
        return []
    return [f"{pi}:{di}  {p.name.strip()} / {d.name.strip()} ({cl.device_type.to_string(d.type)}, "
            f"{d.max_compute_units} units)" for pi, p in enumerate(platforms) for di, d in enumerate(p.get_devices())]
