"""Ctrl-C held back and taken once (slicer.interrupts): in a fresh interpreter, a real SIGINT; and a
real slice given signal after signal."""

import os
import signal
import subprocess
import sys
import time

import pytest

CODE = """
import os, signal, threading, time
from slicer.interrupts import ctrl_c_held

spinner = threading.Thread(target=time.sleep, args=(3,), daemon=True)   # started before: SIGINT open
spinner.start()
seen = []
try:
    with ctrl_c_held():
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(200000):            # Python would raise at any of these checks
            pass
        seen.append("block finished")
        inside = threading.Thread(target=lambda: seen.append(signal.pthread_sigmask(signal.SIG_BLOCK, [])))
        inside.start()
        inside.join()
    seen.append("not raised")
except KeyboardInterrupt:
    seen.append("raised after")
print(seen[0], "|", signal.SIGINT in seen[1], "|", seen[2])
assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
"""


def test_ctrl_c_waits_for_the_block_and_threads_started_in_it_keep_it_blocked():
    res = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "block finished | True | raised after"


NESTED = """
import os, signal
from slicer.interrupts import ctrl_c_held

steps = []
try:
    with ctrl_c_held():
        with ctrl_c_held():
            os.kill(os.getpid(), signal.SIGINT)
            steps.append("inner done")
        steps.append("outer done")
except KeyboardInterrupt:
    steps.append("raised")
print(" | ".join(steps))
"""


def test_a_hold_inside_a_hold_passes_the_ctrl_c_out_to_the_outer_end():
    res = subprocess.run([sys.executable, "-c", NESTED], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "inner done | outer done | raised"


BLOCKED = """
import signal
from slicer.interrupts import ctrl_c_held

signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})     # as a layer worker starts
with ctrl_c_held():
    pass
print(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))
"""


def test_a_hold_leaves_sigint_blocked_where_it_was_blocked_before():
    """A layer worker starts with SIGINT blocked and makes its OpenCL context under a hold: the hold's
    end must not open the worker to Ctrl-C (a KeyboardInterrupt traceback from the worker)."""
    res = subprocess.run([sys.executable, "-c", BLOCKED], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "True"


HOLD_TERM = """
import os, signal
from slicer.interrupts import Terminated, ctrl_c_held, end_on_termination

end_on_termination()                        # as a command's own process
steps = []
try:
    with ctrl_c_held():
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(200000):
            pass
        steps.append("block finished")
except Terminated:
    steps.append("terminated after")
print(" | ".join(steps))
"""


def test_a_hold_holds_sigterm_too_where_it_ends_the_command():
    """SIGTERM (``timeout``, systemd) ends a command as Ctrl-C does, so it waits for a hold's end as
    Ctrl-C does: else it cut pyopencl's set-up (or a pool's shutdown) in half all the same."""
    res = subprocess.run([sys.executable, "-c", HOLD_TERM], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "block finished | terminated after"


ONCE = """
import os, signal
from slicer.interrupts import ctrl_c_held, end_on_termination


def spin():                                 # Python would raise at any of these checks
    for _ in range(200000):
        pass


end_on_termination()
seen = []
try:
    os.kill(os.getpid(), signal.SIGTERM)
    spin()
except KeyboardInterrupt as exc:            # the command cleans up: every signal from now on is ignored
    seen.append(type(exc).__name__)
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        os.kill(os.getpid(), sig)
        spin()
    with ctrl_c_held():                     # (a hold in the cleanup, as a pool's shutdown)
        os.kill(os.getpid(), signal.SIGINT)
        spin()
    seen.append("the rest ignored")
print(" | ".join(seen), "|", signal.getsignal(signal.SIGINT) == signal.SIG_IGN)
"""


def test_the_first_signal_ends_the_command_and_the_next_ones_are_ignored():
    """Ctrl-C pressed again, or ``timeout``'s second SIGTERM (to the command, then to its process
    group), while the first one's cleanup runs: ignored, instead of a KeyboardInterrupt that cut the
    cleanup (a pool's manager thread left waiting at exit: a hang) or a traceback after the line."""
    res = subprocess.run([sys.executable, "-c", ONCE], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert res.stdout.strip() == "Terminated | the rest ignored | True"


LOST = """
import os, signal
from slicer.interrupts import end_on_termination

end_on_termination()


class Finalized:
    def __del__(self):                      # the KeyboardInterrupt raised here can only be printed
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(200000):
            pass


Finalized()
try:
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(200000):
        pass
    print("not raised")
except KeyboardInterrupt:
    print("raised")
"""


def test_a_ctrl_c_lost_in_a_finalizer_lets_the_next_one_through():
    """A first Ctrl-C whose KeyboardInterrupt Python could only print (it came in a ``__del__``) has
    not ended the command: the next one still does."""
    res = subprocess.run([sys.executable, "-c", LOST], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "raised" and "Exception ignored" in res.stderr


CLEANUP = """
import os, signal
from slicer.interrupts import ctrl_c_held

steps = []
try:
    try:
        raise KeyboardInterrupt
    finally:                                # cleaning up after a Ctrl-C, in a program of one's own
        with ctrl_c_held():
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(200000):
                pass
        steps.append("cleanup finished")
except KeyboardInterrupt as exc:
    steps.append(f"the first one out ({exc.__context__})")
print(" | ".join(steps))
"""


def test_a_ctrl_c_held_in_the_cleanup_of_one_is_dropped():
    """Where a hold ends in the cleanup after a Ctrl-C (no handler of the command's: Python's own),
    a Ctrl-C it held is not raised again: that one would cut the rest of the cleanup."""
    res = subprocess.run([sys.executable, "-c", CLEANUP], capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "cleanup finished | the first one out (None)"


# A real slice, in a session of its own, given a burst of signals: the first, then more over a
# quarter of a second (Ctrl-C pressed again and again; ``timeout``, which signals the command and
# then its process group).  Before the fix about every such burst ended in a traceback after the
# line, a process killed by the late signal (status -2 or -15: Python's handlers were gone), or a
# hang at exit.
FOAMSLICER = os.path.join(os.path.dirname(sys.executable), "foamslicer")
BURST = (0, 0.002, 0.005, 0.01, 0.02, 0.035, 0.06, 0.1, 0.15, 0.25)    # seconds after the first
LINES = {signal.SIGINT: "foamslicer: interrupted", signal.SIGTERM: "foamslicer: terminated (SIGTERM)"}


def _session(sid: int) -> dict[int, tuple[int, str]]:
    """The live processes of session sid (the command and all it started): {pid: (ppid, cmdline)}."""
    found = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{name}/cmdline") as fh:
                cmd = fh.read()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] not in "ZX":
            found[int(name)] = int(fields[1]), cmd
    return found


def _workers(pid: int) -> list[int]:
    """pid's layer workers: its children forked from it, or its fork server's children."""
    procs = _session(pid)
    own = procs.get(pid, (0, None))[1]
    servers = {p for p, (ppid, cmd) in procs.items() if ppid == pid and "multiprocessing.forkserver" in cmd}
    return [p for p, (ppid, cmd) in procs.items() if ppid in servers or (ppid == pid and cmd == own)]


def _interrupted_slice(model, folder, delay: float, signals: tuple, how: str) -> list[str]:
    """What went wrong with a slice given a burst of ``signals`` (cycled) ``delay`` seconds after its
    workers started: to the command (``main``), to its process group (``group``), or each to the
    command and then its group (``timeout``)."""
    folder.mkdir()
    out = folder / "part.gcode"
    out.write_text("previous\n")
    proc = subprocess.Popen([FOAMSLICER, "slice", str(model), "-o", str(out), "-q", "--threads", "2"], cwd=folder,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 60
    while not _workers(proc.pid) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(delay)
    if proc.poll() is not None:
        return [f"the slice ended before the signals: {proc.returncode}, {proc.stderr.read()!r}"]
    start = time.monotonic()
    for i, at in enumerate(BURST):
        while time.monotonic() < start + at:
            time.sleep(0.0005)
        sig = signals[i % len(signals)]
        try:
            if how in ("main", "timeout"):
                os.kill(proc.pid, sig)
            if how in ("group", "timeout"):
                os.killpg(proc.pid, sig)
        except ProcessLookupError:          # all of them gone
            break
    try:
        _, err = proc.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return ["still running 5 s after the last signal"]
    problems = []
    left = {p: cmd for p, (_, cmd) in _session(proc.pid).items()
            if "multiprocessing.forkserver" not in cmd and "resource_tracker" not in cmd}
    if left:                                # (the fork server and resource tracker leave with it)
        problems.append(f"left running as it exited: {left}")
    deadline = time.monotonic() + 5
    while _session(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.02)
    if _session(proc.pid):
        problems.append(f"still running 5 s after it exited: {_session(proc.pid)}")
    codes = {128 + s: LINES[s] for s in signals[:1]} if len(set(signals)) == 1 else \
        {128 + s: LINES[s] for s in signals}   # (mixed: a hold lets a SIGTERM in before a Ctrl-C it blocked)
    if proc.returncode not in codes or err != codes[proc.returncode] + "\n":
        problems.append(f"exit status {proc.returncode}, stderr {err[-1500:]!r}")
    if sorted(os.listdir(folder)) != ["part.gcode"] or out.read_text() != "previous\n":
        problems.append(f"the folder holds {sorted(os.listdir(folder))}, the output {out.read_text()[:40]!r}")
    return problems


@pytest.fixture(scope="module")
def tall_box(tmp_path_factory):
    from slicer import mesh

    path = tmp_path_factory.mktemp("model") / "box.stl"
    mesh.write_stl(str(path), mesh.box_mesh((40, 40, 120)))    # 600 layers: still planning seconds later
    return path


@pytest.mark.skipif(not os.path.exists(FOAMSLICER) or not os.path.isdir("/proc"), reason="the console script, /proc")
@pytest.mark.parametrize("signals, how", [
    ((signal.SIGINT,), "group"),            # Ctrl-C at a terminal, again and again
    ((signal.SIGINT,), "main"),
    ((signal.SIGTERM,), "timeout"),         # timeout -s TERM
    ((signal.SIGINT,), "timeout"),          # timeout -s INT
    ((signal.SIGINT, signal.SIGTERM), "group"),
], ids=["ctrl-c-group", "ctrl-c-main", "timeout-term", "timeout-int", "mixed-group"])
def test_signals_again_and_again_end_a_slice_in_one_line(tmp_path, tall_box, signals, how):
    """A burst of SIGINT/SIGTERM, to the slice alone or to its process group, as its workers start
    and as they plan layers: it ends within seconds with its one line and the first signal's exit
    status, no traceback, no worker left, no temporary file, the previous output as it was."""
    for n, delay in enumerate((0.0, 0.5)):
        problems = _interrupted_slice(tall_box, tmp_path / f"run{n}", delay, signals, how)
        assert not problems, f"signals {delay} s after the workers started: {problems}"
