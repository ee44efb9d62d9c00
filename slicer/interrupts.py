"""Ctrl-C held back while code that must not be cut in half runs.

A KeyboardInterrupt raised in the middle of a library's set-up leaves it half-built: pyopencl's
kernel-invoker cache, cut in its constructor, prints a traceback from its ``__del__`` at exit.
:func:`ctrl_c_held` makes a Ctrl-C that arrives during its block wait for the block's end, where
KeyboardInterrupt is raised as usual.  It also blocks SIGINT in this thread meanwhile, so that the
processes and threads started in the block (the layer workers, the OpenCL driver's threads) keep it
blocked for good: Ctrl-C is this process's to handle, always in Python.  At the block's end the mask
is put back as it was: a worker, which starts with SIGINT blocked, keeps it blocked.

:func:`end_on_termination` makes SIGTERM and SIGHUP (``timeout``, systemd, a closed terminal)
end a command as Ctrl-C does, its temporary files removed and its workers stopped.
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


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where Python handles it, so that everything that cleans up after a
    Ctrl-C (a half-written output's temporary file, the layer workers) does so for these too."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _terminate(signum, frame):
    raise Terminated(signum)


def end_on_termination() -> None:
    """SIGTERM and SIGHUP raise :class:`Terminated` in the main thread (a command that prints
    replaces them with its own: a cancel). Processes forked afterwards put them back to the
    default (:func:`default_termination`)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None and signal.getsignal(sig) in (signal.SIG_DFL, None):
            signal.signal(sig, _terminate)


def default_termination() -> None:
    """SIGTERM and SIGHUP kill this process again (a layer worker: the command that started it
    stops it)."""
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None and signal.getsignal(sig) is _terminate:
            signal.signal(sig, signal.SIG_DFL)
