"""Ctrl-C held back while code that must not be cut in half runs, and taken once.

A KeyboardInterrupt raised in the middle of a library's set-up leaves it half-built: pyopencl's
kernel-invoker cache, cut in its constructor, prints a traceback from its ``__del__`` at exit.
:func:`ctrl_c_held` makes a Ctrl-C that arrives during its block wait for the block's end, where
KeyboardInterrupt is raised as usual (SIGTERM and SIGHUP too, where they end the command).  It also
blocks SIGINT in this thread meanwhile, so that the processes and threads started in the block (the
layer workers, the OpenCL driver's threads) keep it blocked for good: Ctrl-C is this process's to
handle, always in Python.  At the block's end the mask is put back as it was: a worker, which starts
with SIGINT blocked, keeps it blocked.

:func:`end_on_termination` makes SIGTERM and SIGHUP (``timeout``, systemd, a closed terminal)
end a command as Ctrl-C does, its temporary files removed and its workers stopped; and it makes the
first of them all (Ctrl-C included) the only one: the command is ending, and a second one (Ctrl-C
pressed again; ``timeout``, which signals the command and then its process group) would cut its
cleanup in half (a worker pool's threads left waiting at exit, a temporary file left behind, a
traceback after the line).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

# signal's own functions, without the enums its wrappers make of every handler and mask: a hold
# (two of them a layer, in layerpool) costs a few microseconds instead of 25.
try:
    import _signal as _os_signal
except ImportError:                 # (not CPython)
    _os_signal = signal

# The signals a command ends on: SIGINT always, SIGTERM and SIGHUP once end_on_termination has set them.
_ENDING_SIGNALS = tuple(int(s) for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None))
                        if s is not None)
_SIGINT = int(signal.SIGINT)
_SIGINT_ONLY = {_SIGINT}
# Once a signal has ended the command: {"exc": the exception raised, "handlers": the handlers it replaced}.
_ENDING: dict = {}


class _Held:
    """A hold's handler: it only notes the signal (a class of its own, so that a worker forked in a
    hold knows it for one: :func:`default_termination`)."""

    def __init__(self, caught: list):
        self.caught = caught

    def __call__(self, signum, frame):
        self.caught.append(signum)


@contextlib.contextmanager
def ctrl_c_held():
    """Defer Ctrl-C to the end of the ``with`` block (only the main thread handles it), and SIGTERM
    and SIGHUP where they end the command (:func:`end_on_termination`).  The block gets the list of
    the signals held so far (a cleanup that can cut its waits short once one came).

    Blocking SIGINT in this thread is not enough on its own: threads started earlier (numpy's
    BLAS, at import) may take the signal, and Python then raises KeyboardInterrupt in this thread
    anyway.  So the Python handler, too, only records it until the block ends.  There the first
    signal held is handled as it would have been (KeyboardInterrupt, or an outer hold's note), unless
    the command is ending by one already (:func:`_ending`: a cleanup on its way out), where it is
    dropped.
    """
    caught: list = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return
    held = _Held(caught)
    previous = {_SIGINT: _os_signal.signal(_SIGINT, held)}
    for sig in _ENDING_SIGNALS[1:]:
        if _os_signal.getsignal(sig) is _terminate:
            previous[sig] = _os_signal.signal(sig, held)
    mask = _os_signal.pthread_sigmask(signal.SIG_BLOCK, _SIGINT_ONLY)
    try:
        yield caught
    finally:
        # The mask as it was: a layer worker, started with SIGINT blocked, keeps it blocked.
        _os_signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        for sig, handler in previous.items():
            # None: a handler set outside Python, which cannot be put back; Python's default instead.
            _os_signal.signal(sig, signal.default_int_handler if handler is None else handler)
        if caught and not _ending():
            handler = previous[caught[0]]
            if handler is None:
                handler = signal.default_int_handler        # (it raises KeyboardInterrupt)
            if callable(handler):
                handler(caught[0], None)                    # an outer hold's, or a program's own handler


def _ending() -> bool:
    """Whether this process is ending by a signal already: one taken (:func:`end_on_termination`),
    or a KeyboardInterrupt being handled (the hold ends in the cleanup after one, or after an
    exception raised while one was handled)."""
    if _ENDING:
        return True
    exc, seen = sys.exc_info()[1], set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__context__
    return False


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where Python handles it, so that everything that cleans up after a
    Ctrl-C (a half-written output's temporary file, the layer workers) does so for these too."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt(signum, frame):
    _end(KeyboardInterrupt())


def _terminate(signum, frame):
    _end(Terminated(signum))


def _end(exc: KeyboardInterrupt) -> None:
    """Raise exc, the command's end, and ignore the ending signals from now on: the first one says
    how the command ends (its line, its exit code), and the cleanup it starts runs to its end.

    A handler can run inside another (Python checks for signals at each call): the one that gets
    here first, and raises, is the end; the other returns.  Nothing between the test and the note
    lets another handler in."""
    if _ENDING:
        return
    _ENDING["exc"] = exc
    handlers = _ENDING["handlers"] = {}
    for sig in _ENDING_SIGNALS:
        if signal.getsignal(sig) in (_interrupt, _terminate):
            handlers[sig] = signal.signal(sig, signal.SIG_IGN)
    raise exc


def _lost(unraisable) -> None:
    """``sys.unraisablehook``: the ending signal's exception raised where Python could only print it
    (a ``__del__``, a generator the garbage collector closed) is lost, and the command goes on; so
    the signals reach it again.  And a signal that came just as its handler was set to be ignored
    (:func:`_end`, or a command's own end) is ignored as it should be, where CPython printed
    "OSError: Signal 15 ignored due to race condition" (``PyErr_CheckSignals`` finds a signal noted
    for a Python handler that is gone) after the command's line."""
    exc = unraisable.exc_value
    if _ENDING and exc is _ENDING.get("exc") and threading.current_thread() is threading.main_thread():
        for sig, handler in _ENDING.get("handlers", {}).items():
            signal.signal(sig, handler)
        _ENDING.clear()
    elif unraisable.object is None and type(exc) is OSError and any(
            str(exc) == f"Signal {int(sig)} ignored due to race condition"
            and signal.getsignal(sig) == signal.SIG_IGN for sig in _ENDING_SIGNALS):
        return
    _PRINT_UNRAISABLE(unraisable)


_PRINT_UNRAISABLE = sys.unraisablehook


def end_on_termination() -> None:
    """SIGTERM and SIGHUP raise :class:`Terminated` in the main thread (a command that prints
    replaces them with its own: a cancel), Ctrl-C KeyboardInterrupt as before; the first of them
    ends the command, and later ones are ignored (:func:`_end`).  Processes forked afterwards put
    SIGTERM and SIGHUP back to the default (:func:`default_termination`)."""
    global _PRINT_UNRAISABLE
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _interrupt)
    for sig in _ENDING_SIGNALS[1:]:
        if signal.getsignal(sig) in (signal.SIG_DFL, None):
            signal.signal(sig, _terminate)
    if sys.unraisablehook is not _lost:
        _PRINT_UNRAISABLE, sys.unraisablehook = sys.unraisablehook, _lost


def default_termination() -> None:
    """SIGTERM and SIGHUP kill this process again, and Ctrl-C is ignored (a layer worker: the command
    that started it stops it; forked in a hold, it has the hold's handlers, which only note them)."""
    for sig in _ENDING_SIGNALS[1:]:
        if isinstance(signal.getsignal(sig), _Held) or signal.getsignal(sig) is _terminate:
            signal.signal(sig, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
