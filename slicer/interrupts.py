"""Ctrl-C held back while code that must not be cut in half runs.

A KeyboardInterrupt raised in the middle of a library's set-up leaves it half-built: pyopencl's
kernel-invoker cache, cut in its constructor, prints a traceback from its ``__del__`` at exit.
:func:`ctrl_c_held` makes a Ctrl-C that arrives during its block wait for the block's end, where
KeyboardInterrupt is raised as usual.  It also blocks SIGINT in this thread meanwhile, so that the
processes and threads started in the block (the layer workers, the OpenCL driver's threads) keep it
blocked for good: Ctrl-C is this process's to handle, always in Python.  At the block's end the mask
is put back as it was: a worker, which starts with SIGINT blocked, keeps it blocked.
"""

from __future__ import annotations

import contextlib
import signal
import threading


@contextlib.contextmanager
def ctrl_c_held():
    """Defer Ctrl-C to the end of the ``with`` block (only the main thread handles it).

    Blocking SIGINT in this thread is not enough on its own: threads started earlier (numpy's
    BLAS, at import) may take the signal, and Python then raises KeyboardInterrupt in this thread
    anyway.  So the Python handler, too, only records it until the block ends.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        # The mask as it was: a layer worker, started with SIGINT blocked, keeps it blocked.
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        # None: a handler set outside Python, which cannot be put back; Python's default instead.
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)
        if caught and previous in (None, signal.default_int_handler):
            raise KeyboardInterrupt
        if caught and callable(previous):
            previous(signal.SIGINT, None)          # an outer hold's, or a program's own handler
