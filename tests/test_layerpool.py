"""slicer.layerpool: layers worked out by worker processes, and the pool always let go."""

import os
import signal
import subprocess
import sys

import pytest

# Workers that spend their time writing large results into the pool's result pipe: work abandoned
# after the first layer kills them, most likely in the middle of writing one.
_ABANDON = '''
import sys
from slicer import layerpool


class Big:
    def layer(self, i):
        return str(i) * (16 << 20)


if __name__ == "__main__":
    it = layerpool.map_layers(Big(), ((i,) for i in range(6, 60)), 2)
    assert next(it)[:1] == "6"
    it.close()                      # abandoned: the workers are killed
    print("stopped", flush=True)
'''


def test_abandoned_work_lets_the_process_exit(tmp_path):
    """A worker killed while it writes a result must not leave the interpreter waiting at exit for
    the pool's manager thread (which would wait for the rest of that result for ever)."""
    script = tmp_path / "abandon.py"
    script.write_text(_ABANDON)
    for _ in range(3):
        run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
        assert run.returncode == 0 and run.stdout.strip() == "stopped", run.stderr


# A worker that dies in the middle of writing a result: it takes the result pipe's lock, writes the
# start of a message of 1 MiB and kills itself.  The pool's manager thread then waits for the rest of
# that message, so the pool itself never notices; the other worker waits for the lock.
_TORN = '''
import gc
import multiprocessing.queues
import os
import signal

from slicer import layerpool
from slicer.errors import WorkerLost


class Torn:
    def layer(self, i):
        if i == 3:
            results = next(o for o in gc.get_objects() if type(o) is multiprocessing.queues.SimpleQueue)
            results._wlock.acquire()
            os.write(results._writer.fileno(), (1 << 20).to_bytes(4, "big") + b"x" * 100)
            os.kill(os.getpid(), signal.SIGKILL)
        return i


if __name__ == "__main__":
    got = []
    try:
        for out in layerpool.map_layers(Torn(), ((i,) for i in range(12)), 2):
            got.append(out)
    except WorkerLost as e:
        print("lost after", got, "|", e, flush=True)
'''


def test_a_worker_dying_as_it_writes_a_result_is_a_lost_worker(tmp_path):
    """The slice stops with WorkerLost (and the process exits) instead of waiting for ever for a
    layer whose worker died half-way through writing it back (seen once in 17 kills mid-slice)."""
    script = tmp_path / "torn.py"
    script.write_text(_TORN)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)         # the script and the worker left waiting for the lock
        proc.communicate()
        pytest.fail("map_layers still waited for the layer 60 s after its worker died")
    assert proc.returncode == 0, err
    assert out.startswith("lost after [0, 1, 2] |") and "--threads 1" in out, out


_MASK = '''
import signal

from slicer import layerpool, runtime


class Mask:
    def layer(self, i):
        runtime.get()                   # the worker's OpenCL context, made under a Ctrl-C hold
        return signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])


if __name__ == "__main__":
    print(sorted(set(layerpool.map_layers(Mask(), ((i,) for i in range(6)), 2))))
'''


def test_workers_keep_ctrl_c_blocked_after_making_their_opencl_context(tmp_path):
    """Ctrl-C is the main process's to handle: a worker that took it would print a KeyboardInterrupt
    traceback under the slice's one line (seen in 4 of 136 Ctrl-Cs at random moments before)."""
    script = tmp_path / "mask.py"
    script.write_text(_MASK)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[True]", run.stdout


# Workers started ahead (layerpool.warm): the ones map_layers then uses, with the modules asked for
# already imported before their first layer; none left once the block ends, used or not.  (Gone
# from /proc, not multiprocessing's own list: the pool's manager thread may reap a worker as this
# thread waits on it, and that worker's Process then never learns its exit status and stays listed,
# so each block counts only the children it added.)
_WARM = '''
import multiprocessing
import os
import sys
import time

from slicer import layerpool


class Who:
    def __init__(self, payload=b""):
        self.payload = payload

    def layer(self, i):
        return os.getpid(), "colorsys" in sys.modules, len(self.payload)


def gone(pids):
    return not any(os.path.exists(f"/proc/{pid}") for pid in pids)


def kids():
    return {p.pid for p in multiprocessing.active_children()}


if __name__ == "__main__":
    before = kids()
    with layerpool.warm(2, "colorsys"):
        started = kids() - before
        got = set(layerpool.map_layers(Who(), ((i,) for i in range(8)), 2))
    print(len(started), {pid for pid, _, _ in got} <= started, all(seen for _, seen, _ in got), gone(started))
    # A work object too large to send with every layer goes to workers of its own as they start.
    before = kids()
    with layerpool.warm(2, "colorsys"):
        warm = kids() - before
        got = set(layerpool.map_layers(Who(b"x" * (layerpool.INLINE_STATE + 1)), ((i,) for i in range(8)), 2))
        used = {pid for pid, _, _ in got}
        print(bool(used), used.isdisjoint(warm), gone(warm), {n for _, _, n in got} == {layerpool.INLINE_STATE + 1})
    print(gone(used))
    t0 = time.monotonic()
    before = kids()
    try:
        with layerpool.warm(2, "colorsys"):
            started = kids() - before
            raise ValueError("the command failed before its layers")
    except ValueError:
        pass
    print(len(started), gone(started), time.monotonic() - t0 < 5)
'''


def test_workers_started_ahead_are_the_ones_used_and_never_left_behind(tmp_path):
    """warm() starts the workers while the command reads its model; map_layers takes them, and a
    command that fails before it gets to its layers stops them at once."""
    script = tmp_path / "warm.py"
    script.write_text(_WARM)
    for _ in range(3):
        run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False)
        assert run.returncode == 0, run.stderr
        assert run.stdout.split("\n")[:4] == ["2 True True True", "True True True True", "True", "2 True True"], \
            run.stdout
