"""The OpenCL runtime: kernels' scalar argument types, programs kept as the device's binaries."""

import os
import subprocess
import sys

import numpy as np
import pyopencl.cltypes as ct

from slicer import runtime

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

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
    """The build in a fresh process whose user cache folder is ``cache_home`` (PoCL's own cache of
    compiled sources stays where it was: no compile from scratch)."""
    pocl = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "pocl")
    env = {**os.environ, "XDG_CACHE_HOME": str(cache_home), "POCL_CACHE_DIR": os.environ.get("POCL_CACHE_DIR", pocl),
           "PYTHONPATH": ROOT}
    return subprocess.run([sys.executable, "-c", _BUILD_AND_RUN], env=env, capture_output=True, text=True,
                          timeout=300)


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
