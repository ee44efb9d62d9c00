"""Layers worked out in parallel worker processes.

The slicer's layers: each layer's G-code depends only on its own
cross-section and skin mask (``Slicer.layer``: it starts from the seam point,
ends retracted, and absolute E restarts at every layer).  The post-processor's:
a layer's foam, shared between its blocks and ordered, depends only on its
height, its region and its blocks' extrusions and start points
(``postprocess.FoamLayers``).  So layers can be worked out in any order and
joined in index order: the output is byte-identical for any number of
workers.  The workers are processes forked from the command's own process,
where it has not loaded OpenCL (a context does not survive a fork, so each
worker makes its own, and runs its kernels in its own thread:
:func:`run_kernels_in_the_calling_thread`); else from a fork server (a fresh
interpreter, started once per command, that imports the modules the layers
need and never touches OpenCL).  Each makes its OpenCL context as it starts.
Each is given a copy of the work object (the slicer without its mesh): with
every layer, a small one sent to a server's worker or to workers forked before
the work existed; else once, as the worker starts; at most four layers per
worker are in flight (``IN_FLIGHT``: with two, a worker done with its layer
sometimes had no next one while this process was busy), so memory stays flat as
the part grows.  A command gets its workers ready ahead (:func:`warm`), while it
reads its model and profiles: it forks them then, or where they will come from
a server, starts it.
"""

from __future__ import annotations

import gc
import importlib
import os
import pickle
import sys
from collections import deque
from collections.abc import Iterable, Iterator
from contextlib import contextmanager

from .errors import EnvironmentFailed, UserError, WorkerLost
from .interrupts import ctrl_c_held

MAX_THREADS = 8
INLINE_STATE = 1 << 16  # bytes: a work object up to this size travels with each layer
IN_FLIGHT = 4           # layers per worker in flight: sent to the pool and not yet taken back
RESULTS_PIPE = 1 << 20  # bytes the results' pipe holds (Linux; 64 KiB by default)
_WORK = None            # the worker process's copy of the work object (a pool serves one map_layers call)
_EARLY = None           # (process, threads, device, pool): workers warm() forked, for the next map_layers
_PRELOAD: list = []     # the modules warm() named: a fork server imports them before its workers start
_CL_IMPORTED = False    # whether warm() imported pyopencl here, into a process without it (_forkable)


def default_threads() -> int:
    """One worker per core (at most MAX_THREADS); 1 on a single core."""
    return max(1, min(os.cpu_count() or 1, MAX_THREADS))


def threads_option(value, command: str) -> int:
    """A ``--threads`` value (None: :func:`default_threads`), checked: an integer 1..4 x MAX_THREADS."""
    threads = default_threads() if value is None else value
    if not (isinstance(threads, int) and not isinstance(threads, bool) and 1 <= threads <= 4 * MAX_THREADS):
        raise UserError(f"{command}: --threads {threads} is out of range (an integer 1..{4 * MAX_THREADS})")
    return threads


def run_kernels_in_the_calling_thread(device: str | None) -> None:
    """PoCL's ``basic`` CPU driver for this process and the ones it starts (before its first OpenCL
    call): it runs each kernel in the thread that waits for it, where the ``pthread`` driver hands
    each one to a thread of its own and wakes the waiting thread when it is done, 60-80 us a wait
    against 4 (a kernel and its read back).  A layer's work is many small kernels (the cone foam
    waits for them six times a layer, and the handoff's latency holds up the host's work too): the
    cube's slice takes 15% less time with one process, 5-7% less with two workers, though
    ``pthread`` would run the kernels on two cores.  Both drivers stay listed, ``basic`` first (PoCL
    lists its drivers in a fixed order; a build without ``basic`` leaves ``pthread``).  Only for
    the default CPU device (``device``: the one requested, as ``runtime.select_device`` takes it;
    None: ``FOAMSLICER_DEVICE``), and where the user has not chosen PoCL's drivers
    (``POCL_DEVICES``)."""
    spec = device if device is not None else os.environ.get("FOAMSLICER_DEVICE", "cpu")
    if spec.strip().lower() in ("", "cpu", "default"):
        os.environ.setdefault("POCL_DEVICES", "basic pthread")


def _start(cores: int, device: str | None, state: bytes | None = None) -> None:
    from .interrupts import default_termination

    default_termination()               # a SIGTERM kills a worker, Ctrl-C is the command's own process's
    _die_with_the_parent()
    # The workers share the cores: PoCL's pthread driver would otherwise start a thread per core in each.
    os.environ.setdefault("POCL_MAX_PTHREAD_COUNT", str(cores))
    run_kernels_in_the_calling_thread(device)
    runtime = importlib.import_module(f"{__package__}.runtime")     # before the first layer comes
    if state is not None:
        _take(state, device)
    elif device is not None:
        runtime.select_device(device)
    _open_device(runtime)
    gc.freeze()                         # what the worker starts with lives as long as it does (_new_pool)


def _open_device(runtime) -> None:
    """This worker's OpenCL context, and the programs every slice runs, made as it starts rather than
    in its first layer (the platform, the context and two programs; pyopencl came with the fork):
    where :func:`warm` forked the workers, while the command still reads its model.  A failure is
    left for the first layer, which reports it as the user's error it is (no OpenCL platform, say)."""
    try:
        rt = runtime.get()
        for source in ("chains", "gcode"):
            rt.program(source)
    except Exception:
        pass


def _die_with_the_parent() -> None:
    """End this worker as soon as the process that started it is gone. A command that ends on its own
    stops its workers, but one killed outright (SIGKILL, the OOM killer, an abort in a native library)
    cannot, and a worker waiting for its next layer would wait forever: its sibling workers hold the
    task queue's other end open. A daemon thread waits on the parent's sentinel (``multiprocessing``'s
    handle that is ready once the parent has exited, on every platform) and exits the process."""
    import multiprocessing
    import threading
    from multiprocessing.connection import wait

    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch():
        wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _take(state: bytes, device: str | None) -> None:
    """This worker's copy of the work, pickled in ``state``."""
    global _WORK
    from . import runtime

    if device is not None:
        runtime.select_device(device)
    _WORK = pickle.loads(state)


def _plan(state: bytes | None, device: str | None, job):
    """Layer ``job`` of the work: given as ``state`` (unpickled by a worker's first layer), or None
    where the worker was started with it."""
    if _WORK is None:
        _take(state, device)
    return _WORK.layer(*job)


def _sent_back(fn, *args):
    """``fn(*args)`` in a worker, an exception it raises sent back as it is where it pickles, else as
    ``errors.EnvironmentFailed`` with its type's name and message.  pyopencl's errors do not pickle
    (``cannot pickle '_ErrorRecord' object``): the pool then sent back that TypeError instead, which
    reached the user as a traceback; a driver's error in a worker (one under a small ``ulimit -v``,
    say) is the machine's, in one line."""
    try:
        return fn(*args)
    except Exception as exc:
        try:
            pickle.loads(pickle.dumps(exc))
        except Exception:
            from .runtime import address_space_hint

            raise EnvironmentFailed(f"a worker process failed: {type(exc).__module__}.{type(exc).__qualname__}: "
                                    f"{exc}{address_space_hint()}") from None
        raise


def _ready() -> None:
    """A first task for each worker: it makes the pool start them all at once."""


def _spawn_holding_ctrl_c(pool, threads: int) -> None:
    """Start the pool's workers with SIGINT blocked, which they keep: the fork server, started under
    the same hold (by :func:`warm`, or here with the first pool), keeps it through exec, and the
    workers forked from it inherit it (spawned workers, where there is no fork server, keep it
    through their own exec).  Ctrl-C reaches the whole process group, and it is this process's to
    handle (one line, the pool shut down), not a traceback from each worker.  Here it is only held
    back while they start, and raised right after."""
    with ctrl_c_held():
        for _ in range(threads):           # each submit with no idle worker spawns one
            pool.submit(_ready)


def _forkable() -> bool:
    """Whether this process can fork the workers itself: on Linux (macOS's system libraries do not
    survive a fork), where it has not loaded OpenCL (a context, or the ICD loader's state, does not
    survive one: pyopencl not imported, or imported by :func:`warm` and no platform asked for since,
    ``runtime.platforms_queried``) and runs no other thread (a lock one held would stay held in the
    children).  A slicing command has, at its layers, imported numpy, shapely and the slicer, and
    opened no OpenCL platform: a worker forked from it starts at once, and no fork server imports
    them again (0.1-0.15 s of CPU, and its start, saved: the 40 mm cube 4% quicker, a 5 mm part 14%)."""
    import threading

    runtime = sys.modules.get(f"{__package__}.runtime")
    clean = "pyopencl" not in sys.modules or (_CL_IMPORTED and not getattr(runtime, "platforms_queried", False))
    return sys.platform.startswith("linux") and clean and threading.active_count() == 1


def _context(fork: bool = False):
    """multiprocessing's context for the workers: with ``fork``, forked from this process
    (:func:`_forkable`); else from a fork server, to preload the runtime, pyopencl and the modules
    :func:`warm` named (where it is not running yet): forked from a server that has imported Python,
    numpy, shapely, pyopencl and the slicer once, a worker starts in tens of milliseconds; spawned,
    each would import them all again (0.25 s).  Where there is no fork server (Windows), spawned."""
    import multiprocessing

    if fork:
        return multiprocessing.get_context("fork")
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([f"{__package__}.runtime", "pyopencl", *_PRELOAD])
    return ctx


def _new_pool(threads: int, device: str | None, state: bytes | None = None, fork: bool = False):
    from concurrent.futures import ProcessPoolExecutor

    try:
        pool = ProcessPoolExecutor(threads, mp_context=_context(fork), initializer=_start,
                                   initargs=(max(1, (os.cpu_count() or 1) // threads), device, state))
    except OSError as exc:
        raise _out_of_files(exc, threads) from None
    _widen_results_pipe(pool)
    # The objects this process has (its modules, the model, the work object) live as long as the
    # workers do: frozen (gc.freeze) for the fork, and in each worker once it has started (_start),
    # its garbage collector leaves them alone.  Traversing them all, as a worker's full collection
    # otherwise did, cost 10-15 ms each time and wrote to every page it shares with this process.
    gc.freeze()
    try:
        _spawn_holding_ctrl_c(pool, threads)
        gc.unfreeze()                   # here, collected as before
    except BaseException as exc:        # a Ctrl-C held back while they started: none of them is kept
        gc.unfreeze()                   # (not in a finally: a Ctrl-C there would leave the pool running)
        _stop(pool, kill=True)
        if isinstance(exc, OSError):
            raise _out_of_files(exc, threads) from None
        raise
    return pool


def _out_of_files(exc: OSError, threads: int) -> Exception:
    """What to raise for ``exc``, raised as a pool of ``threads`` workers started: where this process
    may open no more files (each worker takes a few pipes: a traceback under ``ulimit -n 16``), the
    machine's error in one line that names the limit and what to do; else ``exc`` itself."""
    import errno

    if exc.errno != errno.EMFILE:
        return exc
    try:
        import resource

        limit = f" (ulimit -n {resource.getrlimit(resource.RLIMIT_NOFILE)[0]})"
    except ImportError:
        limit = ""
    return EnvironmentFailed(f"too many open files for {threads} worker processes{limit}: raise the limit, "
                             "or use --threads 1")


def _widen_results_pipe(pool) -> None:
    """Let the pool's results pipe hold ``RESULTS_PIPE`` bytes, where Linux lets it (``F_SETPIPE_SZ``,
    up to /proc/sys/fs/pipe-max-size, 1 MiB by default): a layer's G-code and words are about 100
    KiB, more than the default 64 KiB, so a worker that finished one waited, before it could start
    the next, until this process's pool thread had read all of it, and that thread waits for the GIL
    while this process estimates the G-code.  Not widened: the worker waits, as before."""
    try:
        import fcntl

        fcntl.fcntl(pool._result_queue._reader.fileno(), fcntl.F_SETPIPE_SZ, RESULTS_PIPE)
    except (ImportError, AttributeError, OSError):
        pass


def warm(threads: int, *modules: str) -> None:
    """Get the workers of a command's :func:`map_layers` call ready ahead, while the command reads
    its model and profiles.  First, for every command, pyopencl is imported
    (``runtime.import_pyopencl``: it opens nothing, and a missing one is the user's error now).

    A process that can fork them itself (:func:`_forkable`) imports ``modules`` and forks them now:
    each makes its OpenCL context as it starts (:func:`_open_device`), and the next map_layers call
    takes them, its work object sent with each layer (where it is at most ``INLINE_STATE``; else
    that call forks workers of its own, as without warm()).  Until then the work before the layers
    that loads OpenCL runs in one of them (:func:`apart`), so that this process stays clear of it.
    A first slice of the 40 mm cube's foam settings 9% quicker (its density measured meanwhile), a
    slice with fields 3%, one with the density cached 1%.  A command that ends before
    its layers stops them (:func:`release`).  Otherwise the fork server starts now, importing
    ``modules``: it takes about 0.25 s (Python, numpy, shapely, pyopencl, the slicer).  The server
    leaves with the command."""
    global _EARLY, _CL_IMPORTED
    from . import runtime

    release()                           # workers an earlier warm() left untaken (a caller's, in Python)
    _PRELOAD[:] = modules
    # pyopencl, which opens nothing as it is imported (40-60 ms): once here, where workers forked
    # later have it from the start (the 40 mm cube's are ready after 20 ms of CPU instead of
    # 63-66), and a missing one is the user's one-line error before any work.
    _CL_IMPORTED = _CL_IMPORTED or "pyopencl" not in sys.modules
    runtime.import_pyopencl()
    if threads <= 1 or _context().get_start_method() != "forkserver":
        return
    if _forkable():
        for name in modules:            # the workers have them from the start
            importlib.import_module(name)
        device = runtime.requested_device()
        _EARLY = (os.getpid(), threads, device, _new_pool(threads, device, None, True))
    else:
        _start_server()


def release() -> None:
    """Stop the workers :func:`warm` forked that no map_layers call took (the command failed, or was
    interrupted, before its layers): killed, they hold nothing."""
    global _EARLY
    early, _EARLY = _EARLY, None
    if early is not None and early[0] == os.getpid():
        _stop(early[3], kill=True)


def _take_early(threads: int, device: str | None, state: bytes):
    """The pool :func:`warm` forked, where it suits this call (as many workers, the same device, and
    a work object small enough to send with each layer); else None, that pool stopped.  It stays
    :func:`release`'s until the call's ``with`` block has it (:func:`_workers`): a Ctrl-C in
    between left it running, its manager thread waiting at exit where a worker died mid-result."""
    early = _EARLY
    if early is not None and early[0] == os.getpid() and early[1:3] == (threads, device) \
            and len(state) <= INLINE_STATE:
        return early[3]
    release()
    return None


def apart(fn, *args):
    """``fn(*args)``, in one of the layer workers :func:`warm` forked, where it did, else here.  For
    work before the layers that loads OpenCL (the foam's density measured on a probe: on a first
    slice of a foam's settings, and on every slice with fields): done apart, it leaves this process
    free of OpenCL, so that workers it forks later (a work object too large to send with each layer)
    still come from it instead of a fork server started late."""
    if _EARLY is None or _EARLY[0] != os.getpid():
        return fn(*args)
    from concurrent.futures.process import BrokenProcessPool

    pool = _EARLY[3]
    try:
        return _result(pool, _submit(pool, _sent_back, fn, *args))
    except BrokenProcessPool:
        release()
        raise WorkerLost("a worker process died while measuring or loading something before the layers "
                         "(killed, or out of memory?); --threads 1 does it in this process") from None


def _start_server() -> None:
    """Start multiprocessing's fork server (its preload set by :func:`_context`) with SIGINT
    blocked, which the server and every worker keep."""
    from multiprocessing import forkserver, resource_tracker

    # The fork server starts multiprocessing's resource tracker first, unless it runs, and
    # unblocks SIGINT once it has: the server would then start, and import, with it unblocked.
    resource_tracker.ensure_running()
    with ctrl_c_held():
        forkserver.ensure_running()


def map_layers(work, jobs: Iterable[tuple], threads: int) -> Iterator:
    """``work.layer(*job)`` for each job, in order; with threads > 1 on that many worker processes
    (forked from this process, :func:`_forkable`, or else from the fork server)."""
    if threads <= 1:
        for job in jobs:
            yield work.layer(*job)
        return
    from . import runtime

    state, device = pickle.dumps(work), runtime.requested_device()
    early = _take_early(threads, device, state)
    fork = early is not None or _forkable()
    inline = early is not None or (not fork and len(state) <= INLINE_STATE)   # else given to each worker once
    with _workers(threads, device, None if inline else state, fork, early) as pool:
        pending: deque = deque()
        for job in jobs:
            pending.append(_submit(pool, _sent_back, _plan, state if inline else None, device, job))
            if len(pending) >= IN_FLIGHT * threads:
                yield _result(pool, pending.popleft())
        while pending:
            yield _result(pool, pending.popleft())


@contextmanager
def _workers(threads: int, device: str | None, state: bytes | None, fork: bool, pool=None):
    """A pool of ``threads`` workers (:func:`_new_pool`; or ``pool``, started already) for the ``with``
    block of :func:`map_layers`, shut down at its end (:func:`_stop`: killed where the block did not
    finish, an error, a Ctrl-C or work abandoned); a worker gone meanwhile is :class:`WorkerLost`."""
    from concurrent.futures.process import BrokenProcessPool

    global _EARLY
    if pool is None:
        pool = _new_pool(threads, device, state, fork)
    try:
        if _EARLY is not None and _EARLY[3] is pool:
            _EARLY = None               # this block's now (_take_early)
        yield pool
    except BrokenProcessPool:
        _stop(pool, kill=True)
        raise WorkerLost(f"a worker process died while planning layers (killed, or out of memory with {threads} "
                         f"of them?); --threads 1 plans them in this process") from None
    except BaseException:
        _stop(pool, kill=True)
        raise
    _stop(pool, kill=False)


def _submit(pool, fn, *args):
    """``pool.submit(fn, *args)``, Ctrl-C, SIGTERM and SIGHUP held back (:func:`_result`)."""
    with ctrl_c_held():
        return pool.submit(fn, *args)


def _result(pool, future, poll: float = 0.5):
    """The future's result, or BrokenProcessPool as soon as one of the pool's workers is gone.

    The pool finds out by itself when a worker dies, except when it dies while it writes a result:
    the pool's manager thread then waits for the rest of that message, the other workers for the
    result pipe's lock the dead one held, and the future would never be done.  So the wait looks at
    the workers every ``poll`` seconds (a worker of the pool only leaves when the pool shuts down).

    Each wait holds Ctrl-C, SIGTERM and SIGHUP back (``interrupts.ctrl_c_held``), as
    :func:`_submit` does: they are raised as it returns (a layer in, or ``poll`` seconds).  Raised
    inside the future's ``with self._condition`` (or the pool's queue's, as it submits), at the start
    of ``threading.Condition.__exit__``, which is Python, a KeyboardInterrupt left that lock held: the
    pool's manager thread then waited for it for ever, as it handed the future its result or cancelled
    it, and the interpreter for that thread at exit (a hang after "terminated (SIGTERM)", 1 run in
    20 to 40 of ``timeout`` on a slice)."""
    from concurrent.futures import TimeoutError as FutureTimeout
    from concurrent.futures.process import BrokenProcessPool

    while True:
        try:
            with ctrl_c_held():
                return future.result(timeout=poll)
        except FutureTimeout:
            procs = list((getattr(pool, "_processes", None) or {}).values())     # CPython's own table
            if any(p.exitcode is not None for p in procs):
                raise BrokenProcessPool("a worker process left while a layer was in flight") from None


STOP_S = 10.0   # seconds a pool's workers have to leave once told to (the work done), before they are killed
REAP_S = 5.0    # seconds for a killed worker, and then for the pool's manager thread, to be gone


def _stop(pool, kill: bool) -> None:
    """Shut the pool down without waiting on it for ever: a worker killed while it held the pool's
    result pipe (even as the pool shuts down) can leave the others blocked, so workers that have not
    left within ``STOP_S`` seconds are killed; with ``kill`` (the work abandoned: an error, Ctrl-C, a
    worker that died) at once.  They hold nothing that needs saving.

    Ctrl-C, SIGTERM and SIGHUP are held back meanwhile (``interrupts.ctrl_c_held``): a second one
    (Ctrl-C pressed again, or ``timeout``, which signals the command and then its process group)
    that cut this cleanup in half, in the join of a worker, left the pool's manager thread waiting
    for ever on the result pipe this process still held open, and the interpreter waiting for that
    thread at exit (a hang after "interrupted", or a traceback from the next Ctrl-C).  One held here
    kills the workers at once, and is raised at the end, unless the command is ending by one already.
    Stopping a pool again (a cleanup that did not finish) finishes it."""
    with ctrl_c_held() as held:
        _shut_down(pool, kill, held)


def _shut_down(pool, kill: bool, held: list) -> None:
    import time

    parts = getattr(pool, "_layerpool_parts", None)
    if parts is None:       # (shutdown forgets all three: kept for a second call)
        parts = pool._layerpool_parts = (
            list((getattr(pool, "_processes", None) or {}).values()),      # CPython's own table of them
            getattr(pool, "_result_queue", None), getattr(pool, "_executor_manager_thread", None))
    procs, results, manager = parts
    pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + STOP_S
    for p in procs:
        while not kill and not held and p.is_alive() and time.monotonic() < deadline:
            p.join(timeout=0.05)
        if p.is_alive():
            p.kill()
    for p in procs:
        p.join(timeout=REAP_S)
    # A worker killed as it wrote a result leaves the pool's manager thread waiting for the rest of
    # that message, and the interpreter waits for that thread at exit (a hang after the slice had
    # ended, seen on Ctrl-C).  With every worker gone (left or killed), closing this process's copy
    # of the result pipe's writing end ends that wait: the thread reads end of file, takes the pool
    # as broken, and leaves.
    if results is not None:
        try:
            results._writer.close()
        except OSError:
            pass
    # The manager thread closes its wake-up pipe as it leaves, and CPython 3.11's exit handler for
    # the pools (concurrent.futures.process._python_exit) writes to that pipe without its lock: an
    # exit while the thread is leaving wrote into a closed pipe (a traceback after "foamslicer:
    # interrupted", seen in CI).  Once the thread is gone, the handler sees the pipe closed.
    if manager is not None:
        manager.join(timeout=REAP_S)
