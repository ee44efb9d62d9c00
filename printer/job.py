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

import queue
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from slicer.errors import UserError

from .eta import Eta
from .gcodeinfo import RESUME_HOME, iter_commands, read_info, resume_preamble, state_at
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
    max_command_length,
)
from .session import Session
from .transport import Transport

__all__ = ["PrintJob", "Controls", "Progress", "JobResult", "END_SEQUENCE", "refuse_long_commands"]

#: what a cancel sends: heaters off, fan off, lift, park, motors off
END_SEQUENCE = ["M104 S0", "M140 S0", "M107", "G91", "G1 Z5 F600", "G90",
                "G28 X Y", "M84"]


def refuse_long_commands(commands, last_n: int, max_cmd_size: int = MAX_CMD_SIZE) -> None:
    """A :class:`UserError` naming the first of ``(where, command)`` too long
    to go out as a numbered line up to ``last_n`` (Marlin's ``MAX_CMD_SIZE``:
    it would cut the line, checksum and all, and refuse it for ever)."""
    limit = max_command_length(last_n, max_cmd_size)
    long = [(where, cmd) for where, cmd in commands if len(cmd) > limit]
    if long:
        where, cmd = long[0]
        more = f" (and {len(long) - 1} more)" if len(long) > 1 else ""
        raise UserError(f"{where}: the command {cmd[:24]!r}... is {len(cmd)} characters{more}; "
                        f"with its line number and checksum a line for Marlin holds at most "
                        f"{max_cmd_size - 1} (MAX_CMD_SIZE {max_cmd_size}), so at most {limit} "
                        "for the command: shorten it")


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
    state: str                 # connecting, printing, paused, cancelling, finished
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
        self._cancelled_by = "the user"
        if resume_of is not None:
            prev = self._prev = log.get(resume_of)
            if prev["outcome"] == "done":
                raise UserError(f"job {resume_of} finished already; nothing to resume")
            self._refuse_resumed(resume_of)
            file = file or prev["file_path"]
            self.info = read_info(file)
            if self.info.sha256 != prev["file_sha256"]:
                raise UserError(f"{file} changed since job {resume_of} began "
                                "(its SHA-256 differs); resume needs the same file")
            last = max(prev["last_line"], prev["start_line"],
                       Transcript.last_confirmed(Path(prev["transcript"] or
                                                      log.transcript_path(resume_of))))
            self.start_line = last
            home = resume_home or self.info.header.get("resume_home", "xy")
            if home not in RESUME_HOME:
                raise UserError(f"unknown resume homing {home!r}; use --resume-home "
                                f"{'|'.join(RESUME_HOME)}")
            self.resume_home = home
            self.preamble = resume_preamble(state_at(file, last), home)
            self.confirmed_before = sum(1 for no, _ in iter_commands(file) if no <= last)
        else:
            if not file:
                raise UserError("no G-code file given; name FILE.gcode or pass --resume JOB")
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
        self.eta = Eta.for_file(self.info, self.start_line)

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

    # ------------------------------------------------------------------ run

    def run(self) -> JobResult:
        info = self.info
        transport = Transport(self.port, self.baud, dtr_reset=self.dtr_reset)
        transport.open()                      # a bad port raises UserError: no row
        job_id = self.log.start(file_path=str(Path(self.file).resolve()),
                                file_sha256=info.sha256, port=self.port, baud=self.baud,
                                lines_total=info.commands, foam=info.header,
                                start_line=self.start_line, resume_of=self.resume_of)
        self.job_id = job_id
        transcript = Transcript(self.log.transcript_path(job_id))
        transcript.note(f"job {job_id}: {self.file} sha256 {info.sha256} "
                        f"{info.commands} commands, start after line {self.start_line}")
        session = Session(transport, self.config, transcript=transcript, clock=self.clock)
        self.controls.urgent = lambda: transport.write(b"M112\n")
        session.protocol.open(self.clock(), ask_position=self.resume_of is not None)
        try:
            return self._loop(session, transcript, job_id)
        except BaseException as e:
            msg = f"host error: {type(e).__name__}: {e}"
            self._finish(session, job_id, "failed", msg)
            raise
        finally:
            self.controls.urgent = None
            transcript.close()
            session.close()

    def _loop(self, session: Session, transcript: Transcript, job_id: int) -> JobResult:
        proto, clock = session.protocol, self.clock
        commands = None
        ordinal = self.confirmed_before
        first_n_saved = False
        self._last_line = self.start_line
        self._confirmed = self.confirmed_before
        state = "connecting"
        paused = False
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
            # ---- feed the protocol a little ahead of the window
            if state == "printing" and not paused and not eof:
                if commands is None:
                    commands = iter_commands(self.file, after_line=self.start_line)
                depth = 2 * proto.window + 2
                while proto.pending < depth:
                    try:
                        line_no, cmd = next(commands)
                    except StopIteration:
                        eof = True
                        proto.send("M400")       # the last ok comes after the last move
                        break
                    if cmd.upper().startswith("M110"):
                        transcript.note(f"skipped line {line_no}: M110 would renumber mid-job")
                        ordinal += 1
                        continue
                    ordinal += 1
                    proto.send(cmd, (ordinal, line_no))
            # ---- move bytes, handle what came back
            events = session.step(0.02 if proto.in_flight or proto.pending else 0.1)
            for ev in events:
                if isinstance(ev, Confirmed):
                    if not first_n_saved and isinstance(ev.tag, tuple):
                        first_n_saved = True
                        self.log.set_first_n(job_id, ev.n - (ev.tag[0] - self.confirmed_before - 1))
                elif isinstance(ev, Connected):
                    fw = ev.firmware
                    self.log.connected(job_id, printer=fw.get("MACHINE_TYPE"),
                                       firmware=fw.get("FIRMWARE_NAME"),
                                       capabilities=ev.capabilities)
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
                    if ev.name in ("pause", "paused") and state == "printing":
                        paused = True
                        self.on_message("paused by the printer")
                    elif ev.name in ("resume", "resumed") and paused:
                        paused = False
                        self.on_message("resumed by the printer")
                    elif ev.name == "cancel" and state in ("printing", "connecting"):
                        state = self._cancel(session, transcript, state, "the printer")
                elif isinstance(ev, Notice):
                    transcript.note(f"{ev.kind}: {ev.message}")
                elif isinstance(ev, Fatal):
                    self._take_confirmed(proto)
                    outcome = _FATAL_OUTCOME.get(ev.kind, "failed")
                    msg = ev.message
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
                self.log.progress(job_id, lines_confirmed=self._confirmed,
                                  last_line=self._last_line, resends=proto.resends,
                                  errors=proto.errors, timeouts=proto.timeouts)
            if self.on_progress and now - last_progress >= self.progress_interval:
                last_progress = now
                self.on_progress(self._progress(job_id, state if not paused else "paused",
                                                now - t0, temps, proto))
            # ---- the end
            if state == "cancelled":
                return self._finish(session, job_id, "cancelled", self._cancelled_connecting())
            if proto.idle and state == "printing" and eof:
                return self._finish(session, job_id, "done", "all lines confirmed")
            if proto.idle and state == "cancelling":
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
        for cmd in self.end_sequence:
            proto.send(cmd)
        return "cancelling"

    def _cancelled_connecting(self) -> str:
        """The log message of a job cancelled before the handshake finished."""
        return f"cancelled by {self._cancelled_by} while connecting: no line of the file was sent"

    def _reattach(self, printer_last_n: int, transcript: Transcript) -> bool:
        """The printer kept its numbering: go on right after the last line it
        took, without a preamble (heaters, position and E are as they were)."""
        prev = self._prev
        if prev and prev["outcome"] == "cancelled":
            transcript.note("the old job was cancelled (its end sequence followed): "
                            "resuming from its log")
            return False
        if self.log.jobs_after(prev["id"], besides=self.job_id):
            transcript.note("another job ran after the old one: the printer's line numbers "
                            "are not the old job's; resuming from its log")
            return False
        if not prev or prev["first_n"] is None:
            transcript.note("the printer kept its numbering, but the old job has no first "
                            "line number: resuming from its log")
            return False
        index = printer_last_n - prev["first_n"]      # 0-based among its streamed lines
        if index < 0:
            transcript.note("the printer has no line of the old job yet: resuming from its log")
            return False
        line, cmd, reached = prev["start_line"], None, False
        for i, (no, c) in enumerate(c for c in iter_commands(self.file, prev["start_line"])
                                    if not c[1].upper().startswith("M110")):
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
        self.confirmed_before = sum(1 for no, _ in iter_commands(self.file) if no <= line)
        self.log.restart_at(self.job_id, start_line=line, lines_confirmed=self.confirmed_before)
        transcript.note(f"reattached: the printer took line N{printer_last_n}, file line {line}; "
                        "streaming on from there")
        self.on_message(f"the printer kept its place: going on after file line {line}")
        return True

    def _await_halt(self, session: Session, within: float = 2.0) -> str:
        """After M112: wait briefly for the printer to say it halted."""
        session.keep_lines = True
        end = self.clock() + within
        while self.clock() < end:
            session.step(0.05)
            for line in session.received:
                low = line.lower()
                if "halted" in low or "kill" in low:
                    return f"the printer confirmed: {line.strip()}"
            session.received.clear()
        return f"no confirmation from the printer within {within:g} s"

    def _take_confirmed(self, proto) -> None:
        tag = proto.confirmed_tag
        if isinstance(tag, tuple):
            self._confirmed, self._last_line = tag

    def _progress(self, job_id, state, elapsed, temps, proto) -> Progress:
        info = self.info
        if state == "paused":
            self.eta.hold()
        eta = self.eta.left(self.clock(), self._last_line) if state in ("connecting", "printing") else None
        return Progress(job_id=job_id, state=state, confirmed=self._confirmed, total=info.commands,
                        file_line=self._last_line, layer=info.layer_at(self._last_line),
                        layers=info.layer_count, elapsed_s=elapsed, eta_s=eta,
                        temperatures=dict(temps), resends=proto.resends,
                        printed=self.eta.printed(self._last_line))

    def _finish(self, session: Session, job_id: int, outcome: str, message: str) -> JobResult:
        proto = session.protocol
        self._take_confirmed(proto)
        try:
            self.log.finish(job_id, outcome, message, lines_confirmed=self._confirmed,
                            last_line=self._last_line, resends=proto.resends,
                            errors=proto.errors, timeouts=proto.timeouts)
        except Exception:
            if outcome != "failed":
                raise
        self.on_message(f"job {job_id}: {outcome}: {message}")
        return JobResult(job_id, outcome, message, self._confirmed, self._last_line)
