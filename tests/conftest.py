"""Test configuration: in CI (CI=true) hypothesis runs derandomized, so a run is repeatable."""

import os
import signal

from hypothesis import settings

# The Ctrl-C tests send SIGINT to the processes they start, which inherit an ignored SIGINT (a shell
# ignores it for a command it runs in the background: `pytest &`); so here it is Python's again.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
