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
from concurrent.futures import process

from slicer import layerpool

_leaving = process._ExecutorManagerThread.join_executor_internals


def _slow_leaving(thread):          # a manager thread that takes its time to leave, as under load
    import time

    time.sleep(0.5)
    _leaving(thread)


process._ExecutorManagerThread.join_executor_internals = _slow_leaving


class Big:
    def layer(self, i):
        return str(i) * (16 << 20)


if __name__ == "__main__":
    it = layerpool.map_layers(Big(), ((i,) for i in range(6, 60)), 2)
    assert next(it)[:1] == "6"
    it.close()                      # abandoned: the workers are killed
    assert list(layerpool.map_layers(Big(), ((i,) for i in range(2)), 2))[1][:1] == "1"    # done
    # Both pools' manager threads are gone, their wake-up pipes closed: the exit handler that wakes
    # them would otherwise race with their closing the pipe (a traceback at exit).
    wakeups = list(process._threads_wakeups.items())
    assert all(not t.is_alive() and w._closed for t, w in wakeups), wakeups
    print("stopped", flush=True)
'''


def test_abandoned_work_lets_the_process_exit(tmp_path):
    """A worker killed while it writes a result must not leave the interpreter waiting at exit for
    the pool's manager thread (which would wait for the rest of that result for ever); and the pool
    is let go of only once that thread has left, abandoned or done."""
    script = tmp_path / "abandon.py"
    script.write_text(_ABANDON)
    for _ in range(3):
        run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
        assert run.returncode == 0 and run.stdout.strip() == "stopped", run.stderr


# Ctrl-C pressed again while abandoned work's pool stops (its first worker's join): workers killed in
# the middle of writing large results, so the pool's manager thread waits for the rest of one until
# this process's end of the result pipe is closed, as the stop does last.
_AGAIN = '''
import multiprocessing
import os
import signal
import threading
from concurrent.futures import process

from slicer import layerpool

_join = multiprocessing.process.BaseProcess.join
pressed = []


def _join_pressed_again(proc, timeout=None):
    if not pressed:
        pressed.append(proc.pid)
        os.kill(os.getpid(), signal.SIGINT)     # Python raises KeyboardInterrupt at its next check
    return _join(proc, timeout)


class Big:
    def layer(self, i):
        return str(i) * (16 << 20)


if __name__ == "__main__":
    it = layerpool.map_layers(Big(), ((i,) for i in range(6, 60)), 2)
    assert next(it)[:1] == "6"
    workers = multiprocessing.active_children()
    multiprocessing.process.BaseProcess.join = _join_pressed_again
    try:
        it.close()                  # abandoned: the workers are killed, and then the Ctrl-C
        print("not raised", end=" ")
    except KeyboardInterrupt:
        print("raised after the stop", end=" ")
    multiprocessing.process.BaseProcess.join = _join
    wakeups = list(process._threads_wakeups.items())
    print(bool(pressed), len(workers), any(p.is_alive() for p in workers),
          all(not t.is_alive() and w._closed for t, w in wakeups), threading.active_count(), flush=True)
'''


def test_ctrl_c_again_while_the_pool_stops_waits_for_the_stop(tmp_path):
    """A second Ctrl-C (or SIGTERM) that came while the pool stopped, in the join of a worker, cut
    the stop before it closed the result pipe: the pool's manager thread then waited for ever for the
    rest of a result a killed worker had half written, and the interpreter for that thread at exit (a
    hang after "interrupted").  Now the stop holds it back and finishes, workers killed and the
    thread gone, and then raises it (here, in a program's own process: in a command's, where one
    signal already ends it, it is ignored)."""
    script = tmp_path / "again.py"
    script.write_text(_AGAIN)
    for _ in range(2):
        proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, start_new_session=True)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate()
            pytest.fail(f"the process still waited at its exit 30 s later: {out!r}")
        assert proc.returncode == 0 and out.strip() == "raised after the stop True 2 False True 1", (out, err)


# A SIGTERM that lands at the start of threading.Condition.__exit__ (Python), as the command waits for a
# layer (the future's condition, after a wait's poll ran out) or submits one (the pool's queue of work
# ids): a profile hook sends it there, once.  The lock stays held, and the pool's manager thread, which
# takes it to hand the future its result, or the next work id, waited for it for ever.
_LEAK = '''
import os
import signal
import sys
import threading
import time

from slicer import layerpool
from slicer.interrupts import end_on_termination

target = sys.argv[1]            # the function whose with-block's __exit__ the signal lands in
fired = []


class Slow:
    def layer(self, i):
        time.sleep(0.8 if i == 30 else 0.01)       # longer than a wait's poll
        return i


def hook(frame, event, arg):
    if event == "call" and not fired and frame.f_code.co_name == "__exit__" and frame.f_back is not None \
            and frame.f_back.f_code.co_name == target \
            and getattr(frame.f_back.f_locals.get("self"), "_state", "PENDING") in ("PENDING", "RUNNING"):
        fired.append(target)
        os.kill(os.getpid(), signal.SIGTERM)


if __name__ == "__main__":
    end_on_termination()                        # as a command's own process
    try:
        for got in layerpool.map_layers(Slow(), ((i,) for i in range(200)), 2):
            if got == 20:
                sys.setprofile(hook)
        print("not interrupted", fired, flush=True)
    except KeyboardInterrupt as exc:
        sys.setprofile(None)
        print(type(exc).__name__, fired, threading.active_count(), flush=True)
'''


@pytest.mark.parametrize("target", ["result", "put"])
def test_a_signal_at_a_locks_exit_leaves_no_lock_held(tmp_path, target):
    """A SIGTERM raised at the start of a ``threading.Condition.__exit__`` left its lock held: a
    pending future's (waiting for a layer) or the pool's queue's (submitting one).  The pool's manager
    thread then waited for that lock for ever, and the interpreter for the thread at exit: a hang after
    "terminated (SIGTERM)", 1 ``timeout -s TERM`` of a slice in 20 to 40.  The pool's waits and
    submits now hold the signals back until they are out of such blocks."""
    script = tmp_path / "leak.py"
    script.write_text(_LEAK)
    proc = subprocess.Popen([sys.executable, str(script), target], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"the process still waited at its exit 30 s later: {out!r}")
    assert proc.returncode == 0 and out.strip() == f"Terminated ['{target}'] 1", (out, err)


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
            gc.unfreeze()               # what the worker started with, its result queue among it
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


_SPAWNED = '''
import multiprocessing
import os

from slicer import layerpool

multiprocessing.get_all_start_methods = lambda: ["spawn"]       # as on Windows: no fork server


class Who:
    def layer(self, i):
        return os.getppid(), i


if __name__ == "__main__":
    layerpool.warm(2, "colorsys")
    got = list(layerpool.map_layers(Who(), ((i,) for i in range(6)), 2))
    print({ppid for ppid, _ in got} == {os.getpid()}, [i for _, i in got] == list(range(6)))
'''


def test_workers_are_spawned_where_there_is_no_fork_server(tmp_path):
    """Without a fork server (Windows), warm() starts nothing and the workers are spawned by this
    process itself; the layers come back the same, in order."""
    script = tmp_path / "spawned.py"
    script.write_text(_SPAWNED)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "True True", run.stdout


_MASK = """
import os
import signal
import sys

from slicer import layerpool, runtime


class Mask:
    def layer(self, i):
        runtime.get()                   # the worker's OpenCL context, made under a Ctrl-C hold
        return signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []), os.getppid()


def blocked(pid):
    \"\"\"Whether process pid has SIGINT blocked (its main thread's mask, from /proc).\"\"\"
    with open(f"/proc/{pid}/status") as fh:
        mask = int(next(line for line in fh if line.startswith("SigBlk:")).split()[1], 16)
    return bool(mask >> (signal.SIGINT - 1) & 1)


if __name__ == "__main__":
    for step in sys.argv[1].split("-"):
        if step == "warm":
            layerpool.warm(2, "colorsys")
        elif step == "opencl":
            runtime.get()               # OpenCL loaded here: workers not forked yet come from the fork server
    got = set(layerpool.map_layers(Mask(), ((i,) for i in range(6)), 2))
    parents = {ppid for _, ppid in got}
    print(sorted({b for b, _ in got}), parents == {os.getpid()}, [blocked(pid) for pid in parents - {os.getpid()}],
          signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))
"""


@pytest.mark.parametrize("start, expect", [
    ("warm", "[True] True [] False"),               # forked from this process: it never loaded OpenCL
    ("opencl", "[True] False [True] False"),        # from the fork server started at the first layer
    ("opencl-warm", "[True] False [True] False"),   # from the fork server that warm() started
    ("warm-opencl", "[True] True [] False"),        # forked by warm(), before this process loaded OpenCL
])
def test_workers_and_their_server_keep_ctrl_c_blocked(tmp_path, start, expect):
    """Ctrl-C is the main process's to handle: a worker that took it would print a KeyboardInterrupt
    traceback under the slice's one line (seen in 4 of 136 Ctrl-Cs at random moments before), and
    so would the fork server the workers come from while it imports their modules (seen in about 1
    of 8 slices interrupted in their first second, before warm() started multiprocessing's resource
    tracker first: starting it unblocks SIGINT).  The workers, forked from this process or from the
    server, keep it blocked after making their OpenCL context, the server keeps it blocked, and
    this process has it back."""
    script = tmp_path / "mask.py"
    script.write_text(_MASK)
    run = subprocess.run([sys.executable, str(script), start], capture_output=True, text=True, timeout=120,
                         check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == expect, run.stdout


# Where the layer workers come from (layerpool.warm, map_layers): a process that has not loaded OpenCL
# forks them itself, warm() forks them at once (its modules imported here first), and its next
# map_layers takes them; a work object too large to send with each layer gets workers of its own. One
# that loaded OpenCL before warm() gets them from a fork server, with warm()'s modules imported (this
# process never imports them). None is left once map_layers is done, nor once a command that failed
# before its layers has released them.
_WARM = """
import os
import sys
import time

from slicer import layerpool, runtime


class Who:
    def __init__(self, payload=b""):
        self.payload = payload

    def layer(self, i):
        return (os.getpid(), os.getppid(), tuple(m for m in ("colorsys", "sched") if m in sys.modules),
                len(self.payload), runtime._RUNTIME is not None)


def children(pid, server=False):
    \"\"\"Child processes of pid (only those that run multiprocessing's fork server, with ``server``:
    it, or workers forked from it; not the resource tracker that multiprocessing starts beside it).\"\"\"
    out = set()
    for name in os.listdir("/proc"):
        try:
            with open(f"/proc/{name}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{name}/cmdline") as fh:
                if ppid == pid and (not server or "multiprocessing.forkserver" in fh.read()):
                    out.add(int(name))
        except (OSError, ValueError, IndexError):
            continue
    return out


def gone(pids):
    deadline = time.monotonic() + 5
    while any(os.path.exists(f"/proc/{pid}") for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.02)
    return not any(os.path.exists(f"/proc/{pid}") for pid in pids)


if __name__ == "__main__":
    me = os.getpid()
    layerpool.warm(2, "colorsys")
    started = children(me)
    got = set(layerpool.map_layers(Who(), ((i,) for i in range(8)), 2))
    used = {pid for pid, _, _, _, _ in got}
    print(len(started) == 2, "colorsys" in sys.modules, used <= started, {ppid for _, ppid, _, _, _ in got} == {me},
          all(ready for *_, ready in got), gone(started))
    # A work object too large to send with every layer: workers forked with it, warm()'s let go.
    layerpool.warm(2, "colorsys")
    early = children(me)
    got = set(layerpool.map_layers(Who(b"x" * (layerpool.INLINE_STATE + 1)), ((i,) for i in range(8)), 2))
    used = {pid for pid, _, _, _, _ in got}
    print({n for _, _, _, n, _ in got} == {layerpool.INLINE_STATE + 1}, not used & early,
          {ppid for _, ppid, _, _, _ in got} == {me}, gone(used | early), children(me) == set())
    # A command that fails before its layers: its workers released, none left.
    layerpool.warm(2, "colorsys")
    early = children(me)
    layerpool.release()
    print(len(early) == 2, gone(early), children(me) == set())
    runtime.get()                       # OpenCL loaded before warm(): the workers come from the fork server
    layerpool.warm(2, "sched")
    got = set(layerpool.map_layers(Who(), ((i,) for i in range(8)), 2))
    used = {pid for pid, _, _, _, _ in got}
    (server,) = children(me, server=True)
    print({ppid for _, ppid, _, _, _ in got} == {server}, all("sched" in seen for _, _, seen, _, _ in got),
          gone(used), "sched" not in sys.modules)
    got = set(layerpool.map_layers(Who(b"x" * (layerpool.INLINE_STATE + 1)), ((i,) for i in range(8)), 2))
    print({n for _, _, _, n, _ in got} == {layerpool.INLINE_STATE + 1}, {ppid for _, ppid, _, _, _ in got} == {server},
          gone({pid for pid, _, _, _, _ in got}))
    try:
        layerpool.warm(2, "sched")
        raise ValueError("the command failed before its layers")
    except ValueError:
        layerpool.release()
    print(children(server) == set(), children(me, server=True) == {server})
"""


def test_workers_are_forked_from_this_process_or_the_server_and_never_left_behind(tmp_path):
    """A process that has not loaded OpenCL forks its workers itself, at warm(), with warm()'s
    modules imported and their OpenCL context made as they start, and its next map_layers call takes
    them; one that has gets them from the fork server, with warm()'s modules imported.  Either way a
    large work object reaches every worker, the workers leave with the call, and a command that fails
    before it gets to its layers leaves none once it has released them."""
    script = tmp_path / "warm.py"
    script.write_text(_WARM)
    for _ in range(3):
        run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False)
        assert run.returncode == 0, run.stderr
        assert run.stdout.split("\n")[:6] == ["True True True True True True", "True True True True True",
                                              "True True True", "True True True True", "True True True",
                                              "True True"], run.stdout


# Work before the layers that loads OpenCL (the foam's density probe) is done in one of the workers
# warm() forked: this process stays free of OpenCL, and workers it forks later still come from it.
_APART = """
import os
import signal
import sys

from slicer import layerpool, runtime
from slicer.errors import UserError, WorkerLost


def opencl_here():
    runtime.get()
    return os.getpid()


def refuse():
    raise UserError("cone foam: the region to fill is empty")


def die():
    os.kill(os.getpid(), signal.SIGKILL)


class Who:
    def layer(self, i):
        return os.getppid()


if __name__ == "__main__":
    me = os.getpid()
    if sys.argv[1:] == ["warm"]:
        layerpool.warm(2, "colorsys")
        there = layerpool.apart(opencl_here)
        try:
            layerpool.apart(refuse)
        except UserError as exc:
            print("refused:", exc)
        try:
            layerpool.apart(die)
        except WorkerLost as exc:
            print("lost:", "--threads 1" in str(exc))
        parents = set(layerpool.map_layers(Who(), ((i,) for i in range(6)), 2))
        print(there != me, runtime.platforms_queried, parents == {me})
    print(layerpool.apart(opencl_here) == me, runtime.platforms_queried)   # no warm(), or after the layers: here
"""


@pytest.mark.parametrize("warm, expect", [
    (True, "refused: cone foam: the region to fill is empty\nlost: True\nTrue False True\nTrue True"),
    (False, "True True"),
])
def test_opencl_work_before_the_layers_is_done_apart_where_the_workers_are_forked(tmp_path, warm, expect):
    """layerpool.apart: where warm() forked the layer workers, a call that loads OpenCL runs in one
    of them (a user's error comes back as such; that worker killed, one line that says what to try),
    this process opens no OpenCL platform (warm() imports pyopencl, which opens none), and the layer
    workers forked after it are forked from it; without warm(), or once the layers are done, the
    call runs here."""
    script = tmp_path / "apart.py"
    script.write_text(_APART)
    run = subprocess.run([sys.executable, str(script)] + (["warm"] if warm else []), capture_output=True, text=True,
                         timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == expect, run.stdout


# Lines this process holds unwritten when it forks its workers (its standard output a pipe, a
# progress bar's line on standard error): a worker that left with a copy of them would write them
# again (multiprocessing flushes both streams before it forks).
_HELD = """
import sys

from slicer import layerpool


class Square:
    def layer(self, i):
        return i * i


if __name__ == "__main__":
    print("before the layers")
    sys.stderr.write("[bar]\\r")
    print(list(layerpool.map_layers(Square(), ((i,) for i in range(6)), 2)))
"""


def test_what_this_process_holds_unwritten_is_written_once(tmp_path):
    script = tmp_path / "held.py"
    script.write_text(_HELD)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, timeout=120, check=False,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"})
    assert run.returncode == 0, run.stderr
    assert (run.stdout, run.stderr) == (b"before the layers\n[0, 1, 4, 9, 16, 25]\n", b"[bar]\r")


# Each worker reports the OpenCL device it ran its layer on and the PoCL drivers it was given.
_DEVICE = '''
import os
import sys

from slicer import layerpool, runtime


class Device:
    def layer(self, i):
        return runtime.get().device.name.split("-")[0], os.environ.get("POCL_DEVICES")


if __name__ == "__main__":
    if len(sys.argv) > 1:
        runtime.select_device(sys.argv[1])
    print(sorted(set(layerpool.map_layers(Device(), ((i,) for i in range(4)), 2))))
'''


@pytest.mark.parametrize("spec, env, driver, devices", [
    (None, {}, "basic", "basic pthread"),           # the default CPU device: kernels in the worker's thread
    ("pthread", {}, "pthread", None),               # a device the user named: PoCL's own list
    (None, {"POCL_DEVICES": "pthread"}, "pthread", "pthread"),   # PoCL's drivers chosen by the user
])
def test_a_worker_runs_its_kernels_in_its_own_thread(tmp_path, spec, env, driver, devices):
    script = tmp_path / "device.py"
    script.write_text(_DEVICE)
    clean = {k: v for k, v in os.environ.items() if k not in ("POCL_DEVICES", "FOAMSLICER_DEVICE")}
    run = subprocess.run([sys.executable, str(script), *([spec] if spec else [])], capture_output=True, text=True,
                         env={**clean, **env}, timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == repr([(driver, devices)])


# Jobs pulled ahead of the results taken: at most IN_FLIGHT a worker (memory stays flat however many
# layers), and at least that many (a worker done with its layer finds the next one waiting); the
# results pipe holds a layer's G-code (100 KiB) without its worker waiting for it to be read.
_AHEAD = '''
import fcntl
import sys

from slicer import layerpool

pulled = []


class Echo:
    def layer(self, i):
        return i


def jobs():
    for i in range(40):
        pulled.append(i)
        yield (i,)


if __name__ == "__main__":
    ahead = []
    for k, out in enumerate(layerpool.map_layers(Echo(), jobs(), 2)):
        assert out == k
        ahead.append(len(pulled) - k)
    pool = layerpool._new_pool(1, None)
    try:
        size = fcntl.fcntl(pool._result_queue._reader.fileno(), fcntl.F_GETPIPE_SZ)
    finally:
        layerpool._stop(pool, kill=True)
    print(max(ahead), size)
'''


def test_layers_in_flight_are_bounded_and_the_results_pipe_holds_a_layer(tmp_path):
    from slicer import layerpool

    script = tmp_path / "ahead.py"
    script.write_text(_AHEAD)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    most, size = map(int, run.stdout.split())
    assert most == layerpool.IN_FLIGHT * 2
    with open("/proc/sys/fs/pipe-max-size") as fh:
        assert size == min(layerpool.RESULTS_PIPE, int(fh.read()))


# A worker's garbage collector leaves alone what the worker started with (frozen: a full collection
# traversed all of it, 10-15 ms, writing to every page it shares with this process); this process is
# not left frozen.
_FROZEN = '''
import gc

from slicer import layerpool


class Work:
    def __init__(self):
        self.rows = [[i] for i in range(1000)]

    def layer(self, i):
        mine = [i]                      # made in the layer: collected as ever
        ids = {id(o) for o in gc.get_objects()}
        return id(self) not in ids, id(self.rows[0]) not in ids, id(mine) in ids


if __name__ == "__main__":
    out = list(layerpool.map_layers(Work(), ((i,) for i in range(4)), 2))
    print(all(all(r) for r in out), gc.get_freeze_count())
'''


def test_what_a_worker_starts_with_is_frozen_for_its_garbage_collector(tmp_path):
    script = tmp_path / "frozen.py"
    script.write_text(_FROZEN)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["True", "0"]


# A worker's error that does not pickle: pyopencl's (an _ErrorRecord inside) came back as the pool's
# "TypeError: cannot pickle '_ErrorRecord' object", a traceback for the user.
_UNPICKLABLE = '''
from slicer import layerpool, runtime
from slicer.errors import UserError


def no_such_kernel():
    import pyopencl as cl               # (here: imported before warm(), it would keep warm() from forking)

    cl.Kernel(runtime.get().program("chains"), "no_such_kernel")


class NoSuchKernel:
    def layer(self, i):
        no_such_kernel()


if __name__ == "__main__":
    layerpool.warm(2, "colorsys")
    for call in (lambda: layerpool.apart(no_such_kernel),
                 lambda: list(layerpool.map_layers(NoSuchKernel(), ((i,) for i in range(4)), 2))):
        try:
            call()
        except UserError as exc:
            print(exc.exit_code, exc)
'''


def test_a_workers_error_that_does_not_pickle_comes_back_as_one_line(tmp_path):
    """layerpool._sent_back: a pyopencl error in a worker, before the layers or in one, reaches the
    command as the machine's error (exit code 1) with its type and message."""
    script = tmp_path / "unpicklable.py"
    script.write_text(_UNPICKLABLE)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    line = "1 a worker process failed: pyopencl._cl.LogicError: clCreateKernel failed: INVALID_KERNEL_NAME"
    assert run.stdout.splitlines() == [line, line], run.stdout


# A process that may open only a few more files than it has open: each worker takes a few pipes.
_NO_FILES = '''
import os
import resource

from slicer import layerpool
from slicer.errors import UserError


class Square:
    def layer(self, i):
        return i * i


if __name__ == "__main__":
    hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
    soft = len(os.listdir("/proc/self/fd")) + 4
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    for warm in (True, False):
        try:
            if warm:
                layerpool.warm(4, "colorsys")
            else:
                list(layerpool.map_layers(Square(), ((i,) for i in range(8)), 4))
        except UserError as exc:
            print(exc.exit_code, str(exc) == f"too many open files for 4 worker processes (ulimit -n {soft}): "
                                             "raise the limit, or use --threads 1")
    print(list(layerpool.map_layers(Square(), ((i,) for i in range(4)), 1)))
'''


def test_too_few_files_for_the_workers_is_one_line(tmp_path):
    """``ulimit -n 16``: os.pipe's "Too many open files" as the workers started was a traceback; now
    one line that names the limit and --threads 1 (which works under it), exit code 1."""
    script = tmp_path / "nofiles.py"
    script.write_text(_NO_FILES)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines() == ["1 True", "1 True", "[0, 1, 4, 9]"], run.stdout
