"""A print job: stream one G-code file, with progress, controls and a log row.

:class:`PrintJob` reads the file (:mod:`printer.gcodeinfo`), opens a
:class:`printer.session.Session`, feeds the protocol a few commands ahead of
the window, follows pause / resume / cancel / emergency stop from the user
(:class:`Controls`) and from the printer (``//action:``), and keeps the job
row and transcript (:mod:`printer.joblog`) up to date.  A resumed job
(``resume_of``) restarts after the last line the printer confirmed, behind
a preamble that re-heats, re-homes as told and restores position and E.
"""

from __future__ import annotations

import copy
import hashlib
import os
import queue
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from slicer.errors import UserError

from . import db
from .eta import Eta
from .gcodeinfo import (
    RESUME_HOME,
    iter_commands,
    open_gcode,
    read_info,
    resume_preamble,
    resume_warnings,
    state_at,
)
from .joblog import JobLog, Transcript
from .protocol import (
    MAX_CMD_SIZE,
    Config,
    Confirmed,
    Connected,
    Fatal,
    HostAction,
    Notice,
    Temperatures,
    clean_command,
    max_command_length,
    renumbers,
)
from .session import Session
from .transport import Transport

__all__ = ["END_SEQUENCE", "Controls", "JobResult", "PrintJob", "Progress", "command_bytes",
           "refuse_long_commands", "refuse_renumbering"]

#: what a cancel sends: heaters off, fan off, lift, park, motors off
END_SEQUENCE = ["M104 S0", "M140 S0", "M107", "G91", "G1 Z5 F600", "G90",
                "G28 X Y", "M84"]


def command_bytes(cmd: str) -> int:
    """The bytes ``cmd`` takes on the wire: UTF-8, and a file's bytes that are not UTF-8 as they
    are (``protocol.format_line``, which Marlin's ``MAX_CMD_SIZE`` counts), not its characters."""
    return len(cmd.encode("utf-8", "surrogateescape"))


def refuse_long_commands(commands, last_n: int, max_cmd_size: int = MAX_CMD_SIZE) -> None:
    """A :class:`UserError` naming the first of ``(where, command)`` too long
    to go out as a numbered line up to ``last_n`` (Marlin's ``MAX_CMD_SIZE``
    bytes: it would cut the line, checksum and all, and refuse it for ever).
    ``print`` and ``printer send`` both check with it."""
    limit = max_command_length(last_n, max_cmd_size)
    long = [(where, cmd) for where, cmd in commands if command_bytes(cmd) > limit]
    if long:
        where, cmd = long[0]
        size = command_bytes(cmd)
        size = (f"{size} characters" if size == len(cmd) else
                f"{size} bytes in UTF-8 ({len(cmd)} characters)")
        more = f" (and {len(long) - 1} more)" if len(long) > 1 else ""
        raise UserError(f"{where}: the command {cmd[:24]!r}... is {size}{more}; "
                        f"with its line number and checksum a line for Marlin holds at most "
                        f"{max_cmd_size - 1} bytes (MAX_CMD_SIZE {max_cmd_size}), so at most {limit} "
                        "for the command: shorten it")


def _skipped_m110(cmd: str) -> bool:
    """A file's own ``M110``: the job skips it (the host numbers the lines itself)."""
    return cmd.upper().startswith("M110")


def refuse_renumbering(commands) -> None:
    """A :class:`UserError` naming the first of ``(where, command)`` that holds ``M110`` past its
    start (``M117 type M110 N1``): Marlin renumbers on it (:func:`printer.protocol.renumbers`),
    which would make it run lines again, and only a command that is an ``M110`` is skipped."""
    bad = [(where, cmd) for where, cmd in commands if renumbers(cmd) and not _skipped_m110(cmd)]
    if bad:
        where, cmd = bad[0]
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise UserError(f"{where}: the command {cmd[:40]!r} holds 'M110'{more}, on which Marlin "
                        "sets its line number mid-job: reword it")


def _path_key(path) -> tuple | None:
    """What tells a file changed, cheaply: device, inode, size, modification time (None: no file)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


class _Reader:
    """The job's one handle on its file, open from before the port opens to the end.

    A file replaced by another (a slicer's export renamed over it) keeps its old content under this
    handle: the job prints what it hashed.  A file rewritten in place (truncated, written again) is
    told by its size or modification time (:meth:`changed`, after each batch is read and before any
    of it is sent), and at the end by its SHA-256 and command count (:meth:`end_check`)."""

    def __init__(self, path: str, info, key: tuple | None):
        self.path, self.info = path, info
        self.f = open_gcode(path)
        self._again = open_gcode(path)     # a second handle on the same file, to hash it again
        st = os.fstat(self.f.fileno())
        self.key = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        st2 = os.fstat(self._again.fileno())
        if (key is not None and self.key != key) or (st2.st_dev, st2.st_ino) != self.key[:2]:
            self.close()
            raise UserError(f"{path} changed since it was read (a new size or modification time): "
                            "start the print again once it is written")
        self._it = None
        self.eof = False
        self.commands = 0            # commands read, from the file's start
        self.last_command_line = 0   # the file line of the last one
        self._hash = hashlib.sha256()

    def close(self) -> None:
        self.f.close()
        self._again.close()

    def _sha256_again(self) -> str:
        """The file's SHA-256 as ``read_info`` takes it, read now through the second handle."""
        h = hashlib.sha256()
        self._again.seek(0)
        for raw in self._again:
            h.update(raw.encode("utf-8", "surrogateescape"))
        return h.hexdigest()

    def scan(self, after_line: int = 0):
        """``(file line, command)`` after ``after_line``, read from this handle (before streaming)."""
        self.f.seek(0)
        for no, raw in enumerate(self.f, start=1):
            if no > after_line:
                cmd = clean_command(raw)
                if cmd:
                    yield no, cmd

    def start(self, after_line: int) -> None:
        """Stream from the file's start (every line hashed, as ``read_info`` does), yielding the
        commands after ``after_line``."""
        def gen():
            self.f.seek(0)
            for no, raw in enumerate(self.f, start=1):
                self._hash.update(raw.encode("utf-8", "surrogateescape"))
                cmd = clean_command(raw)
                if cmd:
                    self.commands += 1
                    self.last_command_line = no
                    if no > after_line:
                        yield no, cmd
        self._it = gen()

    def take(self, k: int) -> list[tuple[int, str]]:
        """Up to ``k`` more commands; :attr:`eof` once there are no more."""
        out = []
        while len(out) < k and not self.eof:
            try:
                out.append(next(self._it))
            except StopIteration:
                self.eof = True
        return out

    def changed(self) -> str | None:
        """Why the file changed since it was read (None: it did not)."""
        st = os.fstat(self.f.fileno())
        key = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        if key == self.key:
            return None
        if st.st_size != self.key[2]:
            return f"it is {st.st_size} bytes now, {self.key[2]} when the job began"
        # the same size and a new time: touched, or new content of the same length
        try:
            same = self._sha256_again() == self.info.sha256
        except OSError:
            same = False
        if same:
            self.key = key
            return None
        return "it has a new modification time and new content"

    def end_check(self) -> str | None:
        """At the end of the file: why what was read is not the file the job began with (None: it is)."""
        if self._hash.hexdigest() != self.info.sha256:
            return (f"its SHA-256 at the end differs from the one it had when the job began "
                    f"({self.commands} commands read, {self.info.commands} then)")
        if self.commands != self.info.commands:
            return f"{self.commands} commands read, {self.info.commands} when the job began"
        return None


@dataclass(frozen=True)
class _End:
    """The tag of line ``i`` of the end sequence: its confirmation goes in the transcript."""
    i: int


#: the transcript's note of each end-sequence line the printer confirmed (a resume replays them)
END_NOTE = "end sequence confirmed: "


class Controls:
    """Thread-safe requests to a running job (from a terminal, a signal...)."""

    def __init__(self):
        self._q: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.urgent = None        # set by a running job: writes M112 to the port now
        self.cancelled_by = "the user"   # who asked for the last cancel, for the log

    def pause(self):
        self._q.put("pause")

    def resume(self):
        self._q.put("resume")

    def cancel(self, by: str = "the user"):
        """Cancel the job; ``by`` (``the user``, ``SIGTERM``...) goes in its log."""
        self.cancelled_by = by
        self._q.put("cancel")

    def emergency_stop(self):
        """M112 goes to the port from the caller's thread at once, then the
        job loop ends the job."""
        urgent = self.urgent
        if urgent is not None:
            try:
                urgent()
            except Exception:
                pass                 # the job loop sends it again in any case
        self._q.put("estop")

    def take(self) -> list[str]:
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out


@dataclass
class Progress:
    """What a progress bar shows."""
    job_id: int
    state: str                 # connecting, printing, paused, waiting for user, cancelling, finished
    confirmed: int             # commands of the file confirmed (all sessions)
    total: int
    file_line: int
    layer: int
    layers: int
    elapsed_s: float
    eta_s: float | None
    temperatures: dict = field(default_factory=dict)
    resends: int = 0
    printed: float | None = None   # share of the file's estimated printing time done (printer.eta)

    @property
    def percent(self) -> float:
        """Percent done: of the estimated printing time where known, else of the commands."""
        if self.printed is not None:
            return 100.0 * self.printed
        return 100.0 * self.confirmed / self.total if self.total else 100.0


@dataclass
class JobResult:
    job_id: int
    outcome: str
    message: str
    confirmed: int
    last_line: int


_FATAL_OUTCOME = {"halted": "halted", "reset": "reset", "lost": "lost", "emergency": "emergency"}


class PrintJob:
    """Stream ``file`` to ``port``; :meth:`run` returns a :class:`JobResult`."""

    #: seconds a job's last write to its log (its outcome) is tried for, another program holding the
    #: database's write lock; the job's writes while it prints wait :attr:`progress_lock_wait` at most
    final_write_s = 60.0
    progress_lock_wait = 0.05

    def __init__(self, file: str | None, port: str, baud: int = 115200, *,
                 log: JobLog, config: Config | None = None,
                 resume_of: int | None = None, resume_home: str | None = None,
                 controls: Controls | None = None,
                 on_progress: Callable[[Progress], None] | None = None,
                 on_message: Callable[[str], None] | None = None,
                 end_sequence: list[str] | None = None,
                 dtr_reset: bool = True, progress_interval: float = 0.25,
                 clock: Callable[[], float] = time.monotonic):
        self.log = log
        self.port = port
        self.baud = baud
        self.config = config or Config()
        self.controls = controls or Controls()
        self.on_progress = on_progress
        self.on_message = on_message or (lambda s: None)
        self.end_sequence = list(END_SEQUENCE if end_sequence is None else end_sequence)
        self.dtr_reset = dtr_reset
        self.progress_interval = progress_interval
        self.clock = clock
        self.resume_of = resume_of
        self.preamble: list[str] = []
        self.start_line = 0
        self.confirmed_before = 0
        self.resume_home = resume_home
        self._confirmed = 0
        self._last_line = 0
        self._prev = None
        self._prev_end: list[str] = []     # the old job's end-sequence lines that ran
        self._cancelled_by = "the user"
        self._reader: _Reader | None = None
        self._transcript: Transcript | None = None
        self._printer: str | None = None   # MACHINE_TYPE of the printer this job talks to
        self._stop_why: str | None = None  # the job stopped itself (its file changed)
        self._end_queued = False
        self._urgent_sent = False           # Controls.urgent wrote M112 (from another thread)
        self._db_pending: dict[str, Callable[[], None]] = {}
        self._db_failing = False
        if resume_of is not None:
            prev = self._prev = log.get(resume_of)
            if prev["outcome"] == "done":
                raise UserError(f"job {resume_of} finished already; nothing to resume")
            self._refuse_resumed(resume_of)
            file = file or prev["file_path"]
            key = _path_key(file)
            self.info = read_info(file)
            if self.info.sha256 != prev["file_sha256"]:
                raise UserError(f"{file} changed since job {resume_of} began "
                                "(its SHA-256 differs); resume needs the same file")
            old_transcript = Path(prev["transcript"] or log.transcript_path(resume_of))
            last = max(prev["last_line"], prev["start_line"],
                       Transcript.last_confirmed(old_transcript))
            self.start_line = last
            home = resume_home or self.info.header.get("resume_home", "xy")
            if home not in RESUME_HOME:
                raise UserError(f"unknown resume homing {home!r}; use --resume-home "
                                f"{'|'.join(RESUME_HOME)}")
            self.resume_home = home
            self._prev_end = self._end_sequence_ran(prev, old_transcript)
            st = state_at(file, last)
            self.preamble = (self._after_end_sequence(st, self._prev_end, home, resume_of) if self._prev_end
                             else resume_preamble(st, home))
            for warning in resume_warnings(st):
                self.on_message(f"warning: {warning}")
            self.confirmed_before = sum(1 for no, _ in iter_commands(file) if no <= last)
        else:
            if not file:
                raise UserError("no G-code file given; name FILE.gcode or pass --resume JOB")
            key = _path_key(file)
            self.info = read_info(file)
        self.file = file
        if self.info.commands == 0:
            raise UserError(f"{file}: no G-code commands in it (only comments or blank lines); "
                            "is it the file you meant?")
        # the highest line number this job can use: handshake, M155, preamble, file, M400, end
        last_n = 3 + len(self.preamble) + self.info.commands + 1 + len(self.end_sequence)
        if self.info.longest > max_command_length(last_n, self.config.max_cmd_size):
            refuse_long_commands(((f"{file} line {no}", cmd) for no, cmd in
                                  iter_commands(file, after_line=self.start_line)),
                                 last_n, self.config.max_cmd_size)
        refuse_renumbering((f"{file} line {no}", cmd) for no, cmd in
                           iter_commands(file, after_line=self.start_line))
        self.eta = Eta.for_file(self.info, self.start_line)
        # what was read above (hash, count, resume state) is the file's as long as it is unchanged
        self._file_key = _path_key(file)
        if key is None or key != self._file_key:
            raise UserError(f"{file} changed while it was being read (a new size or modification "
                            "time): start the print again once it is written")

    def _refuse_resumed(self, job_id: int) -> None:
        """A :class:`UserError` if a later job resumed ``job_id`` already: its
        lines from there on are that job's (and the resumes of it) to go on."""
        later = self.log.resumed_by(job_id)
        if later is None:
            return
        last = later
        while (nxt := self.log.resumed_by(last["id"])) is not None:
            last = nxt
        by = f"job {later['id']}" + (f" (then job {last['id']})" if last is not later else "")
        if last["outcome"] == "done":
            raise UserError(f"job {job_id} was resumed by {by}, which finished it; "
                            "nothing to resume")
        raise UserError(f"job {job_id} was resumed already by {by}, {last['outcome']} by the log; "
                        f"continue with: foamslicer print --resume {last['id']}")

    @staticmethod
    def _end_sequence_ran(prev: dict, transcript: Path) -> list[str]:
        """The end-sequence lines the printer confirmed for job ``prev`` (a cancel's, or one that
        stopped itself), in order: from its transcript, or, for a log from before those notes, the
        whole default end sequence where the row says it was sent."""
        ran = Transcript.notes(transcript, END_NOTE)
        if not ran and prev["outcome"] == "cancelled" and "end sequence sent" in (prev["message"] or ""):
            ran = list(END_SEQUENCE)
        return ran

    def _after_end_sequence(self, st, ran: list[str], home: str, job_id: int) -> list[str]:
        """The resume preamble of a job whose end sequence ran: the nozzle is where that left it
        (the default lifts Z 5 mm), the motors may be off (``M84``).  ``xy`` declares the lifted
        height (``G92 Z``), not the one the file had; ``all`` homes anyway; ``none``, which trusts
        a position the motors kept, is refused after ``M84``/``M18``."""
        after = copy.deepcopy(st)           # the end sequence's lines replayed on the state it ran from
        for cmd in ran:
            after.apply(cmd)
        z_after = after.z
        if home == "none" and any(c.split()[0].upper() in ("M84", "M18") for c in ran if c.split()):
            raise UserError(f"job {job_id} ended with its end sequence, which turned the motors off "
                            "(M84): its position cannot be trusted; resume with --resume-home xy "
                            "(or all, if Z homes away from the bed)")
        return resume_preamble(st, home, now_z=z_after)

    # ------------------------------------------------------------------ run

    def run(self) -> JobResult:
        info = self.info
        reader = self._reader = _Reader(self.file, info, self._file_key)   # changed: UserError
        try:
            transport = Transport(self.port, self.baud, dtr_reset=self.dtr_reset)
            transport.open()                      # a bad port raises UserError: no row
        except BaseException:
            reader.close()
            raise
        try:
            job_id = self.log.start(file_path=str(Path(self.file).resolve()),
                                    file_sha256=info.sha256, port=self.port, baud=self.baud,
                                    lines_total=info.commands, foam=info.header,
                                    start_line=self.start_line, resume_of=self.resume_of)
        except sqlite3.Error as e:
            reader.close()
            transport.close()
            raise UserError(f"cannot write the job log {self.log.path} ({e}); nothing was sent: "
                            "try again, or pass another --db PATH") from None
        except BaseException:
            reader.close()
            transport.close()
            raise
        self.job_id = job_id
        transcript = self._transcript = Transcript(self.log.transcript_path(job_id))
        transcript.note(f"job {job_id}: {self.file} sha256 {info.sha256} "
                        f"{info.commands} commands, start after line {self.start_line}")
        session = Session(transport, self.config, transcript=transcript, clock=self.clock)
        def urgent():
            transport.write(b"M112\n")
            self._urgent_sent = True          # the job loop puts it in the transcript

        self.controls.urgent = urgent
        self._set_lock_wait(self.progress_lock_wait)
        try:
            session.protocol.open(self.clock(), ask_position=self.resume_of is not None)
            return self._loop(session, transcript, job_id)
        except Exception as e:
            msg = f"host error: {type(e).__name__}: {e}"
            msg += "; " + self._end_after_host_error(session, transcript)
            self._finish(session, job_id, "failed", msg)
            raise
        except BaseException as e:
            self._finish(session, job_id, "failed", f"host error: {type(e).__name__}: {e}")
            raise
        finally:
            self.controls.urgent = None
            self._set_lock_wait(db.LOCK_WAIT_S)
            transcript.close()
            session.close()
            reader.close()

    def _loop(self, session: Session, transcript: Transcript, job_id: int) -> JobResult:
        proto, clock = session.protocol, self.clock
        reader = self._reader
        streaming = False
        ordinal = self.confirmed_before    # commands of the file up to the one sent (M110s too)
        streamed = 0                       # lines of the file this job sent: the first one's N is first_n
        first_n_saved = False
        self._last_line = self.start_line
        self._confirmed = self.confirmed_before
        state = "connecting"
        paused = False
        waiting = None                     # what the printer waits for the user for (a prompt)
        eof = False
        t0 = clock()
        last_progress = last_db = 0.0
        noted = self._last_line
        temps: dict = {}

        while True:
            now = clock()
            # ---- requests from the user
            for req in self.controls.take():
                if req == "estop":
                    if self._urgent_sent:
                        transcript.note("M112 written to the port at once by the emergency stop")
                        transcript.sent(b"M112\n")
                    session.keep_lines = True       # the printer's answer may come in the next step
                    proto.emergency_stop()
                    session.flush_output()
                elif req == "pause" and state == "printing":
                    paused = True
                    transcript.note("paused by the user")
                elif req == "resume" and paused:
                    paused = False
                    transcript.note("resumed by the user")
                elif req == "cancel" and state in ("printing", "connecting"):
                    state = self._cancel(session, transcript, state, self.controls.cancelled_by)
            if state == "cancelled":
                return self._finish(session, job_id, "cancelled", self._cancelled_connecting())
            proto.hold = paused and state == "printing"
            # ---- feed the protocol a little ahead of the window, from the file the job hashed
            if state == "printing" and not paused and not eof:
                if not streaming:
                    reader.start(after_line=self.start_line)
                    streaming = True
                depth = 2 * proto.window + 2
                while proto.pending < depth and not eof:
                    batch = reader.take(depth - proto.pending)
                    # before any line of the batch goes out: is it still the file that was hashed?
                    why = reader.changed()
                    if why is None and reader.eof:
                        why = reader.end_check()
                    if why is not None:
                        state = self._stop_changed(session, transcript, why, at_end=reader.eof)
                        break
                    for line_no, cmd in batch:
                        ordinal += 1
                        if _skipped_m110(cmd):
                            transcript.note(f"skipped line {line_no}: M110 would renumber mid-job")
                            continue
                        proto.send(cmd, (ordinal, line_no, streamed))
                        streamed += 1
                    if reader.eof:
                        eof = True
                        proto.send("M400")       # the last ok comes after the last move
            # ---- move bytes, handle what came back
            events = session.step(0.02 if proto.in_flight or proto.pending else 0.1)
            for ev in events:
                if isinstance(ev, Confirmed):
                    waiting = None                  # the printer went on
                    if isinstance(ev.tag, _End):
                        transcript.note(END_NOTE + self.end_sequence[ev.tag.i])
                    elif not first_n_saved and isinstance(ev.tag, tuple):
                        first_n_saved = True
                        first_n = ev.n - ev.tag[2]      # the line number of this job's first line
                        self._db_write("first_n", lambda n=first_n: self.log.set_first_n(job_id, n))
                elif isinstance(ev, Connected):
                    fw = ev.firmware
                    self._printer = fw.get("MACHINE_TYPE")
                    self._db_write("connected", lambda fw=fw, caps=ev.capabilities: self.log.connected(
                        job_id, printer=fw.get("MACHINE_TYPE"), firmware=fw.get("FIRMWARE_NAME"),
                        capabilities=caps))
                    transcript.note(f"connected: {fw.get('FIRMWARE_NAME', '?')}, "
                                    f"window {ev.window}")
                    self.on_message(f"connected to {fw.get('FIRMWARE_NAME') or 'printer'}"
                                    f" ({fw.get('MACHINE_TYPE') or 'unknown machine'}),"
                                    f" {ev.window} line(s) in flight")
                    if state == "connecting":
                        state = "printing"
                        if ev.printer_last_n is not None and self._reattach(ev.printer_last_n,
                                                                            transcript):
                            ordinal = self.confirmed_before
                            self._last_line = noted = self.start_line
                            self._confirmed = self.confirmed_before
                        for cmd in self.preamble:
                            proto.send(cmd)
                elif isinstance(ev, Temperatures):
                    temps = ev.values
                elif isinstance(ev, HostAction):
                    transcript.note(f"host action: {ev.name} {ev.args}")
                    if ev.name == "prompt_begin":
                        waiting = ev.args or "a prompt"
                        self.on_message(f"the printer waits: {waiting}; press its button to go on")
                    elif ev.name == "notification" and ev.args:
                        self.on_message(f"printer: {ev.args}")
                    elif ev.name in ("pause", "paused") and state == "printing":
                        paused = True
                        self.on_message("paused by the printer")
                    elif ev.name in ("resume", "resumed") and paused:
                        paused = False
                        waiting = None
                        self.on_message("resumed by the printer")
                    elif ev.name == "cancel" and state in ("printing", "connecting"):
                        state = self._cancel(session, transcript, state, "the printer")
                elif isinstance(ev, Notice):
                    transcript.note(f"{ev.kind}: {ev.message}")
                elif isinstance(ev, Fatal):
                    ended = None
                    if ev.kind in ("too_long", "refused"):
                        # the printer is fine and took the lines before it: their oks come, then
                        # the end sequence (heaters off), as after a host error
                        self._drain(session)
                        self._take_confirmed(proto)
                        ended = self._end_after_host_error(session, transcript)
                    self._take_confirmed(proto)
                    outcome = _FATAL_OUTCOME.get(ev.kind, "failed")
                    msg = ev.message if ended is None else f"{ev.message}; {ended}"
                    if isinstance(ev.tag, tuple):
                        msg = f"file line {ev.tag[1]}: {msg}"
                    if state == "connecting":
                        # nothing of the file went out: a resume has nothing to go on from
                        msg += f" (port {self.port}, {self.baud} baud); no line of the file was sent"
                        if self.resume_of is not None:
                            msg += f"; continue with: foamslicer print --resume {job_id}"
                    elif outcome in ("reset", "lost"):
                        msg += (f"; stopped after file line {self._last_line}; "
                                f"continue with: foamslicer print --resume {job_id}")
                    if outcome == "emergency":
                        msg += "; " + self._await_halt(session)
                    transcript.note(f"fatal: {msg}")
                    return self._finish(session, job_id, outcome, msg)
            if waiting is None and proto.busy and proto.busy_why.startswith("paused for"):
                # Marlin's M0/M1/M600 without host prompts: ``busy: paused for user``
                waiting = proto.busy_why
                self.on_message(f"the printer waits: {waiting}; press its button to go on")
            # ---- confirmed progress
            self._take_confirmed(proto)
            if self._last_line != noted:
                transcript.note(f"confirmed {self._last_line}")
                transcript.flush()
                noted = self._last_line
            now = clock()
            self.eta.busy(now, proto.busy)
            if now - last_db >= 1.0:
                last_db = now
                self._db_retry()
                # a progress write that fails is skipped (the transcript has the confirmations)
                self._db_write(None, lambda: self.log.progress(
                    job_id, lines_confirmed=self._confirmed, last_line=self._last_line,
                    resends=proto.resends, errors=proto.errors, timeouts=proto.timeouts))
            if self.on_progress and now - last_progress >= self.progress_interval:
                last_progress = now
                shown = ("waiting for user" if waiting and state == "printing" else
                         "paused" if paused else state)
                self.on_progress(self._progress(job_id, shown, now - t0, temps, proto))
            # ---- the end
            if state == "cancelled":
                return self._finish(session, job_id, "cancelled", self._cancelled_connecting())
            if proto.idle and state == "printing" and eof:
                # every line sent is confirmed: the file's commands, skipped M110s included
                self._confirmed, self._last_line = ordinal, max(self._last_line,
                                                                reader.last_command_line)
                if self._confirmed != self.info.commands:
                    return self._finish(session, job_id, "failed",
                                        f"only {self._confirmed} of the file's {self.info.commands} "
                                        "commands were confirmed")
                return self._finish(session, job_id, "done", "all lines confirmed")
            if proto.idle and state == "cancelling":
                if self._stop_why is not None:
                    return self._finish(session, job_id, "failed",
                                        self._stop_why.replace("{line}", str(self._last_line)))
                return self._finish(session, job_id, "cancelled",
                                    f"cancelled by {self._cancelled_by} after file line "
                                    f"{self._last_line}; end sequence sent")

    # ------------------------------------------------------------ helpers

    def _cancel(self, session: Session, transcript: Transcript, state: str, by: str) -> str:
        """Drop the unsent lines, break a heating wait (``M108``), queue the
        end sequence: the new state, ``cancelling``.  While connecting nothing
        of the file went out and the printer may never answer: ``cancelled``,
        at once."""
        proto = session.protocol
        proto.discard_pending()
        self._cancelled_by = by
        if state == "connecting":
            transcript.note(f"cancel by {by}: while connecting, before any line of the file")
            return "cancelled"
        transcript.note(f"cancel by {by}: M108, then the end sequence")
        self.on_message("cancelling: heaters off, fan off, park, motors off")
        proto.send_now("M108")               # ends an M109/M190 wait (EMERGENCY_PARSER)
        self._queue_end(proto)
        return "cancelling"

    def _queue_end(self, proto) -> None:
        """The end sequence, each line tagged: the transcript notes the ones confirmed."""
        self._end_queued = True
        for i, cmd in enumerate(self.end_sequence):
            proto.send(cmd, _End(i))

    def _stop_changed(self, session: Session, transcript: Transcript, why: str, at_end: bool) -> str:
        """The file changed under the job: nothing more of it goes out; the end sequence runs, and
        the job ends ``failed``, saying why (:attr:`_stop_why`).  The new state, ``cancelling``."""
        proto = session.protocol
        proto.discard_pending()
        if at_end:
            what = "lines of the changed file may have been printed"
        else:
            what = "stopped before sending any line of the changed file, after file line {line}"
        self._stop_why = (f"{self.file} changed while printing ({why}): {what}; end sequence sent; "
                          "print the file anew")
        transcript.note(f"stop: {self.file} changed while printing ({why}): the end sequence")
        self.on_message(f"{self.file} changed while printing ({why}): stopping; "
                        "heaters off, fan off, park, motors off")
        self._queue_end(proto)
        return "cancelling"

    def _end_after_host_error(self, session: Session, transcript: Transcript,
                              within: float = 10.0) -> str:
        """The host failed mid-job: try the end sequence (heaters off...) before giving up; what
        came of it, for the log."""
        proto = session.protocol
        try:
            if proto.state != "ready" or self._end_queued:
                return "no end sequence sent"
            proto.discard_pending()
            proto.hold = False
            self._queue_end(proto)
            end = self.clock() + within
            while not proto.idle and proto.state == "ready" and self.clock() < end:
                session.step(0.05)
            if proto.idle:
                transcript.note("end sequence sent after the host error")
                return "end sequence sent"
        except Exception as e:  # noqa: BLE001 - the host error is the one to report
            return f"the end sequence may not have reached the printer ({type(e).__name__})"
        return "the end sequence may not have reached the printer"

    def _cancelled_connecting(self) -> str:
        """The log message of a job cancelled before the handshake finished."""
        return f"cancelled by {self._cancelled_by} while connecting: no line of the file was sent"

    def _reattach(self, printer_last_n: int, transcript: Transcript) -> bool:
        """The printer kept its numbering: go on right after the last line it
        took, without a preamble (heaters, position and E are as they were)."""
        prev = self._prev
        if not prev:
            return False
        if prev["outcome"] == "cancelled" or self._prev_end:
            transcript.note("the old job ended with its end sequence (cancelled): "
                            "resuming from its log")
            return False
        if prev["printer"] and self._printer and prev["printer"] != self._printer:
            transcript.note(f"the printer is a {self._printer}, the old job's a {prev['printer']}: "
                            "resuming from its log")
            return False
        # a job on another port ran on another printer; one on this port renumbered it
        if self.log.jobs_after(prev["id"], besides=self.job_id, ports={prev["port"], self.port},
                               printer=self._printer):
            transcript.note("another job ran after the old one on its port: the printer's line "
                            "numbers are not the old job's; resuming from its log")
            return False
        if prev["first_n"] is None:
            transcript.note("the printer kept its numbering, but the old job has no first "
                            "line number: resuming from its log")
            return False
        index = printer_last_n - prev["first_n"]      # 0-based among its streamed lines
        if index < 0:
            transcript.note("the printer has no line of the old job yet: resuming from its log")
            return False
        line, cmd, reached = prev["start_line"], None, False
        for i, (no, c) in enumerate(c for c in self._reader.scan(prev["start_line"])
                                    if not _skipped_m110(c[1])):
            line, cmd = no, c
            if i == index:
                reached = True
                break
        if reached:
            # the printer's line must be the one the old job sent with that number
            sent = Transcript.sent_command(Path(prev["transcript"] or
                                                self.log.transcript_path(prev["id"])),
                                           printer_last_n)
            if sent != cmd:
                transcript.note(f"the printer's line N{printer_last_n} is not the old job's "
                                f"({sent!r} sent, {cmd!r} expected): resuming from its log")
                return False
        self.start_line = line
        self.preamble = []
        self.confirmed_before = sum(1 for no, _ in self._reader.scan() if no <= line)
        self._db_write("restart", lambda: self.log.restart_at(
            self.job_id, start_line=line, lines_confirmed=self.confirmed_before))
        transcript.note(f"reattached: the printer took line N{printer_last_n}, file line {line}; "
                        "streaming on from there")
        self.on_message(f"the printer kept its place: going on after file line {line}")
        return True

    def _await_halt(self, session: Session, within: float = 2.0) -> str:
        """After M112: wait briefly for the printer to say it halted (the lines kept since the
        emergency stop was asked for, then more)."""
        session.keep_lines = True
        end = self.clock() + within
        while True:
            for line in session.received:
                low = line.lower()
                if "halted" in low or "kill" in low:
                    return f"the printer confirmed: {line.strip()}"
            session.received.clear()
            if self.clock() >= end:
                return f"no confirmation from the printer within {within:g} s"
            session.step(0.05)

    def _drain(self, session: Session) -> None:
        """The job stops with the printer still taking lines: wait (a response timeout at most)
        for the oks of the lines in flight, so the log's last line is the last one it took."""
        proto = session.protocol
        end = self.clock() + self.config.response_timeout
        while proto.in_flight and self.clock() < end:
            session.step(0.05)

    def _take_confirmed(self, proto) -> None:
        """The newest line of the file the printer confirmed: its ordinal and file line.

        Looked up among the file's own lines (tagged ``(ordinal, file line, streamed)``), not as
        the newest tag of all: after a cancel the end sequence's lines (tagged :class:`_End`) are
        confirmed too, and the oks of the file's last lines in flight often come in the same step
        as the first end-sequence line's (M108 and ``M104 S0`` are acknowledged at once, right
        after the last move).  Reading the newest tag only then skipped those file lines: the log
        and the transcript said an earlier last line than the printer ran, and a resume ran the
        lines between twice."""
        tag = proto.confirmed_tag_where(lambda t: isinstance(t, tuple))
        if tag is not None:
            self._confirmed, self._last_line = tag[0], tag[1]

    def _progress(self, job_id, state, elapsed, temps, proto) -> Progress:
        info = self.info
        if state in ("paused", "waiting for user"):
            self.eta.hold()
        eta = self.eta.left(self.clock(), self._last_line) if state in ("connecting", "printing") else None
        return Progress(job_id=job_id, state=state, confirmed=self._confirmed, total=info.commands,
                        file_line=self._last_line, layer=info.layer_at(self._last_line),
                        layers=info.layer_count, elapsed_s=elapsed, eta_s=eta,
                        temperatures=dict(temps), resends=proto.resends,
                        printed=self.eta.printed(self._last_line))

    # ------------------------------------------------------------ the job log

    def _set_lock_wait(self, seconds: float) -> None:
        try:
            self.log.set_lock_wait(seconds)
        except sqlite3.Error:
            pass

    def _db_write(self, key: str | None, write: Callable[[], None]) -> None:
        """One write to the job log while the job runs.  It never stops the print: where another
        program holds the database (or it fails otherwise), the write is kept to try again
        (``key``: the latest of a kind) or, a progress write (``key`` None), skipped: the
        transcript has every confirmation, and the next progress write the latest."""
        if key is not None:
            self._db_pending.pop(key, None)
        try:
            write()
        except sqlite3.Error as e:
            if key is not None:
                self._db_pending[key] = write
            if not self._db_failing:
                self._db_failing = True
                if self._transcript is not None:
                    self._transcript.note(f"job log write failed ({e}): the job goes on")
                self.on_message(f"warning: cannot write the job log {self.log.path} ({e}): "
                                "the print goes on; its row is written when it can be")
        else:
            if self._db_failing and not self._db_pending:
                self._db_failing = False
                if self._transcript is not None:
                    self._transcript.note("job log written again")

    def _db_retry(self) -> None:
        for key, write in list(self._db_pending.items()):
            self._db_write(key, write)

    def _finish(self, session: Session, job_id: int, outcome: str, message: str) -> JobResult:
        proto = session.protocol
        self._take_confirmed(proto)
        progress = {"lines_confirmed": self._confirmed, "last_line": self._last_line,
                    "resends": proto.resends, "errors": proto.errors, "timeouts": proto.timeouts}
        self.on_message(f"job {job_id}: {outcome}: {message}")
        error = self._write_final(job_id, outcome, message, progress)
        if error is not None:
            if self._transcript is not None:
                self._transcript.note(f"the job log could not be written: {error}")
            self.on_message(f"warning: job {job_id} {outcome}, but the job log {self.log.path} "
                            f"could not be written ({error}): its row still says running; "
                            f"the transcript {self.log.transcript_path(job_id)} has every line")
        return JobResult(job_id, outcome, message, self._confirmed, self._last_line)

    def _write_final(self, job_id: int, outcome: str, message: str, progress: dict) -> str | None:
        """The job's outcome in its row (and the writes still pending), another program holding
        the database tried again, with backoff, for :attr:`final_write_s`; None once written, else
        why not."""
        end = time.monotonic() + self.final_write_s
        pause = 0.1
        while True:
            left = end - time.monotonic()
            self._set_lock_wait(max(0.0, min(db.LOCK_WAIT_S, left)))
            try:
                for key, write in list(self._db_pending.items()):
                    try:
                        write()
                    except sqlite3.Error as e:
                        if db.is_locked(e):
                            raise
                        # failed otherwise: the row keeps what it had; the outcome still goes in
                    del self._db_pending[key]
                self.log.finish(job_id, outcome, message, **progress)
                return None
            except sqlite3.Error as e:
                if not db.is_locked(e) or time.monotonic() + pause >= end:
                    return str(e)
                time.sleep(pause)
                pause = min(2 * pause, 2.0)
