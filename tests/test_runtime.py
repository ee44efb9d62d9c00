"""The OpenCL runtime: kernels' scalar argument types, programs kept as the device's binaries."""

import os
import shlex
import subprocess
import sys

import numpy as np
import pyopencl.cltypes as ct
import pytest
from cache_env import cache_env

from slicer import runtime
from slicer.mesh import box_mesh, write_stl

# Builds kernels/chains.cl in a fresh process and counts a small grid's boundary edges with it.
_BUILD_AND_RUN = """
import numpy as np, pyopencl as cl
from slicer import runtime
rt = runtime.get()
lab = np.array([[0, 0, 1], [0, 2, 1]], dtype=np.int32)
counts = np.empty(4, dtype=np.int32)
out = rt.empty(counts.nbytes)
rt.kernel("chains", "boundary_count")(rt.queue, (64,), (64,), rt.buffer(lab), np.int32(2), np.int32(3), out)
cl.enqueue_copy(rt.queue, counts, out)
print(" ".join(map(str, counts)))
"""


def _run_fresh(cache_home):
    """The build in a fresh process whose user cache folder is ``cache_home``."""
    return subprocess.run([sys.executable, "-c", _BUILD_AND_RUN], env=cache_env(cache_home), capture_output=True,
                          text=True, timeout=300)


def test_scalar_arguments_get_the_dtypes_of_the_kernels_signature():
    rt = runtime.get()
    count = rt.kernel("chains", "boundary_count")
    assert runtime._scalar_dtypes(count) == [None, np.int32, np.int32, None]
    from slicer.conefoam import ConeFoam, ConeSettings

    dtypes = runtime._scalar_dtypes(rt.kernel("cone", "cone_super", ConeFoam(ConeSettings())._defines()))
    assert ct.int4 in dtypes and np.float32 in dtypes       # CELL_ARGS: the table's lower corner, the cell
    assert dtypes[:4] == [np.int32] * 4 and dtypes.count(None) == 9


def test_programs_come_back_from_their_binaries_and_run_the_same(tmp_path):
    first = _run_fresh(tmp_path)
    assert first.returncode == 0, first.stderr
    kept = sorted((tmp_path / "foamslicer" / "kernels").iterdir())
    assert [p.suffix for p in kept] == [".bin"], "the chains program's binary, and nothing half-written"
    before = kept[0].stat().st_mtime_ns
    second = _run_fresh(tmp_path)
    assert second.returncode == 0, second.stderr
    assert kept[0].stat().st_mtime_ns == before                  # loaded, not built and written again
    # Per row its vertical edges (0|0|1: one, 0|2|1: two), then the horizontal ones below it (between the
    # rows: one, 0 over 2; below the last row: none).
    assert first.stdout.split() == second.stdout.split() == ["1", "2", "1", "0"]


def test_a_damaged_binary_is_built_again_from_source(tmp_path):
    assert _run_fresh(tmp_path).returncode == 0
    (kept,) = (tmp_path / "foamslicer" / "kernels").iterdir()
    kept.write_bytes(b"not a program binary")
    run = _run_fresh(tmp_path)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["1", "2", "1", "0"]
    assert kept.read_bytes() != b"not a program binary"             # replaced by the new build's


def test_a_cache_that_cannot_be_written_is_no_error(tmp_path):
    (tmp_path / "foamslicer").write_text("a file where the cache folder would go")
    run = _run_fresh(tmp_path)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["1", "2", "1", "0"]
    assert "Traceback" not in run.stderr and "arning" not in run.stderr


def test_scratch_buffers_go_back_to_the_pool_and_come_out_again():
    rt = runtime.get()
    rt._free.clear()
    assert rt.empty(1000) is not rt.empty(1000)                  # outside a scope: fresh buffers
    with rt.scratch():
        a, b = rt.empty(5000), rt.empty(1 << 20)
        with rt.scratch():                                      # inside another: the outer one's
            c = rt.empty(5000)
        d = rt.empty(5000)
        assert d is not a and d is not c                        # c is still the outer scope's
    assert min(x.size for x in (a, c, d)) >= 5000 and b.size >= 1 << 20
    with rt.scratch():
        again = [rt.empty(5000), rt.empty(5000), rt.empty(1 << 20)]
    assert len({id(x) for x in again}) == 3
    assert {id(x) for x in again} <= {id(a), id(b), id(c), id(d)}
    sizes = {k: len(v) for k, v in rt._free.items()}
    for _ in range(5):                                          # the same work: the pool does not grow
        with rt.scratch():
            rt.empty(5000), rt.empty(5000), rt.empty(1 << 20)
    assert {k: len(v) for k, v in rt._free.items()} == sizes


def test_every_size_gets_a_buffer_at_least_that_large():
    rt = runtime.get()
    for n in (0, 1, 4, 4095, 4096, 4097, 65536, 65537, 3 << 20):
        with rt.scratch():
            assert rt.empty(n).size >= max(n, 4)


def test_a_layer_is_the_same_after_other_layers_left_their_data_in_the_pool():
    """The cone foam's labels, boundaries and pieces take their device buffers from the pool: stale
    contents from other layers and other boxes change nothing."""
    from slicer.conefoam import ConeFoam, ConeSettings

    rt = runtime.get()
    foam = ConeFoam(ConeSettings(label=0.1, cell=5.0))
    box = (1.0, 1.0, 30.0, 30.0)
    rt._free.clear()
    fresh = foam.slice_paths(7.3, box, keys=False)[:2]
    for z, other in ((3.1, box), (11.7, (0.0, 0.0, 41.0, 23.0)), (5.5, (10.0, 10.0, 14.0, 14.0))):
        foam.slice_paths(z, other, keys=False)
        again = foam.slice_paths(7.3, box, keys=False)[:2]
        for x, y in zip(fresh, again):
            assert np.array_equal(x, y)


def test_a_pyopencl_that_does_not_load_is_not_called_missing(tmp_path):
    """A pyopencl that is installed but fails to import (2024.1-2024.2.1 under numpy 2: built for
    numpy 1) was reported as "pyopencl is not installed ... pip install pyopencl"; it is now said
    not to load, with the reason, in one line and exit code 2."""
    fake = tmp_path / "pyopencl"
    fake.mkdir()
    (fake / "__init__.py").write_text('raise ImportError("numpy.core.multiarray failed to import")\n')
    env = cache_env(tmp_path)
    env["PYTHONPATH"] = f"{tmp_path}{os.pathsep}{env['PYTHONPATH']}"
    run = subprocess.run([sys.executable, "-m", "slicer.cli", "foam", "paths", "-q", "--z", "1", "--box", "0,0,5,5",
                          "--out", str(tmp_path / "walls.geojson")], capture_output=True, text=True, env=env,
                         cwd=tmp_path, check=False)
    assert run.returncode == 2
    assert run.stderr.splitlines() == ["foamslicer: error: pyopencl is installed but does not load: numpy.core."
                                       "multiarray failed to import; reinstall a pyopencl built for this numpy "
                                       "(pip install --upgrade pyopencl)"]
    assert not (tmp_path / "walls.geojson").exists()


def test_a_binary_cut_short_is_built_again_from_source(tmp_path):
    """A kernel binary cut to half its size (a crash before it reached the disk): PoCL's loader
    crashed every later process on it (SIGSEGV); the cache's length and digest find it, and the
    program is built from source and kept again."""
    assert _run_fresh(tmp_path).returncode == 0
    (kept,) = (tmp_path / "foamslicer" / "kernels").iterdir()
    whole = kept.read_bytes()
    kept.write_bytes(whole[:len(whole) // 2])
    run = _run_fresh(tmp_path)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["1", "2", "1", "0"]
    assert kept.read_bytes() == whole                               # kept again, whole


def _slice_argv(tmp_path):
    stl = tmp_path / "cube.stl"
    write_stl(str(stl), box_mesh((6.0, 6.0, 1.0)))
    return [sys.executable, "-m", "slicer.cli", "slice", str(stl), "--threads", "1", "-q",
            "-o", str(tmp_path / "x.gcode")]


def test_a_slice_runs_where_the_users_cache_is_on_a_full_disk(tmp_path):
    """$XDG_CACHE_HOME on a file system with no room (an empty 200 KiB tmpfs, mounted in a mount
    namespace of the test's own): PoCL's compiled kernels went there and LLVM aborted the process
    ("IO failure on output stream: No space left on device"); with under ``CACHE_ROOM`` free they go
    to a temporary folder, and the slicer's own cache writes that fail are no error."""
    import shutil

    if shutil.which("unshare") is None or subprocess.run(["unshare", "-rm", "true"]).returncode != 0:
        pytest.skip("no mount namespace to mount a small tmpfs in")
    full, tmp = tmp_path / "full", tmp_path / "tmp"
    full.mkdir()
    tmp.mkdir()
    env = {**cache_env(full), "TMPDIR": str(tmp)}
    env.pop("POCL_CACHE_DIR")
    argv = " ".join(shlex.quote(a) for a in _slice_argv(tmp_path))
    run = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=200k tmpfs {full} && {argv}"],
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0 and run.stderr == "", run.stderr
    assert (tmp_path / "x.gcode").stat().st_size > 0
    assert list(tmp.iterdir()) == []


def test_no_writable_cache_nor_temporary_folder_is_one_line(tmp_path):
    """$XDG_CACHE_HOME a file and no temporary folder that can be written (a read-only container):
    a traceback from tempfile.mkdtemp; now one line that says what to set, exit code 1, no file
    (PoCL lists no device without a folder to write in, whatever POCL_KERNEL_CACHE says)."""
    (tmp_path / "home").write_text("a file where the cache folder would go")
    env = cache_env(tmp_path / "home")
    env.pop("POCL_CACHE_DIR")
    argv = _slice_argv(tmp_path)
    run = subprocess.run([sys.executable, "-c", "import sys, tempfile; tempfile.tempdir = sys.argv.pop(1); "
                          "sys.argv[0] = 'foamslicer'; from slicer.cli import main; sys.exit(main())",
                          str(tmp_path / "no such folder"), *argv[3:]], env=env, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 1
    assert run.stderr.splitlines() == [
        f"foamslicer: error: no folder for the OpenCL driver's compiled kernels: the user's cache "
        f"({tmp_path / 'home' / 'pocl'}) cannot be written or has under 64 MiB free, and no temporary folder "
        "can be written; set TMPDIR or XDG_CACHE_HOME to a writable folder"]
    assert not (tmp_path / "x.gcode").exists()


def test_no_platform_under_an_address_space_limit_names_the_limit(tmp_path):
    """Under ``ulimit -v`` (150000 KiB: PoCL lists no platform), "no OpenCL platform found: install
    an OpenCL driver" was all it said, the driver installed; where a limit is set, it is named first."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (1 << 42, resource.getrlimit(resource.RLIMIT_AS)[1]))

    run = subprocess.run([sys.executable, "-m", "slicer.cli", "foam", "paths", "-q", "--z", "1", "--box", "0,0,5,5",
                          "--out", str(tmp_path / "o.geojson")], capture_output=True, text=True, timeout=300,
                         env={**cache_env(tmp_path), "OCL_ICD_VENDORS": str(tmp_path / "none")}, preexec_fn=limit)
    assert run.returncode == 2
    assert run.stderr.splitlines() == [
        f"foamslicer: error: no OpenCL platform found: the address-space limit (ulimit -v {1 << 32}) may be too "
        f"small for the OpenCL driver: raise it; else {runtime._INSTALL_HINT}"]
    assert not (tmp_path / "o.geojson").exists()
