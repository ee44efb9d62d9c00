"""The Marlin host protocol as a pure state machine: no I/O, no threads, no clock.

The caller feeds it what the printer said (:meth:`MarlinProtocol.receive`),
the passing of time (:meth:`MarlinProtocol.tick`, with ``now`` in seconds from
any monotonic clock) and commands to send (:meth:`MarlinProtocol.send`); it
answers with the bytes to write (:meth:`MarlinProtocol.take_output`) and with
events (:meth:`MarlinProtocol.take_events`).

What it guarantees rests on Marlin's own rule: a numbered line is executed
only when its number is the last accepted number plus one and its checksum
matches.  The host keeps one fixed text per line number, so a printer that
asks for a line again (``Resend: n`` or ``rs n``) can never execute a line
twice or skip one; the host only has to resend from the asked line, not
finish before the printer confirmed the last line, and never renumber
mid-job.  Recovery relies on no error's wording: errors are counted,
``Resend:``/``rs`` drive the resends and timeouts drive recovery.  Only
Marlin's own words for a printer that stopped or halted itself
(:func:`printer_stopped`: ``Printer halted``, ``Printer stopped due to
errors``, a heater's ``MAXTEMP triggered, system stopped!``) and a locked
printer's ``Printer locked!`` (:meth:`MarlinProtocol._on_locked`) end the
session, as ``halted``; the ``ok``s after them confirm nothing, since a
stopped or locked Marlin acknowledges the commands it refuses.

A heating wait (``M109``/``M190``/``M191``, or ``M303`` autotuning) holds its
``ok`` for minutes; Marlin says ``T:... W:?`` meanwhile, Prusa's firmware
``T:... E:0 B:...``: any temperature report while such a line is unconfirmed
counts as the printer working on it.

Flow control counts ``ok``: each ``ok`` confirms the oldest line in flight,
or, with ``ok N<n>`` (Marlin 2 ADVANCED_OK), every line up to ``n``.  The
window of lines in flight is the printer's command buffer as its
``ok ... B<free>`` reports show it (the largest ``B`` seen, plus the slot of
the command being acknowledged), capped by :attr:`Config.max_window`; a
printer that reports nothing gets one line at a time.  After a resend request
the host waits until the bytes already sent have arrived (``Config.baud``),
then resends the asked line alone until the printer takes it, so the
requests that the lines behind it cause are echoes, not new requests.
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

__all__ = [
    "checksum", "format_line", "clean_command", "parse_temperatures", "printer_stopped",
    "is_heating_wait", "renumbers", "is_start",
    "MAX_CMD_SIZE", "wire_length", "max_command_length",
    "Config", "MarlinProtocol",
    "Connected", "Confirmed", "Temperatures", "HostAction", "Fatal", "Notice",
]


# ----------------------------------------------------------------- lines

def _bytes(text: str) -> bytes:
    """A line's bytes on the wire: UTF-8 (Marlin's status messages are), a file's bytes that were no
    UTF-8 as they were (read as lone surrogates: ``gcodeinfo.open_gcode``)."""
    return text.encode("utf-8", "surrogateescape")


def checksum(text: str) -> int:
    """Marlin's line checksum: the XOR of the bytes before ``*``."""
    cs = 0
    for b in _bytes(text):
        cs ^= b
    return cs


def format_line(n: int, command: str) -> bytes:
    """``N<n> <command>*<checksum>\\n`` as bytes."""
    body = f"N{n} {command}"
    return _bytes(f"{body}*{checksum(body)}\n")


#: Marlin's default ``MAX_CMD_SIZE``: the buffer of one received line, its
#: ``N<n>`` and ``*<checksum>`` included, and the byte that ends the string
MAX_CMD_SIZE = 96


def wire_length(n: int, command: str) -> int:
    """The characters Marlin keeps of ``format_line(n, command)``: all but the
    newline.  Past ``MAX_CMD_SIZE - 1`` it drops the rest, checksum and all."""
    return len(format_line(n, command)) - 1


def max_command_length(last_n: int, max_cmd_size: int = MAX_CMD_SIZE) -> int:
    """The longest command that fits in ``max_cmd_size`` under every line
    number up to ``last_n``, whatever its checksum (up to three digits)."""
    return max_cmd_size - 1 - len(f"N{last_n} ") - len("*255")


_CHECKSUMMED = re.compile(r"^N\d+\s*(.*?)\*\d*\s*$", re.IGNORECASE)
_NUMBERED = re.compile(r"^N\d+\s*(.*)$", re.IGNORECASE)


def clean_command(raw: str) -> str:
    """A G-code line as it goes on the wire: comment, blanks, number gone.

    Strips ``;`` comments, surrounding whitespace, a byte order mark
    (``\ufeff``, which a file read as plain UTF-8 starts with when Notepad wrote
    it), an existing ``N<n>`` line number and ``*<checksum>``.  Returns ``""``
    for a line with nothing to send.
    """
    semi = raw.find(";")
    if semi >= 0:
        raw = raw[:semi]
    line = raw.strip().lstrip("\ufeff").strip()
    if not line:
        return ""
    if line[0] in "Nn":
        # with a checksum or without one (``N10 G28``): the host numbers it anew
        m = _CHECKSUMMED.match(line) if "*" in line else None
        m = m or _NUMBERED.match(line)
        if m:
            line = m.group(1).strip()
    return line


#: lines a printer that stopped or halted itself says (lower case), Marlin's ``STR_ERR_STOPPED``,
#: ``STR_ERR_KILLED``, and what a heater error says before ``kill()`` or ``stop()``
#: (``Error:MAXTEMP triggered, system stopped! Heater_ID: 0``, Marlin 1.0's ``Extruder switched
#: off. MINTEMP triggered !``)
_STOPPED_ANYWHERE = ("printer stopped due to errors",)     # Marlin 2 echoes it bare on each refused move
_STOPPED_ERRORS = ("halted", "kill", "system stopped", "thermal runaway", "maxtemp", "mintemp",
                   "heating failed", "heater switched off")


def printer_stopped(line: str) -> bool:
    """True for a line that says the printer stopped or halted itself: it runs no more moves
    until it is restarted (``M999`` or a reset).  Line errors (``checksum mismatch``, ``Line
    Number is not Last Line Number+1``), ``Unknown command`` and other errors are not."""
    text = line.strip()
    low = text.lower()
    if any(m in low for m in _STOPPED_ANYWHERE) or text.startswith("!!"):
        return True
    return low.startswith("error") and any(m in low for m in _STOPPED_ERRORS)


def renumbers(command: str) -> bool:
    """True for a command Marlin takes as an ``M110`` (set the line number): it looks for
    ``M110`` anywhere in the line (``strstr``), so ``M117 type M110 N1`` renumbers too."""
    return "M110" in command


_START = re.compile(r"[^\x20-\x7e]*start", re.IGNORECASE)


def is_start(line: str) -> bool:
    """True for the ``start`` a booting Marlin says, boot noise before it (bytes that are no
    printable ASCII: ``\xfe\x00start``) or not; not for a line that only begins with it
    (``Starting layer 2``, an ``M118`` echo)."""
    return bool(_START.fullmatch(line.strip()))


#: commands whose ``ok`` comes only after a heating wait, which reports temperatures meanwhile
_HEATING_WAIT = re.compile(r"^\s*M(109|190|191|303)(?!\d)", re.IGNORECASE)


def is_heating_wait(command: str) -> bool:
    """``M109``, ``M190``, ``M191`` (wait for a temperature) or ``M303`` (PID autotune)."""
    return bool(_HEATING_WAIT.match(command))


_TEMP = re.compile(r"(?<![@\w])(T\d*|B|C|P|R|A)\s*:\s*(-?\d+(?:\.\d*)?)(?:\s*/\s*(-?\d+(?:\.\d*)?))?")


def parse_temperatures(line: str) -> dict[str, tuple[float, float | None]]:
    """``T:200.1 /200.0 B:60.0 /60.0 @:127`` -> ``{"T": (200.1, 200.0), ...}``.

    Returns an empty dict for a line without temperatures.
    """
    out: dict[str, tuple[float, float | None]] = {}
    for name, actual, target in _TEMP.findall(line):
        try:
            out[name] = (float(actual), float(target) if target else None)
        except ValueError:
            continue
    return out


# ---------------------------------------------------------------- events

@dataclass(frozen=True)
class Connected:
    """The handshake finished; the printer takes commands."""
    firmware: dict[str, str]
    capabilities: dict[str, bool]
    window: int
    printer_last_n: int | None = None   # set when the printer kept its numbering


@dataclass(frozen=True)
class Confirmed:
    """The printer acknowledged the command sent with ``tag``."""
    tag: object
    n: int


@dataclass(frozen=True)
class Temperatures:
    """Live temperatures: name -> (actual, target or None)."""
    values: dict


@dataclass(frozen=True)
class HostAction:
    """A ``//action:<name> <args>`` host command from the printer."""
    name: str
    args: str


@dataclass(frozen=True)
class Fatal:
    """The job cannot go on: ``kind`` is halted, reset, lost or emergency (the session is over),
    or too_long (a line the firmware would cut: not sent) or refused (a line the printer refused
    :attr:`Config.max_resends` times: dropped, with the lines sent after it): the queue held and
    the session still ready for an end sequence.  ``tag``: the tag of the line at fault, if any."""
    kind: str
    message: str
    tag: object = None


@dataclass(frozen=True)
class Notice:
    """Something worth a line in a log (an error, a resend, a timeout)."""
    kind: str
    message: str


# ---------------------------------------------------------------- config

@dataclass
class Config:
    """Timings (seconds) and limits of one connection."""
    connect_timeout: float = 5.0     # wait this long for ``start`` after opening
    response_timeout: float = 5.0    # silence while lines are in flight -> probe
    lost_after: int = 3              # this many unanswered probes -> printer lost
    window: int | None = None        # force the lines in flight (None: from reports)
    max_window: int = 32
    history: int = 20000             # sent lines kept for resends
    autoreport_interval: int = 2     # M155 S<n> when AUTOREPORT_TEMP (0: off)
    wait_grace: float = 0.25         # ``wait`` only counts this long after a send
    resend_timeout: float = 1.0      # no answer to a resent line -> probe
    baud: int | None = None          # wire speed, to know when sent bytes arrived
    drain_grace: float = 0.002       # extra wait before resending after a request
    max_resends: int = 25            # one line refused this often -> give up
    max_cmd_size: int = MAX_CMD_SIZE  # a longer line on the wire -> give up before sending it
    error_ok_wait: float = 0.2       # counting oks: wait this long for an error's ok
    output_grace: float = 0.2        # a command's output after its ok: wait this long for it


_OK_N = re.compile(r"\bN(\d+)")
_OK_P = re.compile(r"\bP(\d+)")
_OK_B = re.compile(r"\bB(\d+)(?!\s*[:/])")
_RESEND = re.compile(r"^(?:resend|rs)\s*:?\s*N?:?\s*(\d+)", re.IGNORECASE)
_CAP = re.compile(r"^Cap:([A-Z0-9_]+):([01])")
_FW_KEY = re.compile(r"([A-Z_]{3,}):")


def _parse_firmware(line: str) -> dict[str, str]:
    keys = list(_FW_KEY.finditer(line))
    out = {}
    for i, m in enumerate(keys):
        end = keys[i + 1].start() if i + 1 < len(keys) else len(line)
        out[m.group(1)] = line[m.end():end].strip()
    return out


# ---------------------------------------------------------------- machine

class MarlinProtocol:
    """One connection's protocol state; see the module docstring.

    States: ``closed`` -> ``connecting`` (waiting for ``start``) ->
    ``syncing`` (``M110 N0`` sent) -> ``identifying`` (``M115`` sent) ->
    ``ready`` -> ``halted`` (after any :class:`Fatal`).
    """

    def __init__(self, config: Config | None = None):
        self.config = config or Config()
        self.state = "closed"
        self.firmware: dict[str, str] = {}
        self.capabilities: dict[str, bool] = {}
        self.temperatures: dict[str, tuple[float, float | None]] = {}
        self.window = 1
        self.b_max: int | None = None
        self.planner_free: int | None = None
        # counters for the job log
        self.resends = 0
        self.errors = 0
        self.timeouts = 0
        self.stray_oks = 0
        self.lines_sent = 0
        self.busy = False
        self.busy_why = ""                   # what the last ``busy:`` said (``paused for user``)
        self.hold = False                    # paused: queued commands wait (resends do not)
        self._stopped = False                # the printer said it stopped (printer_stopped)
        # line bookkeeping
        self._next_n = 0
        self._send_pos = 0
        self._history: dict[int, tuple[str, object]] = {}
        self._pending: deque[tuple[str, object]] = deque()
        self._in_flight: deque[int] = deque()
        self.acked_through = -1
        self._confirmed_tag: object = None
        self._emitted_through = -1           # Confirmed events went out up to here
        self._n_confirmed = -1               # highest line an ``ok N`` confirmed
        self._seen_ok_n = False
        self._trust_ok_n = True              # Marlin 1.x numbers oks by the last line read
        self._recovering: int | None = None  # resending from this line
        self._refused: dict[int, int] = {}   # line -> resend requests for it
        self._renumbered = 0                 # requests in a row for lines it cannot lack
        self._job_low = 0                    # lines before it the printer took (the handshake)
        self._hold_until = 0.0
        self._report_until: float | None = None    # M115 answered: ready then, its report came
        self._wire_free = 0.0
        self._after_resend = False
        self._resent_since = False           # the asked line went out again
        self._await_error_ok = False         # holding a resend for the error's ok
        self._ok_after_error: bool | None = None   # does this firmware send one?
        self._errors_without_ok = 0
        self._probing = False
        self._sync_sends = 0                 # times N0 M110 N0 went out in this handshake
        self._stale_oks = 0                  # oks of its repeats that may still come (see _on_ok)
        self._unanswered = 0
        self.lines_received = 0              # non-blank lines heard since open
        self.answered = False                # any answer to a line since open (see _progress)
        self._opened_at = 0.0
        self._last_answer = 0.0              # the last answer to a line (see _progress)
        self._last_progress = 0.0
        self._last_any = 0.0
        self._last_tx = 0.0
        self._deadline = 0.0
        self._handshake_tries = 0
        self._out: list[bytes] = []
        self._events: list = []
        self._now = 0.0                      # the latest time we were given

    # -------------------------------------------------------------- inputs

    ASK_N = 2_000_000_000                # a line number no printer expects

    def open(self, now: float, ask_position: bool = False) -> None:
        """The port was opened (the board resets): wait for ``start``.

        With ``ask_position`` (resuming a job), first ask the printer for
        the last line number it took, by sending a line it must refuse: if
        it kept its numbering (no reset), the job can go on right after
        that line; a reset printer says ``start`` or asks for line 1 and
        gets the usual handshake.
        """
        self._now = now
        self._last_any = self._last_progress = self._last_answer = self._opened_at = now
        self._asks = 0
        self.printer_last_n = None
        if ask_position:
            self.state = "asking"
            self._ask(now)
        else:
            self.state = "connecting"
            self._deadline = now + self.config.connect_timeout

    def _ask(self, now: float) -> None:
        self._asks += 1
        self._out.append(format_line(self.ASK_N, "M105"))
        self._deadline = now + self.config.response_timeout

    def _on_asked(self, k: int, now: float) -> None:
        # Marlin refuses the probe with flush_and_request_resend(): ``Resend: k``, then an ``ok``
        # at once.  Let that ok pass before the next line goes out, or it is taken for that line's
        # and every later ok for the line before its own: M115's before FIRMWARE_NAME came, a
        # heating wait's while it heats (a firmware that sends no such ok costs only this wait)
        self._hold_until = max(now, self._wire_free) + self.config.drain_grace + 0.05
        if k <= 1:
            self._emit(Notice("connect", "the printer starts from line 1: it was reset"))
            self._sync(now)
            return
        self.printer_last_n = k - 1
        self._emit(Notice("connect", f"the printer kept its numbering: last line {k - 1}"))
        self.state = "identifying"
        self._history.clear()
        self._in_flight.clear()
        self._next_n = self._send_pos = k
        self.acked_through = k - 1
        self._handshake = deque([("M115", "__identify__")])
        self._stale_oks = 0
        self._last_progress = now

    def send(self, command: str, tag: object = None) -> None:
        """Queue one command (already cleaned); ``tag`` comes back confirmed."""
        if command:
            self._pending.append((command, tag))
            self._pump(self._now)

    def send_now(self, command: str) -> None:
        """One numbered command on the wire at once, past the window (``M108``
        on a cancel): a printer with ``EMERGENCY_PARSER`` acts on it as it
        arrives, even behind a full command buffer, and then runs it in its
        turn like any line.  While a resend is under way it goes first in the
        queue instead."""
        if self.state != "ready" or self._recovering is not None or self._send_pos < self._next_n:
            self._pending.appendleft((command, None))
            self._pump(self._now)
            return
        n = self._next_n
        self._history[n] = (command, None)
        self._next_n = self._send_pos = n + 1
        self._transmit(n, self._now)

    def discard_pending(self) -> list[tuple[str, object]]:
        """Drop the commands not yet sent (a cancel); returns them."""
        dropped = list(self._pending)
        self._pending.clear()
        return dropped

    def emergency_stop(self) -> None:
        """M112 out of band, ahead of everything; the session ends halted."""
        self._out.insert(0, b"M112\n")
        self._pending.clear()
        how = ("through the emergency parser" if self.capabilities.get("EMERGENCY_PARSER")
               else "without EMERGENCY_PARSER: it runs after the buffered commands")
        self._fatal("emergency", f"emergency stop sent (M112 {how})")

    def tick(self, now: float) -> None:
        """Let time pass: connection timeouts, ok timeouts, lost printer."""
        self._now = now
        if self.state == "connecting":
            if now >= self._deadline:
                self._emit(Notice("connect", "no 'start' from the printer: sending M110 N0"))
                self._sync(now)
        elif self.state == "asking":
            if now >= self._deadline:
                self.timeouts += 1
                if self._asks > self.config.lost_after:
                    self._fatal(*self._lost(now))
                else:
                    self._ask(now)
        elif self.state in ("syncing", "identifying", "ready"):
            waiting = bool(self._in_flight) or self._send_pos < self._next_n
            if (waiting and now - max(self._last_progress, self._last_tx, self._hold_until)
                    >= self._ok_timeout()):
                self._on_timeout(now)
            elif self._report_until is not None and now >= self._report_until:
                self._report_until = None
                self._become_ready()
        self._pump(now)

    def receive(self, line: str, now: float) -> None:
        """One line from the printer, without its line ending."""
        self._last_any = self._now = now
        text = line.strip()
        if not text:
            return
        self.lines_received += 1
        after_resend, self._after_resend = self._after_resend, False
        low = text.lower()
        if low.startswith("ok"):
            if self._stopped:
                return                        # a stopped printer's ok: the line was refused
            self._progress(now)
            self._on_ok(text, after_resend, now)
        elif _RESEND.match(text):
            self._progress(now)
            if self.state == "asking":
                self._after_resend = True
                self._resent_since = False
                self._on_asked(int(_RESEND.match(text).group(1)), now)
            else:
                self._on_resend(int(_RESEND.match(text).group(1)), now)
        elif is_start(text):
            self._on_start(now)
        elif printer_stopped(text):
            self._progress(now)
            self.errors += 1
            self._stopped = True             # its oks from now on acknowledge refused lines
            self._fatal("halted", f"printer halted: {text}")
        elif "printer locked" in low:
            self._on_locked(text, now)
        elif low.startswith("error") and self.state == "asking" and "line number" in low:
            # the refusal that the resume's probe asks for (``N2000000000 M105``, :meth:`_ask`:
            # ``Error:Line Number is not Last Line Number+1, Last Line: k``, then ``Resend``): the
            # printer's answer, no error of it, so the job's error count stays that of the job
            self._progress(now)
            self._emit(Notice("connect", f"the printer refused the probe, as asked: {text}"))
        elif low.startswith("error"):
            self._progress(now)
            self.errors += 1
            self._emit(Notice("error", text))
        elif low.startswith("echo:busy") or low.startswith("busy"):
            self._progress(now)
            self.busy = True
            self.busy_why = text[low.find("busy") + 4:].lstrip(": ").strip()
        elif low == "wait":
            if (self._in_flight and now - self._last_tx >= self.config.wait_grace
                    and not self._unanswered_try(now)):
                self._probe(now, "printer waits with lines in flight")
        elif text.startswith("//") and text[2:].lstrip().startswith("action:"):
            # Marlin says ``//action:cancel``, Prusa's firmware ``// action:cancel`` (its
            # MSG_OCTOPRINT_CANCEL); OctoPrint takes both
            name, _, args = text[2:].lstrip()[len("action:"):].partition(" ")
            self._emit(HostAction(name.strip().lower(), args.strip()))
        elif text.startswith("Cap:"):
            m = _CAP.match(text)
            if m:
                self.capabilities[m.group(1)] = m.group(2) == "1"
                self._report_came(now)
        elif "FIRMWARE_NAME:" in text:
            self.firmware = _parse_firmware(text[text.find("FIRMWARE_NAME:"):])
            self._stale_oks = 0                  # M115's answer: the ok after it is M115's
            self._report_came(now)
        else:
            temps = parse_temperatures(text)
            if temps and ("T" in text[:4] or text.startswith(("B:", "T"))):
                if " W:" in text or self._heating_unconfirmed():    # busy heating
                    self._progress(now)
                    self.busy = True
                self.temperatures.update(temps)
                self._emit(Temperatures(dict(self.temperatures)))
        self._pump(now)

    # ------------------------------------------------------------- outputs

    def take_output(self) -> bytes:
        """The bytes to write to the printer now (possibly empty)."""
        out = b"".join(self._out)
        self._out.clear()
        return out

    def take_events(self) -> list:
        """Events since the last call, oldest first."""
        ev, self._events = self._events, []
        return ev

    @property
    def in_flight(self) -> int:
        """Lines sent and not yet confirmed."""
        return len(self._in_flight)

    @property
    def pending(self) -> int:
        """Commands queued and not yet sent."""
        return len(self._pending)

    @property
    def idle(self) -> bool:
        """Nothing queued, nothing in flight, nothing to resend."""
        return (not self._pending and not self._in_flight
                and self._send_pos >= self._next_n)

    def next_deadline(self, now: float) -> float | None:
        """When :meth:`tick` next has something to do (None: only on input)."""
        if self.state == "connecting":
            return self._deadline
        if self.state not in ("syncing", "identifying", "ready"):
            return None
        times = []
        if self._hold_until > now:
            times.append(self._hold_until)
        if self._in_flight or self._send_pos < self._next_n:
            times.append(max(self._last_progress, self._last_tx, self._hold_until)
                         + self._ok_timeout())
        if self._report_until is not None:
            times.append(self._report_until)
        return min(times) if times else None

    @property
    def confirmed_tag(self) -> object:
        """Tag of the newest confirmed line that had a tag (None if none), of whatever kind."""
        return self._confirmed_tag

    def confirmed_tag_where(self, match: Callable[[object], bool]) -> object:
        """Tag of the newest confirmed line whose tag ``match`` accepts (None if none is kept).

        :attr:`confirmed_tag` is the newest of all: a caller that tags two kinds of lines (a job:
        the file's lines, then a cancel's end sequence) and reads it between steps misses the last
        lines of the first kind whenever their oks and the first ok of the second kind came in one
        step.  This looks back from the newest confirmed line; a resend that takes back an ok
        (:meth:`_on_resend`) takes it back here too."""
        low = max(0, self._next_n - self.config.history)
        for n in range(self.acked_through, low - 1, -1):
            item = self._history.get(n)
            if item is None:
                continue
            tag = item[1]
            if tag is not None and not (isinstance(tag, str) and tag.startswith("__")) and match(tag):
                return tag
        return None

    # ------------------------------------------------------------ internals

    def _emit(self, ev) -> None:
        self._events.append(ev)

    def _progress(self, now: float) -> None:
        """The printer answered a line or said it works on one (``ok``, a
        resend request, an error, ``busy``, a heating wait's report); other
        lines (auto-reported temperatures, ``wait``, echoes) prove it is
        powered, not that it takes our lines."""
        self._last_progress = self._last_answer = now
        self._unanswered = 0
        self.answered = True

    def _report_came(self, now: float) -> None:
        """A line of M115's report came after M115's ok (see :meth:`_confirm`): its next line
        may still come."""
        if self._report_until is not None:
            self._report_until = now + self.config.output_grace

    def _heating_unconfirmed(self) -> bool:
        """A heating wait (:func:`is_heating_wait`) is among the lines sent and not confirmed
        (after a probe too, which puts only the oldest of them back on the wire)."""
        for n in range(max(self.acked_through + 1, self._unsure_from()), self._next_n):
            item = self._history.get(n)
            if item is not None and is_heating_wait(item[0]):
                return True
        return False

    def _unsure_from(self) -> int:
        """The oldest line that may still be unconfirmed: the lines in flight, and as many again
        for oks miscounted; the printer has taken every line before it."""
        return self._next_n - 2 * self.config.max_window - 4

    def _fatal(self, kind: str, message: str) -> None:
        if self.state != "halted":
            self.state = "halted"
            self._emit(Fatal(kind, message))

    def _sync(self, now: float) -> None:
        """Start numbering at 0: ``N0 M110 N0``, then ``M115``."""
        self.state = "syncing"
        self.printer_last_n = None
        self._history.clear()
        self._in_flight.clear()
        self._next_n = self._send_pos = 0
        self.acked_through = -1
        self._after_resend = self._probing = False
        self._recovering = None
        self._await_error_ok = False
        self._handshake = deque([("M110 N0", "__sync__"), ("M115", "__identify__")])
        self._sync_sends = self._stale_oks = self._job_low = 0
        self._report_until = None
        self._last_progress = now
        self._pump(now)

    def _on_start(self, now: float) -> None:
        if self.state in ("connecting", "asking", "syncing", "identifying"):
            self._sync(now)
        elif self.state == "ready":
            self._fatal("reset", "the printer restarted ('start' received): "
                        "its buffers and position are lost")

    def _transmit(self, n: int, now: float) -> None:
        cmd, tag = self._history[n]
        if tag == "__sync__":
            self._sync_sends += 1
        data = format_line(n, cmd)
        self._out.append(data)
        self._in_flight.append(n)
        self.lines_sent += 1
        self._last_tx = now
        self._resent_since = True
        if self.config.baud:
            self._wire_free = max(self._wire_free, now) + len(data) * 10.0 / self.config.baud

    def _pump(self, now: float) -> None:
        if self.state in ("syncing", "identifying"):
            limit = 1
        elif self.state == "ready":
            limit = 1 if self._probing else self.window
        else:
            return
        if now < self._hold_until:
            return
        if self._await_error_ok:             # no ok came to close the error
            self._await_error_ok = False
            self._errors_without_ok += 1
            if self._ok_after_error is None and self._errors_without_ok >= 3:
                self._ok_after_error = False
        while len(self._in_flight) < limit:
            if self._recovering is not None and self._send_pos > self._recovering:
                return                    # one resent line until the printer takes it
            if self._send_pos < self._next_n:
                n = self._send_pos
                self._send_pos += 1
                if n not in self._history:      # pruned: cannot happen in order
                    continue
                self._transmit(n, now)
                continue
            if self.state != "ready":
                if self.state == "syncing" and self._handshake and self._next_n == 0:
                    item = self._handshake.popleft()
                elif self.state == "identifying" and self._handshake:
                    item = self._handshake.popleft()
                else:
                    return
            elif self._pending and not self.hold:
                item = self._pending.popleft()
            else:
                return
            n = self._next_n
            if wire_length(n, item[0]) > self.config.max_cmd_size - 1:
                # the printer is fine: the line is dropped and the queue held, so that the host can
                # still send its end sequence (heaters off) after the lines in flight
                self.hold = True
                self._emit(Fatal("too_long", f"line {n} ({item[0][:40]!r}...) is "
                                 f"{wire_length(n, item[0])} characters with its number and "
                                 f"checksum; the firmware keeps {self.config.max_cmd_size - 1} "
                                 f"(MAX_CMD_SIZE {self.config.max_cmd_size}): not sent", item[1]))
                return
            self._history[n] = item
            self._next_n = self._send_pos = n + 1
            old = n - self.config.history
            if old in self._history:
                del self._history[old]
            self._transmit(n, now)

    def _confirm(self, n: int) -> None:
        if self._recovering is not None and n >= self._recovering:
            self._recovering = None
        if n <= self.acked_through:
            return
        self.acked_through = n
        self._renumbered = 0
        item = self._history.get(n)
        if item is None:
            return
        tag = item[1]
        if tag == "__sync__":
            self.state = "identifying"
            # Marlin runs an M110 whatever its number, so each repeat of the sync line (after a
            # timeout) is run and answered: up to that many plain oks more, not M115's
            self._stale_oks = self._sync_sends - 1
        elif tag == "__identify__":
            if self.firmware:
                self._become_ready()
            else:
                # Marlin sends M115's report, then its ok; a firmware that acknowledges a command
                # before its output (OctoPrint's okBeforeCommandOutput) sends the report after it:
                # wait for it, while its lines keep coming (receive), before the first line goes out
                self._report_until = self._now + self.config.output_grace
        elif tag is not None:
            self._confirmed_tag = tag
            if n > self._emitted_through:
                self._emitted_through = n
                self._emit(Confirmed(tag, n))

    def _become_ready(self) -> None:
        self.state = "ready"
        self._job_low = self._next_n             # M115 answered: the printer has every line so far
        cfg = self.config
        # Marlin 2 puts the acknowledged line's number in ``ok N``; Marlin 1.x
        # puts the last line it read, which may still wait in its buffer:
        # there, count oks instead.
        name = self.firmware.get("FIRMWARE_NAME", "")
        self._trust_ok_n = not re.match(r"Marlin[ _V]*1\.", name)
        if cfg.window:
            self.window = max(1, cfg.window)
        elif self.b_max is not None:
            # B counts the free command slots while the acknowledged command
            # still holds its own (Marlin 2): B + 1 lines fill the buffer
            # exactly.  No line then waits in the small receive buffer, and a
            # refused line never takes a slot, so the lines behind it are
            # read (and refused) at once, before a resent line gets there.
            self.window = max(1, min(cfg.max_window, self.b_max + 1))
        else:
            self.window = 1
        if self.capabilities.get("AUTOREPORT_TEMP") and cfg.autoreport_interval:
            self._pending.appendleft((f"M155 S{cfg.autoreport_interval}", None))
        self._emit(Connected(dict(self.firmware), dict(self.capabilities), self.window,
                             self.printer_last_n))

    def _on_ok(self, text: str, after_resend: bool, now: float) -> None:
        self.busy = False
        mb = _OK_B.search(text)
        if mb:
            b = int(mb.group(1))
            self.b_max = b if self.b_max is None else max(self.b_max, b)
        mp = _OK_P.search(text)
        if mp:
            self.planner_free = int(mp.group(1))
        if " T:" in text or "T:" in text[:6]:
            temps = parse_temperatures(text)
            if temps:
                self.temperatures.update(temps)
                self._emit(Temperatures(dict(self.temperatures)))
        mn = _OK_N.search(text) if self._trust_ok_n else None
        self._probing = False
        if mn:
            n = int(mn.group(1))
            if n >= self._next_n:
                self.errors += 1          # garbled on the way: a line never sent
                return
            self._seen_ok_n = True
            self._n_confirmed = max(self._n_confirmed, n)
            while self._in_flight and self._in_flight[0] <= n:
                self._confirm(self._in_flight.popleft())
            return
        if self._await_error_ok:
            # the ok that closes an error, before the asked line went out
            # again; now that it is here, resend once the wire is quiet
            self._await_error_ok = False
            self._ok_after_error = True
            self._hold_until = max(now, self._wire_free) + self.config.drain_grace
            return
        if after_resend and not self._resent_since:
            # Marlin closes an error with ``ok`` at once, before the asked
            # line went out again; a firmware that does not sends this ok
            # for the line we resent.
            return
        if self._seen_ok_n and text.strip().lower() == "ok":
            # this firmware numbers the oks of executed lines, and all our
            # lines carry numbers: a bare ok closes an error whose resend
            # request we could not read
            return
        if self.state == "identifying" and self._stale_oks > 0:
            self._stale_oks -= 1                 # a repeated sync line's ok, before M115 answered
            self.stray_oks += 1
            return
        if self._in_flight:
            self._confirm(self._in_flight.popleft())
        else:
            self.stray_oks += 1

    #: requests in a row for a line the printer cannot lack (:meth:`_on_resend`) that end it
    RENUMBERED_AFTER = 2

    def _on_resend(self, k: int, now: float) -> None:
        self._after_resend = True
        self._resent_since = False
        self.busy = False
        low = max(0, self._next_n - self.config.history)
        if k > self._next_n or k < max(low, self._job_low, self._unsure_from()):
            # a line confirmed long ago (outside the lines in flight and any ok miscounted), or
            # one never sent: the printer's numbering changed (a reset whose 'start' was lost, an
            # M110).  Resending would run the lines again; never sent, nothing to resend.
            self.errors += 1
            self._renumbered += 1
            if self._renumbered >= self.RENUMBERED_AFTER:
                # unnumbered lines run whatever the printer's numbering: heaters off
                self._out.append(b"M104 S0\nM140 S0\n")
                self._fatal("reset", f"the printer asked {self._renumbered} times in a row for line "
                            f"{k}, {'never sent' if k > self._next_n else 'which it took already'} "
                            f"(the last line sent is {self._next_n - 1}): its line numbers changed "
                            "(a reset whose 'start' got lost, an M110); heaters off sent unnumbered")
            else:
                self._emit(Notice("resend", f"ignored a resend of line {k}: "
                                  f"{'never sent' if k > self._next_n else 'confirmed already'}"))
            return
        if self._probing:
            # the printer answered a probe: it holds every line before k
            self._probing = False
            while self._in_flight and self._in_flight[0] < k:
                self._confirm(self._in_flight.popleft())
        if k == self._recovering:
            return                        # an echo: a line sent after k was refused too
        times = self._refused[k] = self._refused.get(k, 0) + 1
        if times > self.config.max_resends:
            cmd, tag = self._history.get(k, ("?", None))
            # the printer never ran line k nor any after it: drop them and hold the queue, so that
            # the end sequence (heaters off) can still go out from line k on, as after too_long
            for n in range(k, self._next_n):
                self._history.pop(n, None)
            self._next_n = self._send_pos = k
            self._in_flight = deque(n for n in self._in_flight if n < k)
            self._recovering = None
            del self._refused[k]
            self.hold = True
            self._emit(Fatal("refused", f"the printer refused line N{k} ({cmd[:40]!r}) {times - 1} "
                             "times: a damaged cable, a wrong baud rate, or a line too long "
                             "for the firmware", tag))
            return
        if len(self._refused) > 64:
            for old in [n for n in self._refused if n < k - 1000]:
                del self._refused[old]
        # Lines from k on were refused or flushed: resend them.  First let
        # the bytes already on the wire arrive (each refused line flushes
        # the printer's receive buffer, which would drop a resent line
        # behind it), then resend line k alone until the printer takes it.
        self._recovering = k
        self._hold_until = max(now, self._wire_free) + self.config.drain_grace
        if not self._seen_ok_n and self._ok_after_error is not False:
            # counting oks: the error's own ok must not count for a line, so
            # hold the resend until it came (or clearly is not coming)
            self._await_error_ok = True
            self._hold_until = max(self._hold_until, now + self.config.error_ok_wait)
        self._in_flight = deque(n for n in self._in_flight if n < k)
        self._send_pos = k
        if k <= self.acked_through:       # we had taken an ok for a line it lacks
            self.acked_through = k - 1
            self._confirmed_tag = None
            for n in range(k - 1, max(low, k - self.config.history) - 1, -1):
                item = self._history.get(n)
                if item and item[1] is not None and not str(item[1]).startswith("__"):
                    self._confirmed_tag = item[1]
                    break
        if k < self._next_n:
            self.resends += 1
            self._emit(Notice("resend", f"resending from line {k}"))

    def _on_locked(self, text: str, now: float) -> None:
        """``echo:Printer locked! (Unlock with M511 or LCD)``: Marlin's PASSWORD_FEATURE refuses
        every command but ``M511`` with it, and still acknowledges each (gcode.cpp,
        ``process_parsed_command``), so its oks confirm nothing.  During the handshake (``M115``
        refused) the session goes on, so that ``printer send "M511 P<password>"`` can unlock it;
        a line sent after it is refused is the end."""
        self._progress(now)
        if self.state != "ready":
            self._emit(Notice("locked", text))
            return
        self.errors += 1
        self._stopped = True
        self._fatal("halted", f"the printer is locked ({text}): it runs no command until it is "
                    "unlocked on its LCD or with M511 P<password> (foamslicer printer send "
                    "\"M511 P<password>\")")

    def _ok_timeout(self) -> float:
        """How long lines in flight may go unanswered: :attr:`Config.response_timeout`, or the
        shorter :attr:`Config.resend_timeout` for a resent line, which the printer takes or
        refuses at once."""
        cfg = self.config
        if self._recovering is not None:
            return min(cfg.response_timeout, cfg.resend_timeout)
        return cfg.response_timeout

    def _unanswered_try(self, now: float) -> bool:
        """One more try the printer did not answer; True once that makes it
        lost (:attr:`Config.lost_after` tries in a row)."""
        self._unanswered += 1
        if self._unanswered > self.config.lost_after:
            self._fatal(*self._lost(now))
            return True
        return False

    def _lost(self, now: float) -> tuple[str, str]:
        """``(kind, message)`` of the Fatal for a printer that stopped answering."""
        silent = now - self._last_any
        if not self.answered:
            heard = (f"{self.lines_received} line(s) heard, none an answer" if self.lines_received
                     else "nothing heard")
            return "lost", (f"the printer did not answer: {heard} in {now - self._opened_at:.1f} s; "
                            "check the port and the baud rate")
        if silent >= self.config.response_timeout:
            return "lost", f"printer lost: nothing heard for {silent:.1f} s"
        n = self.acked_through + 1
        cmd = self._history.get(n, ("?", None))[0]
        if is_heating_wait(cmd):
            return "unanswered", (f"the printer stopped answering: no ok for line {n} ({cmd!r}), a "
                                  f"heating wait, in {now - self._last_answer:.1f} s, and no "
                                  "temperature report while it heats, though it still says other "
                                  "things (wait, echoes): the firmware stuck, or one that reports "
                                  "nothing while it heats (give it a --timeout longer than the heating)")
        return "unanswered", (f"the printer stopped answering: no ok for line {n} ({cmd!r}) in "
                              f"{now - self._last_answer:.1f} s, though it still says other "
                              "things (temperature reports, wait): a line longer than its "
                              "receive buffer, or the firmware stuck")

    def _on_timeout(self, now: float) -> None:
        self.timeouts += 1
        if self._unanswered_try(now):
            return
        if self.state in ("syncing", "identifying"):
            self._emit(Notice("timeout", "no answer to the handshake: trying again"))
            self._send_pos = self._in_flight[0] if self._in_flight else self._send_pos
            self._in_flight.clear()
            self._probing = True              # a refusal names the line it wants
            self._await_error_ok = False
            self._last_progress = now
            return
        self._probe(now, f"no ok for {self._ok_timeout():g} s")

    def _probe(self, now: float, why: str) -> None:
        """Send the oldest unconfirmed line again, alone, to learn where the
        printer stands: it executes it (``ok``) or names the line it wants."""
        self._emit(Notice("timeout", f"{why}: asking the printer where it stands"))
        if self._in_flight:
            self._send_pos = min(self._send_pos, self._in_flight[0])
        self._in_flight.clear()
        self._probing = True
        self._recovering = None
        self._await_error_ok = False
        self._last_progress = now
