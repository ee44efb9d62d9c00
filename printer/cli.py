"""The ``print`` and ``printer`` commands of the foamslicer CLI.

``slicer.cli`` calls :func:`add_commands` with its subparsers; each leaf
parser's ``func(args)`` returns the exit code.  ``python -m printer.cli``
runs the same commands on their own (:func:`main`).

- ``print FILE --port P [--baud B]``: stream a job with a progress bar;
  keys ``p`` pause, ``r`` resume, ``c`` cancel (safe end sequence), ``!``
  emergency stop; Ctrl-C cancels, a second Ctrl-C is an emergency stop;
  SIGTERM and SIGHUP cancel too.
- ``print --resume JOB``: go on with an interrupted job.
- ``printer ports`` / ``printer send CMD...`` / ``printer jobs`` /
  ``printer job ID``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

from slicer.errors import UserError

from .db import db_option, row_id
from .gcodeinfo import RESUME_HOME
from .joblog import JobLog
from .protocol import Config, Fatal, clean_command, renumbers
from .session import ConnectFailed, Session
from .transport import Transport, check_url, list_ports

__all__ = ["add_commands", "main"]


def _positive(cast, what: str):
    """An argparse type: ``cast(text)``, refused unless a finite number above 0
    (``nan`` and ``inf`` included)."""
    def parse(text: str):
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if v <= 0:
            raise argparse.ArgumentTypeError(f"{text!r} must be above 0")
        return v
    return parse


_positive_float = _positive(float, "a number")
_positive_int = _positive(int, "a whole number")


def _connection_options(p: argparse.ArgumentParser, port_required: bool) -> None:
    p.add_argument("--port", required=port_required,
                   help="serial device (/dev/ttyACM0, COM3) or pyserial URL (socket://host:port)")
    p.add_argument("--baud", type=_positive_int, default=None,
                   help="baud rate (default 115200)")
    p.add_argument("--timeout", type=_positive_float, default=5.0,
                   help="seconds without an answer before the host asks again (default 5); "
                        "the printer counts as lost after 3 such tries")
    p.add_argument("--connect-timeout", type=_positive_float, default=5.0,
                   help="seconds to wait for 'start' after opening the port (default 5)")
    p.add_argument("--no-reset", action="store_true",
                   help="do not pulse DTR to reset the board when opening the port")


def add_commands(subparsers) -> None:
    """Add ``print`` and ``printer`` to the main CLI's subparsers."""
    p = subparsers.add_parser("print", help="stream a G-code file to a Marlin printer over USB",
                              description="Stream a G-code file to a Marlin printer.")
    p.add_argument("file", nargs="?", help="G-code file (optional with --resume)")
    _connection_options(p, port_required=False)
    p.add_argument("--db", type=db_option, help="job log database (default $FOAMSLICER_DB or "
                               "$XDG_DATA_HOME/foamslicer/foamslicer.sqlite)")
    p.add_argument("--resume", type=row_id, metavar="JOB",
                   help="continue job JOB after the last line the printer confirmed")
    p.add_argument("--resume-home", choices=RESUME_HOME, default=None,
                   help="homing before a resume: none (position kept), xy (home X Y, "
                        "keep Z; default), all (G28: only if Z homes away from the bed)")
    p.add_argument("--window", type=_positive_int, default=None,
                   help="lines in flight (default: from the printer's buffer reports)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_print)

    pr = subparsers.add_parser("printer", help="serial ports, one-off commands, the job log")
    sub = pr.add_subparsers(dest="printer_command", metavar="{ports,send,jobs,job}")
    sub.required = True
    ps = sub.add_parser("ports", help="list serial ports")
    ps.set_defaults(func=cmd_ports)
    ss = sub.add_parser("send", help="send commands and print the printer's answers")
    ss.add_argument("commands", nargs="+", metavar="CMD", help='e.g. "M105"')
    _connection_options(ss, port_required=True)
    ss.set_defaults(func=cmd_send)
    js = sub.add_parser("jobs", help="list recent print jobs")
    js.add_argument("--db", type=db_option, help="job log database")
    js.add_argument("--limit", type=_positive_int, default=20)
    js.add_argument("--json", action="store_true", help="JSON lines instead of a table")
    js.set_defaults(func=cmd_jobs)
    j1 = sub.add_parser("job", help="show one print job")
    j1.add_argument("id", type=row_id)
    j1.add_argument("--db", type=db_option, help="job log database")
    j1.add_argument("--json", action="store_true", help="the row as one JSON object (times in epoch seconds)")
    j1.set_defaults(func=cmd_job)


def _config(args) -> Config:
    return Config(connect_timeout=args.connect_timeout, response_timeout=args.timeout,
                  window=getattr(args, "window", None))


# ------------------------------------------------------------------ print

def _fmt_s(s: float | None) -> str:
    if s is None:
        return "--"
    s = int(s)
    h, m = divmod(s // 60, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s % 60:02d}s"


def _render(p, out) -> None:
    width = 24
    fill = int(width * p.percent / 100)
    temps = " ".join(f"{k}:{a:.0f}/{t:.0f}" if t is not None else f"{k}:{a:.0f}"
                     for k, (a, t) in sorted(p.temperatures.items()))
    layer = f" layer {p.layer}/{p.layers}" if p.layers else ""
    line = (f"\r[{'#' * fill}{'.' * (width - fill)}] {p.percent:5.1f}% "
            f"{p.confirmed}/{p.total}{layer} ETA {_fmt_s(p.eta_s)} {temps} {p.state}")
    try:
        out.write(line[:160].ljust(100))
        out.flush()
    except (OSError, ValueError):
        pass                    # the terminal went away: the job goes on


class _Keys:
    """Keys from a terminal (cbreak mode) become job controls."""

    def __init__(self, controls):
        self.controls = controls
        self._old = None
        self._stop = threading.Event()

    def start(self) -> None:
        if not sys.stdin.isatty():
            return
        import termios
        import tty
        fd = sys.stdin.fileno()
        self._old = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        threading.Thread(target=self._run, args=(fd,), daemon=True).start()

    def _run(self, fd) -> None:
        import select
        while not self._stop.is_set():
            r, _, _ = select.select([fd], [], [], 0.2)
            if not r:
                continue
            ch = os.read(fd, 1).decode("latin-1", "replace").lower()
            {"p": self.controls.pause, "r": self.controls.resume,
             "c": self.controls.cancel, "!": self.controls.emergency_stop}.get(ch, lambda: None)()

    def stop(self) -> None:
        self._stop.set()
        if self._old is not None:
            import termios
            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._old)


def _no_port() -> UserError:
    return UserError("no printer port given; pass --port /dev/ttyACM0 ('foamslicer printer ports' lists them)")


def cmd_print(args) -> int:
    from .job import Controls, PrintJob
    if args.file and not os.path.isfile(args.file):
        if os.path.isdir(args.file):
            raise UserError(f"{args.file} is a folder, not a G-code file; name the .gcode file")
        if os.path.exists(args.file):
            raise UserError(f"{args.file} is not a regular file (a pipe or a device): the host reads the file "
                            "before it streams it (its lines counted, its hash kept for a resume); save it to a file")
        raise UserError(f"G-code file not found: {args.file}; check the path")
    # the command line is checked before the job log is opened, which creates the database: a refused
    # command writes nothing (a resume takes its port from the log, so only one without needs --port)
    if not args.port and args.resume is None:
        raise _no_port()
    if args.port:
        check_url(args.port)
    if args.resume is not None:
        path, existing = _existing_log(args)
        if existing is None:
            raise UserError(f"no print job {args.resume} in {path} (there is no job log there); "
                            "list jobs with 'foamslicer printer jobs'")
        existing.close()
    log = JobLog(args.db)
    try:
        port, baud = args.port, args.baud
        if args.resume is not None:
            prev = log.get(args.resume)
            port = port or prev["port"]
            baud = baud or prev["baud"]
        if not port:
            raise _no_port()
        controls = Controls()
        show = not args.no_progress and sys.stderr.isatty()
        err = sys.stderr

        def message(text):
            try:
                if show:
                    err.write("\r" + " " * 100 + "\r")
                err.write(text + "\n")
                err.flush()
            except (OSError, ValueError):
                pass            # the terminal went away (SIGHUP): the job log still tells

        job = PrintJob(args.file, port, baud or 115200, log=log, config=_config(args),
                       resume_of=args.resume, resume_home=args.resume_home,
                       controls=controls, on_message=message,
                       on_progress=(lambda p: _render(p, err)) if show else None,
                       dtr_reset=not args.no_reset)
        support = job.info.header.get("needs_support", "no")
        if support != "no":
            message(f"warning: {job.file}: its part needs support in {support}, and foamslicer printed none "
                    "there; watch the print when it gets there")
        interrupts = [0]

        def on_sigint(signum, frame):
            interrupts[0] += 1
            if interrupts[0] == 1:
                controls.cancel("Ctrl-C")
            else:
                controls.emergency_stop()

        def on_sigterm(signum, frame):
            # systemd stop, kill, a closed terminal: a cancel, logged as what it was
            controls.cancel(signal.Signals(signum).name)

        keys = _Keys(controls)
        old = {}
        if threading.current_thread() is threading.main_thread():
            old[signal.SIGINT] = signal.signal(signal.SIGINT, on_sigint)
            for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
                if sig is not None:
                    old[sig] = signal.signal(sig, on_sigterm)
        keys.start()
        if sys.stdin.isatty():
            message("keys: p pause, r resume, c cancel, ! emergency stop")
        try:
            result = job.run()
        finally:
            keys.stop()
            for sig, handler in old.items():
                signal.signal(sig, handler)
        if show:
            err.write("\n")
        print(json.dumps({"job": result.job_id, "outcome": result.outcome,
                          "message": result.message, "confirmed": result.confirmed,
                          "last_line": result.last_line}))
        return 0 if result.outcome == "done" else 1
    finally:
        log.close()


# ---------------------------------------------------------------- printer

def cmd_ports(args) -> int:
    ports = list_ports()
    if not ports:
        print("no serial ports found")
    for dev, desc, hwid in ports:
        print(f"{dev}\t{desc}\t{hwid}")
    return 0


def _send_commands(raw: list[str]) -> list[str]:
    """The commands of ``printer send`` as they go on the wire (``clean_command``, as ``print``
    cleans a file's lines: a ``; comment`` would cut the checksum off, Marlin reading a comment to
    the end of the line); a blank one, or one that is only a comment, or one too long for Marlin's
    ``MAX_CMD_SIZE`` (in bytes, UTF-8), is a UserError; so is an ``M110``, or a command holding
    one (``protocol.renumbers``: ``M117 M110``), which would renumber the lines under the host
    (which numbers them itself, as ``print`` skips a file's)."""
    from .job import refuse_long_commands
    commands = [clean_command(c) for c in raw]
    for i, (c, cmd) in enumerate(zip(raw, commands), 1):
        if not cmd:
            raise UserError(f"nothing to send: command {i} ({c!r}) is blank or only a comment"
                            if len(raw) > 1 else f"nothing to send: {c!r} is blank or only a comment")
        if re.match(r"M0*110(?!\d)", cmd, re.IGNORECASE) or renumbers(cmd):
            raise UserError(f"command {i} ({c!r}): M110 sets the line number, which the host keeps "
                            "itself (it sends N0 M110 N0 when it connects); nothing was sent")
    # M110, M115, M155, then these; print's check, which counts bytes ("M117 Düse" is 10)
    refuse_long_commands([(f"command {i}", cmd) for i, cmd in enumerate(commands, 1)],
                         3 + len(commands))
    return commands


def cmd_send(args) -> int:
    commands = _send_commands(args.commands)
    session = Session(Transport(args.port, args.baud or 115200, dtr_reset=not args.no_reset),
                      _config(args))
    try:
        session.keep_lines = True
        try:
            session.connect()
        except ConnectFailed as e:
            print(f"printer: {e.message}", file=sys.stderr)
            return 1
        while not session.protocol.idle:            # the host's own lines (M155) answered first
            for ev in session.step(0.05):
                if isinstance(ev, Fatal):
                    print(f"printer: {ev.message}", file=sys.stderr)
                    return 1
        session.received.clear()
        for raw, cmd in zip(args.commands, commands):
            session.protocol.send(cmd, ("send", raw))
        # Marlin sends a command's output, then its ok; a firmware that acknowledges first
        # (OctoPrint's okBeforeCommandOutput) sends the last command's output after the last ok:
        # read on until the printer has been quiet for output_grace (a response timeout at most)
        grace, quiet_from, idle_from = session.protocol.config.output_grace, None, None
        while True:
            events = session.step(0.05)
            for line in session.received:
                print(line)
            for ev in events:
                if isinstance(ev, Fatal):
                    print(f"printer: {ev.message}", file=sys.stderr)
                    return 1
            now = session.clock()
            if not session.protocol.idle:
                quiet_from = idle_from = None
            elif quiet_from is None or session.received:
                quiet_from, idle_from = now, idle_from or now
            elif (now - quiet_from >= grace
                  or now - idle_from >= session.protocol.config.response_timeout):
                return 0
            session.received.clear()
    finally:
        session.close()


_COLUMNS = ("id", "outcome", "started", "lines", "resends", "errors", "printer", "file")


def _row_view(r: dict) -> dict:
    return {"id": r["id"], "outcome": r["outcome"],
            "started": time.strftime("%Y-%m-%d %H:%M", time.localtime(r["started_at"])),
            "lines": f"{r['lines_confirmed']}/{r['lines_total']}",
            "resends": r["resends"], "errors": r["errors"],
            "printer": r["printer"] or "-", "file": os.path.basename(r["file_path"])}


def _existing_log(args) -> tuple[Path, JobLog | None]:
    """The path of the job log of ``--db`` (or the default), and the log, None where there is none
    yet: the commands that only read it create neither the database nor its folders."""
    from . import db

    path = db.default_db_path() if args.db is None else Path(args.db)
    return path, (JobLog(path) if path.exists() else None)


def cmd_jobs(args) -> int:
    path, log = _existing_log(args)
    if log is None:
        if not args.json:
            print(f"no print jobs yet (no job log at {path})")
        return 0
    with log:
        rows = log.recent(args.limit)
    if args.json:
        for r in rows:
            print(json.dumps(r))
        return 0
    if not rows:
        print(f"no print jobs in {log.path}")
        return 0
    views = [_row_view(r) for r in rows]
    widths = {c: max(len(c), *(len(str(v[c])) for v in views)) for c in _COLUMNS}
    print("  ".join(c.ljust(widths[c]) for c in _COLUMNS))
    for v in views:
        print("  ".join(str(v[c]).ljust(widths[c]) for c in _COLUMNS))
    return 0


def cmd_job(args) -> int:
    """One job's row, a field a line; its start and end as local times, and how long it ran."""
    from slicer.durations import format_duration

    path, log = _existing_log(args)
    if log is None:
        raise UserError(f"no print job {args.id}: no print jobs yet (no job log at {path})")
    with log:
        row = log.get(args.id)
    if args.json:
        print(json.dumps(row))
        return 0
    for k, v in row.items():
        if k in ("started_at", "ended_at") and v is not None:
            v = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(v))
        print(f"{k}: {v}")
        if k == "ended_at" and row["ended_at"] is not None and row["started_at"] is not None:
            print(f"duration: {format_duration(row['ended_at'] - row['started_at'])}")
    return 0


# ------------------------------------------------------------------- main

def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="foamslicer", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command")
    subparsers.required = True
    add_commands(subparsers)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UserError as e:
        print(f"foamslicer: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:                # a path no file can have, as slicer.cli.main maps it
        from slicer.files import name_too_long

        too_long = name_too_long(e)
        if too_long is None:
            raise
        print(f"foamslicer: error: {too_long}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
