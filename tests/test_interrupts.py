"""Ctrl-C held back (slicer.interrupts): in a fresh interpreter, a real SIGINT."""

import subprocess
import sys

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
