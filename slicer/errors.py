"""Project errors: a user's mistake raises :class:`UserError`.

The CLI catches it, prints its one-line message and exits with code 2
(DESIGN.md, "Errors"). Messages name the input and the fix.
"""


class UserError(Exception):
    """A mistake in the user's input: printed as one line, exit code 2."""

    exit_code = 2


class WorkerLost(UserError):
    """A worker process died under us (killed, out of memory): not the input's fault, so exit code 1,
    but still one line that says what to try."""

    exit_code = 1


class OutputFailed(UserError):
    """Writing an output failed for want of room (disk full, quota): not the input's fault, so exit
    code 1; one line, and no partial file."""

    exit_code = 1


class EnvironmentFailed(UserError):
    """What this machine lacks stops the command (a folder for the OpenCL driver's files, a resource
    limit large enough for the driver or the workers): not the input's fault, so exit code 1; one
    line that says what to change."""

    exit_code = 1
